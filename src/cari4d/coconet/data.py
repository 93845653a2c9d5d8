"""CoCoNet training samples from synthetic sequences with ground truth.

Initial poses are the ground truth perturbed with the error sizes our initialisation stages show
(defaults in `PerturbConfig`, see docs/coconet.md for where they come from): a per-window offset
plus a smaller per-frame jitter, so that temporal attention sees the structured errors that real
initialisations have. Before the observed branch is built, the estimated depth is aligned to the
true depth with a median/MAD scale and shift over the human and object pixels (METHOD.md 4;
`align_depth=False` is the ablation). At test time no alignment is done.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cari4d.io.images import read_depth


@dataclass
class PerturbConfig:
    obj_rot_deg: float = 10.0
    obj_transl_m: float = 0.04
    body_transl_m: float = 0.05
    body_pose_rad: float = 0.08
    jitter_fraction: float = 0.3  # per-frame jitter relative to the per-window offset


@dataclass
class DataConfig:
    window: int = 16
    stride: int = 16
    draws: int = 2  # perturbation draws per window
    crop: int = 64
    align_depth: bool = True
    seed: int = 0
    perturb: PerturbConfig = field(default_factory=PerturbConfig)


def align_depth_mad(estimate: np.ndarray, true: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Estimate scaled and shifted so that its median and MAD over ``mask`` match the true depth's."""
    sel = mask & (estimate > 0) & (true > 0)
    if sel.sum() < 10:
        return estimate
    e, g = estimate[sel], true[sel]
    me, mg = np.median(e), np.median(g)
    mad_e, mad_g = np.median(np.abs(e - me)), np.median(np.abs(g - mg))
    s = mad_g / mad_e if mad_e > 1e-6 else 1.0
    return np.where(estimate > 0, s * estimate + (mg - s * me), 0).astype(np.float32)


def _random_rotations(rng, sigma_rad: float, n: int) -> np.ndarray:
    import roma
    import torch

    return roma.rotvec_to_rotmat(torch.as_tensor(rng.normal(0, sigma_rad, (n, 3)))).numpy()


def perturb_window(rng, gt_pose: np.ndarray, body: dict, pcfg: PerturbConfig) -> tuple[np.ndarray, dict]:
    """Perturbed (W, 4, 4) object poses and body params for one window of ground truth."""
    W = len(gt_pose)
    j = pcfg.jitter_fraction

    def offsets(sigma, shape):
        return rng.normal(0, sigma, shape)[None] + rng.normal(0, sigma * j, (W,) + shape)

    poses = gt_pose.copy()
    R_off = _random_rotations(rng, np.radians(pcfg.obj_rot_deg), 1)
    R_jit = _random_rotations(rng, np.radians(pcfg.obj_rot_deg) * j, W)
    poses[:, :3, :3] = R_jit @ R_off @ gt_pose[:, :3, :3]
    poses[:, :3, 3] += offsets(pcfg.obj_transl_m, (3,))
    body = dict(body)
    body["transl"] = body["transl"] + offsets(pcfg.body_transl_m, (3,))
    bp = body["body_pose"]
    body["body_pose"] = bp + offsets(pcfg.body_pose_rad, bp.shape[1:])
    return poses, body


def _frames_params(params: dict, idx: np.ndarray, T: int) -> dict:
    return {k: (v[idx] if v.ndim and v.shape[0] == T and k != "shape" else v) for k, v in params.items()}


def build_samples(seq_dir: str | Path, body_model, cfg: DataConfig, progress=None) -> dict[str, np.ndarray]:
    """Windows of (observed, rendered) inputs and targets from one synthetic sequence.

    Returns observed/rendered (N, W, 8, S, S) float16 and targets obj_rot6d (N, W, 6),
    obj_transl (N, W, 3), body_rot6d (N, W, P, 6), body_transl (N, W, 3), contacts (N, W, 2).
    """
    import torch

    from cari4d.coconet.refine import body_diameter, frame_inputs
    from cari4d.coconet.targets import body_pose_delta_6d, nearest_symmetric_truth, rotation_delta_6d
    from cari4d.io.results import load_result
    from cari4d.io.sequence import open_sequence

    seq_dir = Path(seq_dir)
    reader = open_sequence(seq_dir)
    gt = load_result(seq_dir / "gt" / "gt.npz")
    T, cam = gt.num_frames, reader.camera
    gt_params = {k: np.asarray(v) for k, v in gt.human.params.items()}
    rng = np.random.default_rng([cfg.seed, zlib.crc32(seq_dir.name.encode())])
    diameter = body_diameter(gt.human.vertices[0])
    colors = body_model.part_colors()
    out: dict[str, list] = {k: [] for k in ("observed", "rendered", "obj_rot6d", "obj_transl", "body_rot6d",
                                             "body_transl", "contacts")}
    starts = list(range(0, max(1, T - cfg.window + 1), cfg.stride))
    frames = {}
    for n_done, w0 in enumerate(starts):
        idx = np.arange(w0, min(T, w0 + cfg.window))
        for t in idx:
            if t not in frames:
                f = reader[int(t)]
                true = read_depth(seq_dir / "gt" / "depth" / f"{t:06d}.png") if cfg.align_depth else None
                if true is not None and f.depth is not None:
                    fg = (f.object_mask if f.object_mask is not None else False) | (f.human_mask if f.human_mask is not None else False)
                    f.depth = align_depth_mad(f.depth, true, np.asarray(fg, bool))
                frames[t] = f
        gt_win = _frames_params(gt_params, idx, T)
        for _ in range(cfg.draws):
            poses, body = perturb_window(rng, gt.object.pose[idx], gt_win, cfg.perturb)
            params = body_model.params_from_numpy(body)
            with torch.no_grad():
                verts = body_model.forward(params, vertices=True).vertices.cpu().numpy()
            obj_cam = np.einsum("tij,vj->tvi", poses[:, :3, :3], gt.object.vertices) + poses[:, None, :3, 3]
            pairs = [frame_inputs(cam, frames[t], frames[t].human_mask, verts[i], body_model.faces, colors,
                                  obj_cam[i], gt.object.faces, body["transl"][i], diameter, cfg.crop)
                     for i, t in enumerate(idx)]
            out["observed"].append(np.stack([p[0] for p in pairs]).astype(np.float16))
            out["rendered"].append(np.stack([p[1] for p in pairs]).astype(np.float16))
            R_true = nearest_symmetric_truth(gt.object.pose[idx, :3, :3], poses[:, :3, :3], gt.object.symmetry)
            out["obj_rot6d"].append(rotation_delta_6d(R_true, poses[:, :3, :3]).astype(np.float32))
            out["obj_transl"].append(((gt.object.pose[idx, :3, 3] - poses[:, :3, 3]) / (diameter / 2)).astype(np.float32))
            out["body_rot6d"].append(body_pose_delta_6d(torch.as_tensor(gt_win["body_pose"]),
                                                        torch.as_tensor(body["body_pose"])).numpy().astype(np.float32))
            out["body_transl"].append(((gt_win["transl"] - body["transl"]) / (diameter / 2)).astype(np.float32))
            out["contacts"].append((np.asarray(gt.contacts[idx]) > 0.5).astype(np.float32))
        for t in [t for t in frames if t < w0 + cfg.stride]:
            del frames[t]
        if progress is not None:
            progress(n_done + 1, len(starts))
    full = [i for i, o in enumerate(out["observed"]) if len(o) == cfg.window]
    return {k: np.stack([v[i] for i in full]) for k, v in out.items()}
