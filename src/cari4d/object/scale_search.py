"""Metric scale of a normalised object mesh by coarse-to-fine search (paper Sec. 3.1; docs/method.md §1).

At each candidate scale s the mesh ``s * vertices`` is registered in frame 0 (the generator's
top-1 pose) and scored by

    score(s) = (mean d(obs -> mesh) + mean d(mesh -> obs)) / IoU(rendered mask, observed mask)

with the observed points the eroded, bilateral-filtered masked depth and the mesh points ~10 000
surface samples of the posed mesh (``visible_only``: only those the camera sees, so the unseen back
of a correct mesh is not penalised). Coarse: ``linspace(0.03, 3.0, 30)``; fine: the top-3 coarse
scales plus ``linspace(0.8 min, 1.2 max, 8)`` (11 candidates). Lower is better.

``extra_passes`` (default 1, not in the paper) repeats the fine pass around the best scale at half the
width: the paper's fine grid has ~10 % spacing, and one more pass gets the scale to a few percent.
Its scales refine the best pose so far with the generator's cheap ``track`` (``extra_track``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cari4d.perception.object_pose import PoseObservation, filter_depth
from cari4d.core.types import Camera, Frame


@dataclass
class ScaleSearchConfig:
    coarse_min: float = 0.03
    coarse_max: float = 3.0
    coarse_n: int = 30
    top_k: int = 3
    fine_low: float = 0.8
    fine_high: float = 1.2
    fine_n: int = 8
    extra_passes: int = 1
    extra_n: int = 6
    mesh_samples: int = 10000
    max_obs_points: int = 10000
    visible_only: bool = True
    min_iou: float = 1e-3
    size_gate: float = 3.0  # skip scales whose projected diagonal is off the mask's by more than this factor (0: never)
    # The fine pass registers from scratch at every scale, as the paper does: tracking the best coarse
    # pose there kept a wrong orientation found at a wrong coarse scale (+18 % and +100 % scale errors
    # on two of seven sequences, docs/object_track.md). The extra passes (ours) only refine around a
    # fine-pass winner, so they refine its pose with the cheap ``track``.
    fine_track: bool = False
    extra_track: bool = True
    depth_radius: int = 2
    depth_sigma: float = 0.02
    erode_px_at_1m: float = 2.0
    max_depth: float = 3.8


@dataclass
class ScaleResult:
    scale: float  # metric vertices = scale * normalised vertices
    pose: np.ndarray  # (4, 4) object -> camera in frame 0 for the scaled mesh
    curve: list[tuple[float, float]] = field(default_factory=list)  # (scale, score), every evaluated scale, sorted


def _observed_points(frame0: Frame, camera: Camera, cfg: ScaleSearchConfig) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) filtered masked depth points (subsampled) and the (H, W) bool image of valid pixels."""
    mask = np.asarray(frame0.object_mask, bool)
    if frame0.human_mask is not None:
        mask &= ~np.asarray(frame0.human_mask, bool)
    d = filter_depth(np.asarray(frame0.depth, np.float64), mask, cfg.depth_radius, cfg.depth_sigma,
                     cfg.erode_px_at_1m, cfg.max_depth)
    pts = camera.backproject(d)[d > 0].astype(np.float64)
    if len(pts) > cfg.max_obs_points:
        pts = pts[np.random.default_rng(0).choice(len(pts), cfg.max_obs_points, replace=False)]
    return pts, d > 0


def score_scale(frame0: Frame, camera: Camera, mesh, scale: float, generator, obs_points: np.ndarray,
                cfg: ScaleSearchConfig, obs_valid: np.ndarray | None = None,
                start_pose: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """(score, pose) of one candidate scale; score is inf when registration fails. ``start_pose``
    (4, 4): refine it with ``generator.track`` instead of registering from scratch.

    With ``visible_only`` the mesh points are the rendered surface where the observed (eroded)
    depth is valid too: the erosion would otherwise penalise the correct scale's silhouette ring
    (pixels the mesh covers beyond the mask are penalised by the IoU instead)."""
    from cari4d.geometry.chamfer import chamfer
    from cari4d.geometry.render import render_object_poses
    from cari4d.geometry.sampling import sample_surface

    scaled = mesh.scaled(scale)
    obs = PoseObservation.from_frame(frame0, camera)
    hyps = generator.register(obs, scaled) if start_pose is None else generator.track(obs, scaled, start_pose)
    if len(hyps) == 0:
        return float("inf"), np.eye(4)
    pose = hyps.poses[0]
    out = render_object_poses(camera, scaled.vertices, scaled.faces, pose[None])
    rend = out.instance[0] >= 0
    free = np.ones(rend.shape, bool) if frame0.human_mask is None else ~np.asarray(frame0.human_mask, bool)
    om = np.asarray(frame0.object_mask, bool) & free
    r = rend & free
    iou = (r & om).sum() / max((r | om).sum(), 1)
    if cfg.visible_only:
        sel = rend if obs_valid is None else rend & obs_valid
        pts = out.xyz[0][sel].astype(np.float64)
        if len(pts) > cfg.mesh_samples:
            pts = pts[np.random.default_rng(1).choice(len(pts), cfg.mesh_samples, replace=False)]
    else:
        p, _, _ = sample_surface(scaled.vertices, scaled.faces, cfg.mesh_samples, seed=0)
        pts = p @ pose[:3, :3].T + pose[:3, 3]
    if len(pts) == 0 or len(obs_points) == 0:
        return float("inf"), pose
    a, b = chamfer(obs_points, pts)
    return float((a + b) / max(iou, cfg.min_iou)), pose


def search_scale(frame0: Frame, camera: Camera, mesh, generator, cfg: ScaleSearchConfig | None = None) -> ScaleResult:
    """Coarse-to-fine metric scale of a normalised mesh from frame 0's masked depth.

    frame0 needs ``depth`` (sensor or a metric estimate) and ``object_mask``; mesh is an
    :class:`~cari4d.perception.object_shape.ObjectMesh`; generator registers poses.
    """
    from cari4d.core.errors import InputError

    cfg = cfg or ScaleSearchConfig()
    if frame0.depth is None or frame0.object_mask is None:
        raise InputError("Scale search needs depth and an object mask in frame 0.")
    obs_points, obs_valid = _observed_points(frame0, camera, cfg)
    if len(obs_points) < 10:
        raise InputError("Scale search found too few object pixels with valid depth in frame 0.")
    evaluated: dict[float, tuple[float, np.ndarray]] = {}
    # Projected size of the mesh at the observed depth vs the mask's: far-off scales skip registration.
    ys, xs = np.nonzero(obs_valid)
    mask_diag = float(np.hypot(np.ptp(xs) + 1, np.ptp(ys) + 1))
    z_med = float(np.median(obs_points[:, 2]))
    unit_diag = float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices), axis=0)))

    def plausible(s: float) -> bool:
        if cfg.size_gate <= 0:
            return True
        px = camera.fx * s * unit_diag / z_med
        return mask_diag / cfg.size_gate <= px <= mask_diag * cfg.size_gate

    def run(scales, track: bool = False):
        start = None
        if track and np.isfinite(evaluated[best(1)[0]][0]):
            start = evaluated[best(1)[0]][1]
        for s in scales:
            s = float(round(s, 6))
            if s > 0 and s not in evaluated:
                if plausible(s):
                    evaluated[s] = score_scale(frame0, camera, mesh, s, generator, obs_points, cfg, obs_valid, start)
                else:
                    evaluated[s] = (float("inf"), np.eye(4))

    def best(n):
        return sorted(evaluated, key=lambda s: evaluated[s][0])[:n]

    run(np.linspace(cfg.coarse_min, cfg.coarse_max, cfg.coarse_n))
    top = best(cfg.top_k)
    run(np.linspace(cfg.fine_low * min(top), cfg.fine_high * max(top), cfg.fine_n), track=cfg.fine_track)
    width = (cfg.fine_high * max(top) - cfg.fine_low * min(top)) / max(cfg.fine_n - 1, 1)
    for _ in range(cfg.extra_passes):
        c = best(1)[0]
        run(np.linspace(c - width, c + width, cfg.extra_n), track=cfg.extra_track)
        width /= 2.0
    s_best = best(1)[0]
    curve = sorted((s, sc) for s, (sc, _) in evaluated.items() if np.isfinite(sc))
    return ScaleResult(s_best, evaluated[s_best][1], curve)
