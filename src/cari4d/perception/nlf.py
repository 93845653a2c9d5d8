"""Adapter to NLF (Neural Localizer Fields, Sárándi & Pons-Moll 2024), the reference's body estimator.

NOT RUN FOR REAL in this project: the model comes from a model hub (``nlf_l_multi.torchscript``
from the NLF GitHub releases) that our machines cannot reach. The adapter follows NLF's documented
TorchScript contract and is tested against a stand-in module with that contract:

    model = torch.jit.load("nlf_l_multi.torchscript").eval()
    pred = model.detect_smpl_batched(frames_uint8 (N, 3, H, W), intrinsic_matrix=K (N|1, 3, 3),
                                     model_name="smpl")

``pred`` maps keys to lists (one entry per frame) of tensors over the detected people:
``boxes (n, 5)`` (x, y, w, h, score), ``pose (n, 72)``, ``betas (n, 10)``, ``trans (n, 3)``,
``joints3d (n, 24, 3)`` and ``vertices3d (n, 6890, 3)`` in millimetres (camera frame),
``joints2d (n, 24, 2)`` px, optionally ``joint_uncertainties (n, 24)`` in millimetres.

The adapter maps SMPL's 24 joints onto the mediapipe 33-landmark layout of
:class:`~cari4d.perception.human_pose.HumanObservations` (landmarks without an SMPL counterpart get
confidence 0), keeps the absolute camera-frame joints in ``pose3d_cam`` and the raw SMPL parameters
of the chosen person in ``extras`` (for a SMPL-H body model).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from cari4d.core.errors import BackendUnavailable
from cari4d.perception.human_pose import HumanObservations, fill_gaps
from cari4d.core.types import Camera, Frame

# SMPL joint index for each mediapipe pose landmark (-1: no counterpart).
SMPL_TO_MEDIAPIPE = np.full(33, -1, int)
SMPL_TO_MEDIAPIPE[[11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28, 31, 32]] = [
    16, 17, 18, 19, 20, 21, 1, 2, 4, 5, 7, 8, 10, 11]
SMPL_TO_MEDIAPIPE[0] = 15  # head joint stands in for the nose (close, weakly weighted)


@dataclass
class NLFConfig:
    model_path: str = "nlf_l_multi.torchscript"
    model_name: str = "smpl"
    detector_threshold: float = 0.3
    batch_size: int = 8
    device: str = "cpu"
    uncertainty_scale_mm: float = 50.0  # conf = exp(-uncertainty / scale)
    nose_conf: float = 0.3  # the head joint is only near the nose
    max_interp_gap: int = 5
    interp_conf_scale: float = 0.5
    track_weight: float = 1.0  # weight of distance to the previous choice vs the object, metres


def _load_torchscript(path: str, device: str):
    try:
        import torch
    except ImportError as e:  # pragma: no cover
        raise BackendUnavailable("The 'nlf' human backend needs torch: pip install torch.") from e
    import os

    if not os.path.exists(path):
        raise BackendUnavailable(
            f"The 'nlf' human backend needs the NLF TorchScript model at {path!r}: download "
            "nlf_l_multi.torchscript from https://github.com/isarandi/nlf/releases and set its path."
        )
    return torch.jit.load(path, map_location=device).eval()


class NLFHumanEstimator:
    """HumanEstimator around NLF; ``model`` may be passed in directly (a stand-in in tests)."""

    name = "nlf"

    def __init__(self, cfg: NLFConfig | None = None, model=None):
        self.cfg = cfg or NLFConfig()
        self.model = model if model is not None else _load_torchscript(self.cfg.model_path, self.cfg.device)

    def estimate(self, frames: Sequence[Frame], camera: Camera, progress=None) -> HumanObservations:
        """Observations of the person nearest the object (else the most confident, then the
        one closest to the previous choice) in each frame."""
        import torch

        cfg = self.cfg
        T = len(frames)
        obs = HumanObservations.empty(T, backend="nlf")
        cam3d = np.zeros((T, 33, 3), np.float32)
        smpl = {"pose": np.zeros((T, 72), np.float32), "betas": np.zeros((T, 10), np.float32),
                "trans": np.zeros((T, 3), np.float32)}
        K = torch.as_tensor(camera.K, dtype=torch.float32)[None]
        prev_root = None
        for s in range(0, T, cfg.batch_size):
            batch = [frames[t] for t in range(s, min(T, s + cfg.batch_size))]
            imgs = torch.from_numpy(np.stack([f.rgb[..., :3] for f in batch])).permute(0, 3, 1, 2).contiguous()
            with torch.inference_mode():
                pred = self.model.detect_smpl_batched(
                    imgs.to(cfg.device), intrinsic_matrix=K.expand(len(batch), 3, 3).to(cfg.device),
                    model_name=cfg.model_name, detector_threshold=cfg.detector_threshold,
                )
            for i, frame in enumerate(batch):
                t = s + i
                j3 = _np(pred["joints3d"][i]) / 1000.0  # (n, 24, 3) m
                if j3.shape[0] == 0:
                    continue
                p = _choose_person(j3, pred, i, camera, frame.object_mask, prev_root, cfg.track_weight)
                prev_root = j3[p, 0]
                conf24 = np.ones(24, np.float32)
                if "joint_uncertainties" in pred:
                    conf24 = np.exp(-_np(pred["joint_uncertainties"][i])[p] / cfg.uncertainty_scale_mm)
                _fill_frame(obs, cam3d, t, j3[p], conf24, camera, cfg.nose_conf)
                for k in smpl:
                    if k in pred:
                        smpl[k][t] = _np(pred[k][i])[p].reshape(-1)[: smpl[k].shape[1]]
            if progress is not None:
                progress(min(T, s + cfg.batch_size), T)
        obs.extras = {"pose3d_cam": cam3d, **{f"smpl_{k}": v for k, v in smpl.items()}}
        return fill_gaps(obs, cfg.max_interp_gap, cfg.interp_conf_scale)


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def _choose_person(j3, pred, i, camera: Camera, object_mask, prev_root, track_weight) -> int:
    """Index of the person to follow: nearest to the object mask, then to the previous frame."""
    n = j3.shape[0]
    cost = np.zeros(n)
    if "boxes" in pred:
        cost -= 1e-3 * _np(pred["boxes"][i])[:, 4]  # ties broken by detector confidence
    if object_mask is not None and object_mask.any():
        vs, us = np.nonzero(object_mask)
        centre = np.array([us.mean(), vs.mean()])
        uv = camera.project(j3)  # (n, 24, 2)
        # Pixel distance over focal length ~ metres at unit depth, comparable across people.
        cost += np.linalg.norm(uv - centre, axis=-1).min(-1) / camera.fx * np.median(j3[..., 2], -1)
    if prev_root is not None:
        cost += track_weight * np.linalg.norm(j3[:, 0] - prev_root, axis=-1)
    return int(np.argmin(cost))


def _fill_frame(obs, cam3d, t, joints24, conf24, camera: Camera, nose_conf) -> None:
    idx = SMPL_TO_MEDIAPIPE
    ok = idx >= 0
    pts = joints24[np.where(ok, idx, 0)]  # (33, 3)
    hips = 0.5 * (pts[23] + pts[24])
    cam3d[t] = np.where(ok[:, None], pts, 0.0)
    obs.pose3d[t] = np.where(ok[:, None], pts - hips, 0.0)
    obs.pose2d[t] = np.where(ok[:, None], camera.project(pts), 0.0)
    conf = np.where(ok, conf24[np.where(ok, idx, 0)], 0.0)
    conf[0] *= nose_conf
    obs.pose_conf[t] = conf
    obs.detected[t] = True
