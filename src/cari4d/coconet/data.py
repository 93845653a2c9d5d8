"""CoCoNet training samples from synthetic sequences with ground truth.

Initial poses are the ground truth perturbed with the error sizes our initialisation stages show
(defaults in `PerturbConfig`, see docs/coconet.md for where they come from): a per-window offset
plus a smaller per-frame jitter, so that temporal attention sees the structured errors that real
initialisations have. Before the observed branch is built, the estimated depth is aligned to the
true depth with a median/MAD scale and shift over the human and object pixels (docs/method.md §4;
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
    # Extra draws from a real initialisation (`build_samples_from_init`) perturb it by this
    # fraction of `perturb`, so that one initialisation yields several nearby training inputs.
    init_jitter_scale: float = 0.5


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


_KEYS = ("observed", "rendered", "obj_rot6d", "obj_transl", "body_rot6d", "body_transl", "contacts")


@dataclass
class InitTrack:
    """Initial poses of one sequence as the pipeline's stages before `refine` give them (camera frame).

    ``obj_vertices`` is the object mesh those poses place (the scale stage's metric mesh, in the
    ground-truth object frame for synthetic templates); ``human_masks`` per frame, None entries
    where the sequence has none."""

    object_pose: np.ndarray  # (T, 4, 4)
    body_params: dict  # BodyModel.params_to_numpy
    obj_vertices: np.ndarray
    obj_faces: np.ndarray
    human_masks: list


def _window_sample(cam, frames, masks, idx, body_model, poses, body, obj_vertices, obj_faces, gt, gt_win,
                   diameter: float, crop: int) -> dict[str, np.ndarray]:
    """Inputs rendered at the initial ``poses`` / ``body`` of window ``idx`` and the targets that take
    them to the ground truth (symmetry-resolved rotation, translations in half body diameters)."""
    import torch

    from cari4d.coconet.refine import frame_inputs
    from cari4d.coconet.targets import body_pose_delta_6d, nearest_symmetric_truth, rotation_delta_6d

    params = body_model.params_from_numpy(body)
    with torch.no_grad():
        verts = body_model.forward(params, vertices=True).vertices.cpu().numpy()
    obj_cam = np.einsum("tij,vj->tvi", poses[:, :3, :3], obj_vertices) + poses[:, None, :3, 3]
    colors = body_model.part_colors()
    pairs = [frame_inputs(cam, frames[t], masks[t], verts[i], body_model.faces, colors, obj_cam[i], obj_faces,
                          body["transl"][i], diameter, crop) for i, t in enumerate(idx)]
    R_true = nearest_symmetric_truth(gt.object.pose[idx, :3, :3], poses[:, :3, :3], gt.object.symmetry)
    half = diameter / 2
    return {
        "observed": np.stack([p[0] for p in pairs]).astype(np.float16),
        "rendered": np.stack([p[1] for p in pairs]).astype(np.float16),
        "obj_rot6d": rotation_delta_6d(R_true, poses[:, :3, :3]).astype(np.float32),
        "obj_transl": ((gt.object.pose[idx, :3, 3] - poses[:, :3, 3]) / half).astype(np.float32),
        "body_rot6d": body_pose_delta_6d(torch.as_tensor(gt_win["body_pose"]),
                                         torch.as_tensor(np.asarray(body["body_pose"]))).numpy().astype(np.float32),
        "body_transl": ((gt_win["transl"] - body["transl"]) / half).astype(np.float32),
        "contacts": (np.asarray(gt.contacts[idx]) > 0.5).astype(np.float32),
    }


def _sequence_samples(seq_dir, cfg: DataConfig, load_frame, draw_window, progress=None) -> dict[str, np.ndarray]:
    """Windows of ``cfg.window`` frames (stride ``cfg.stride``), ``cfg.draws`` samples each from
    ``draw_window(rng, idx, frames, draw)``; frames are loaded once with ``load_frame(t)``."""
    from cari4d.io.results import load_result

    seq_dir = Path(seq_dir)
    T = load_result(seq_dir / "gt" / "gt.npz").num_frames
    rng = np.random.default_rng([cfg.seed, zlib.crc32(seq_dir.name.encode())])
    out: dict[str, list] = {k: [] for k in _KEYS}
    starts = list(range(0, max(1, T - cfg.window + 1), cfg.stride))
    frames = {}
    for n_done, w0 in enumerate(starts):
        idx = np.arange(w0, min(T, w0 + cfg.window))
        for t in idx:
            if t not in frames:
                frames[t] = load_frame(int(t))
        for draw in range(cfg.draws):
            for k, v in draw_window(rng, idx, frames, draw).items():
                out[k].append(v)
        for t in [t for t in frames if t < w0 + cfg.stride]:
            del frames[t]
        if progress is not None:
            progress(n_done + 1, len(starts))
    full = [i for i, o in enumerate(out["observed"]) if len(o) == cfg.window]
    return {k: np.stack([v[i] for i in full]) for k, v in out.items()}


def build_samples(seq_dir: str | Path, body_model, cfg: DataConfig, progress=None) -> dict[str, np.ndarray]:
    """Windows of (observed, rendered) inputs and targets from one synthetic sequence, the initial
    poses drawn as perturbed ground truth (`perturb_window`).

    Returns observed/rendered (N, W, 8, S, S) float16 and targets obj_rot6d (N, W, 6),
    obj_transl (N, W, 3), body_rot6d (N, W, P, 6), body_transl (N, W, 3), contacts (N, W, 2).
    """
    from cari4d.coconet.refine import body_diameter
    from cari4d.io.results import load_result
    from cari4d.io.sequence import open_sequence

    seq_dir = Path(seq_dir)
    reader = open_sequence(seq_dir)
    gt = load_result(seq_dir / "gt" / "gt.npz")
    T = gt.num_frames
    gt_params = {k: np.asarray(v) for k, v in gt.human.params.items()}
    diameter = body_diameter(gt.human.vertices[0])

    def load_frame(t):
        f = reader[t]
        true = read_depth(seq_dir / "gt" / "depth" / f"{t:06d}.png") if cfg.align_depth else None
        if true is not None and f.depth is not None:
            fg = (f.object_mask if f.object_mask is not None else False) | (f.human_mask if f.human_mask is not None else False)
            f.depth = align_depth_mad(f.depth, true, np.asarray(fg, bool))
        return f

    def draw_window(rng, idx, frames, draw):
        gt_win = _frames_params(gt_params, idx, T)
        poses, body = perturb_window(rng, gt.object.pose[idx], gt_win, cfg.perturb)
        masks = {t: frames[t].human_mask for t in idx}
        return _window_sample(reader.camera, frames, masks, idx, body_model, poses, body, gt.object.vertices,
                              gt.object.faces, gt, gt_win, diameter, cfg.crop)

    return _sequence_samples(seq_dir, cfg, load_frame, draw_window, progress)


def build_samples_from_init(seq_dir: str | Path, init: InitTrack, body_model, cfg: DataConfig,
                            progress=None) -> dict[str, np.ndarray]:
    """Like `build_samples`, but the initial poses are a real initialisation (`InitTrack`, e.g. from
    `load_init_from_cache`) rather than perturbed ground truth.

    The observed branch uses the sequence's depth as stored -- the depth the initialisation saw
    (for training, the estimate aligned to the truth before initialising; docs/method.md §4) -- so
    ``cfg.align_depth`` is not applied here. Draw 0 of each window is the initialisation itself;
    further draws (``cfg.draws`` > 1) perturb it by ``cfg.perturb`` times ``cfg.init_jitter_scale``.
    The body diameter (the targets' unit) is the initial body's, as at inference."""
    import torch

    from cari4d.coconet.refine import body_diameter
    from cari4d.io.results import load_result
    from cari4d.io.sequence import open_sequence

    seq_dir = Path(seq_dir)
    reader = open_sequence(seq_dir)
    gt = load_result(seq_dir / "gt" / "gt.npz")
    T = gt.num_frames
    gt_params = {k: np.asarray(v) for k, v in gt.human.params.items()}
    init_params = {k: np.asarray(v) for k, v in init.body_params.items()}
    with torch.no_grad():
        v0 = body_model.forward(body_model.params_from_numpy(_frames_params(init_params, np.arange(1), T)),
                                vertices=True).vertices[0].cpu().numpy()
    diameter = body_diameter(v0)
    s = cfg.init_jitter_scale
    jitter = PerturbConfig(cfg.perturb.obj_rot_deg * s, cfg.perturb.obj_transl_m * s, cfg.perturb.body_transl_m * s,
                           cfg.perturb.body_pose_rad * s, cfg.perturb.jitter_fraction)

    def draw_window(rng, idx, frames, draw):
        poses, body = init.object_pose[idx], _frames_params(init_params, idx, T)
        if draw > 0:
            poses, body = perturb_window(rng, poses, body, jitter)
        return _window_sample(reader.camera, frames, init.human_masks, idx, body_model, poses, body,
                              init.obj_vertices, init.obj_faces, gt, _frames_params(gt_params, idx, T),
                              diameter, cfg.crop)

    return _sequence_samples(seq_dir, cfg, lambda t: reader[t], draw_window, progress)
