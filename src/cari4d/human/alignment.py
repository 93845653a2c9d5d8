"""Align the fitted body to the metric depth (paper Sec. 3.2; docs/method.md §3).

Per frame with depth and a human mask:
  1. sample ~8 000 body surface points (optionally only those visible from the camera: a z-buffer
     test against the rendered body) and back-project the human-mask depth pixels;
  2. shift z by median(depth points z) - median(body points z);
  3. translation-only ICP (point clouds voxelised at 1 cm; 25 / 10 / 5 iterations with shrinking
     correspondence distances); the body's mean depth goes from z_old to z_new;
  4. scale = z_new / z_old about the camera centre (this keeps the body's image projection: a
     monocular fit knows the body's image, not its size) and translation ICP again.
The scale of the sequence is the median of the frames' scales (the body has one size); each frame
keeps its own residual translation (frames without depth interpolate it). Fallback: when the
aligned mean depth is below ``min_mean_depth`` (1 m in the reference), the scale is outside
``scale_range`` or too few frames have enough depth points, the unaligned estimate is returned
(``fell_back=True``, with the reason).

Body parameters after alignment: the aligned body is ``s * X + d_t``. With ``X = R X_c + transl``
that is ``R (s X_c) + s transl + d_t``: the translation maps exactly (``transl' = s transl + d_t``),
the size change ``s X_c`` is a shape change (``refit_iters=0`` keeps the shape and returns the
exactly transformed track). anny has no uniform-scale parameter (its ``height``
phenotype changes stature and some proportions), so the shape, pose and translation are refitted
(``refit_to_depth``, the default: to the human-mask depth points, point-to-plane against a body
vertex subset, plus the depth at each visible vertex's own pixel, with a pelvis-only turn, keeping
the fit's image weakly; ``refit_w_depth=0``: only to the aligned joints) for ``refit_iters`` Adam
steps (the reference's fitter uses 3 iterations of a closed-form solver; ours is gradient-based).
The residual of that refit is reported.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from cari4d.core.types import Camera, Frame, HumanTrack
from cari4d.human.depth_points import (
    depth_points,
    icp_subset,
    icp_translation,
    points_and_normals,
    visible_in,
    voxel_down,
    zbuffer,
)
from cari4d.human.refit import projective_maps, refit_points, refit_to_depth, refit_to_joints, surface_vertex_subset

log = logging.getLogger(__name__)


@dataclass
class HumanAlignmentConfig:
    n_points: int = 8000  # docs/method.md §3: ~8 000 body surface points
    visible_only: bool = True  # keep body points visible from the camera (z-buffer test)
    visibility_tol: float = 0.02  # metres, z-buffer tolerance
    voxel: float = 0.01  # docs/method.md §3: voxel 1 cm
    icp_iterations: tuple[int, ...] = (25, 10, 5)  # docs/method.md §3
    icp_max_dist: tuple[float, ...] = (0.30, 0.10, 0.04)  # correspondence distance per level, metres
    # Speed (measured in docs/human_track.md): ICP on a random subset of the voxelised observed
    # points, stopped when a step moves less than icp_tol; visibility from a render at
    # 1/visibility_downscale of the image size.
    icp_points: int = 500
    icp_tol: float = 1e-4  # metres
    visibility_downscale: int = 2
    min_mean_depth: float = 1.0  # docs/method.md §3: below this the alignment is implausible
    scale_range: tuple[float, float] = (0.5, 2.0)
    min_points: int = 200  # depth points needed to align a frame
    min_frames_frac: float = 0.2  # fraction of frames that must align, else fall back
    mask_erode: int = 1  # pixels of human mask erosion (depth edges mix foreground and background)
    max_frames: int = 0  # 0 = every frame with depth; else evenly spaced frames for the scale
    refit_iters: int = 90  # Adam steps of the parameter refit (0: translation only, shape kept)
    refit_lr: float = 0.006  # Adam moves every weakly constrained parameter by ~lr per step: keep it small
    refit_w_shape: float = 1e-3
    # Depth term of the refit (ours): the observed human-mask depth points pull on a subset of
    # the body surface, which fixes what the image cannot show (orientation in depth, limb depth,
    # size). 0 = the refit only matches the scaled joints (the reference's behaviour).
    refit_w_depth: float = 20.0  # weight of the robust point-to-surface term (metres^2 / sigma^2 units)
    refit_depth_sigma: float = 0.05  # Geman-McClure scale, metres: points much farther are outliers
    refit_vertices: int = 500  # body vertices in the depth term (area-uniform; <= 512 keeps anny's fast dense skinning)
    refit_points: int = 400  # observed depth points per frame (random subset of the voxelised cloud)
    refit_normal_step: int = 2  # pixels between the depth samples that give the observed normals
    refit_point_to_point: float = 0.1  # weight of the point-to-point part of the depth residual
    # Keep the image of the fit (px^2 against the projected fitted joints). Weak: mediapipe's 2D
    # is 10-40 px off in the frames where the fit is worst, and the depth then knows better.
    refit_w_2d: float = 0.001
    refit_w_joints: float = 10.0  # weak pull to the scaled fitted joints (m^2)
    # Joint acceleration: 0 by default, the fit already smooths. With the reference's 1e4
    # (docs/method.md §3) a refit started at the true pose of a fast 30-frame synthetic motion
    # drifted 14 cm away from it.
    refit_w_acc: float = 0.0
    refit_w_limit: float = 10.0  # knee/elbow limits (as the fit)
    refit_global_lr_scale: float = 4.0  # learning rate of global_orient and transl relative to refit_lr
    refit_nn_every: int = 4  # steps between nearest-vertex searches of the depth term
    refit_pelvis_lr_scale: float = 2.0  # learning rate of the pelvis-only turn (_PelvisTurn); 0 = off
    # Projective depth term (ours): each body vertex of the refit subset that was visible (z-buffer
    # of the aligned body) and projects onto the human mask is compared with the depth at its pixel
    # (z residual, Geman-McClure with scale refit_proj_sigma). Unlike the nearest-neighbour term its
    # correspondence does not depend on how far off the body is, so a limb 30 cm behind its depth
    # is pulled forward (docs/human_track.md, measured). 0 = off.
    refit_w_proj: float = 20.0
    refit_proj_sigma: float = 0.15
    refit_map_downscale: int = 2  # depth / mask maps of the projective term at 1/this of the image
    seed: int = 0


@dataclass
class AlignmentResult:
    """params: aligned BodyParams; track: HumanTrack of them; offset (T, 3) per-frame translation
    applied after scaling; scale: global scale about the camera centre; fell_back: True when the
    unaligned estimate was kept. frame_scale (T,) per-frame scale estimates (NaN where unused)."""

    params: object
    track: HumanTrack
    offset: np.ndarray
    scale: float
    fell_back: bool
    reason: str = ""
    frame_scale: np.ndarray | None = None
    refit_error: float = 0.0  # mean joint distance (m) between the refitted and the scaled body
    timings: dict = field(default_factory=dict)


def align_frame(body_pts: np.ndarray, obs_pts: np.ndarray, cfg: HumanAlignmentConfig):
    """Align one frame: body_pts (N, 3) onto obs_pts (M, 3) -> (scale s, translation d) with the
    aligned body = s * body + d."""
    from scipy.spatial import cKDTree

    obs = icp_subset(voxel_down(obs_pts, cfg.voxel), cfg.icp_points, cfg.seed)
    body = voxel_down(body_pts, cfg.voxel)
    dz = np.array([0.0, 0.0, np.median(obs[:, 2]) - np.median(body[:, 2])])
    tree = cKDTree(body)
    t = icp_translation(obs, tree, cfg.icp_iterations, cfg.icp_max_dist, t0=dz, tol=cfg.icp_tol)
    z_old = body[:, 2].mean()
    z_new = z_old + t[2]
    s = z_new / max(z_old, 1e-6)
    tree_s = cKDTree(s * body)
    d = icp_translation(obs, tree_s, cfg.icp_iterations[1:], cfg.icp_max_dist[1:], tol=cfg.icp_tol)
    return float(s), d


def align_to_depth(params, body_model, frames: Sequence[Frame], camera: Camera,
                   cfg: HumanAlignmentConfig | None = None, track: HumanTrack | None = None) -> AlignmentResult:
    """Align ``params`` (T frames) to the depth of ``frames`` (metric sensor depth or estimate).

    ``track`` (the HumanTrack of ``params``) saves re-skinning when given.
    """
    import time

    import torch

    from cari4d.geometry.sampling import sample_surface
    from cari4d.human.fit import make_track

    cfg = cfg or HumanAlignmentConfig()
    t0 = time.perf_counter()
    T = params.num_frames
    if track is None:
        track = make_track(params, body_model)
    faces = np.asarray(track.faces)
    _, face_idx, bary = sample_surface(track.vertices[0], faces, cfg.n_points, seed=cfg.seed)
    use = np.arange(T)
    if cfg.max_frames and T > cfg.max_frames:
        use = np.unique(np.linspace(0, T - 1, cfg.max_frames).round().astype(int))
    want_refit = cfg.refit_iters > 0 and cfg.refit_w_depth > 0
    want_proj = want_refit and cfg.refit_w_proj > 0
    vidx = surface_vertex_subset(body_model, cfg.refit_vertices, cfg.seed) if want_refit else None
    fa = _align_frames(track, frames, camera, cfg, use, (face_idx, bary), vidx, want_refit, want_proj)
    scales, offsets, clouds, refit_pn, vis = fa.scales, fa.offsets, fa.clouds, fa.refit_pn, fa.vis
    timings = {"align": time.perf_counter() - t0}
    ok = np.isfinite(scales)

    def fallback(reason: str) -> AlignmentResult:
        log.warning("human depth alignment fell back to the unaligned estimate: %s", reason)
        return AlignmentResult(params, track, np.zeros((T, 3)), 1.0, True, reason, scales, 0.0, timings)

    if ok.sum() < max(1, int(np.ceil(cfg.min_frames_frac * len(use)))):
        return fallback(f"only {int(ok.sum())} of {len(use)} frames had enough depth points on the person")
    s = float(np.median(scales[ok]))
    if not cfg.scale_range[0] <= s <= cfg.scale_range[1]:
        return fallback(f"scale {s:.3f} outside {cfg.scale_range}")
    # Residual translations for the sequence scale (one body size), from each frame's own result.
    d = _offsets_for_scale(clouds, T, cfg, s, scales, offsets)
    d = _interp_offsets(d, np.isfinite(d[:, 0]))
    new_joints = s * track.joints + d[:, None]
    mean_depth = float(new_joints[..., 2].mean())
    if mean_depth < cfg.min_mean_depth:
        return fallback(f"aligned mean depth {mean_depth:.2f} m below {cfg.min_mean_depth} m")

    new_params = params.clone()
    with torch.no_grad():
        new_params.transl.copy_(s * params.transl + torch.as_tensor(d, dtype=params.transl.dtype,
                                                                     device=params.transl.device))
    err = 0.0
    if want_refit:
        obs_pts = refit_points(frames, camera, cfg, T, refit_pn)
        maps = projective_maps(frames, camera, cfg, T) if want_proj else None
        new_params, err = refit_to_depth(new_params, body_model, new_joints, obs_pts, camera, cfg,
                                         vidx=vidx, maps=maps, vis=vis)
        new_track = make_track(new_params, body_model, detected=track.detected)
    elif cfg.refit_iters > 0:
        new_params, err = refit_to_joints(new_params, body_model, new_joints, cfg)
        new_track = make_track(new_params, body_model, detected=track.detected)
    else:
        # No refit: the track is the exact similarity of the input; params only carry the new
        # translation (their shape keeps the unscaled size).
        new_track = replace(track, vertices=(s * track.vertices + d[:, None]).astype(np.float32),
                            joints=new_joints, params=body_model.params_to_numpy(new_params))
    timings["total"] = time.perf_counter() - t0
    return AlignmentResult(new_params, new_track, d, s, False, "", scales, err, timings)


@dataclass
class _FrameAlignments:
    scales: np.ndarray  # (T,) each frame's own scale, NaN where it was not aligned
    offsets: np.ndarray  # (T, 3) its translation
    clouds: dict  # t -> (observed ICP points, visible body points): reused for the global scale
    refit_pn: dict  # t -> (points, normals) for the depth refit: each frame is read once
    vis: np.ndarray | None  # (T, V) visibility of the refit's vertex subset, or None


def _align_frames(track, frames, camera: Camera, cfg: HumanAlignmentConfig, use, samples, vidx,
                  want_refit: bool, want_proj: bool) -> _FrameAlignments:
    """Every frame of ``use`` aligned on its own (`align_frame`), with the body's surface samples
    ``samples`` = (face index, barycentric coordinates)."""
    from cari4d.geometry.sampling import points_from_barycentric

    T = len(track.vertices)
    faces = np.asarray(track.faces)
    face_idx, bary = samples
    out = _FrameAlignments(np.full(T, np.nan), np.full((T, 3), np.nan), {}, {},
                           # Visibility from the same z-buffer as the ICP samples: scaling about
                           # the camera centre keeps the depth order, so it holds for the aligned body too.
                           np.zeros((T, len(vidx)), bool) if want_proj else None)
    for t in use:
        frame = frames[t]
        if want_refit:
            out.refit_pn[t] = points_and_normals(frame, camera, cfg.mask_erode, cfg.refit_normal_step)
        obs = depth_points(frame, camera, cfg.mask_erode)
        if obs is None or len(obs) < cfg.min_points:
            continue
        verts = track.vertices[t].astype(np.float64)
        pts = points_from_barycentric(verts, faces, face_idx, bary)
        if cfg.visible_only or want_proj:
            zcam, zbuf = zbuffer(verts, faces, camera, cfg.visibility_downscale)
            if want_proj:
                out.vis[t] = visible_in(verts[vidx], zcam, zbuf, cfg.visibility_tol)
            if cfg.visible_only:
                pts = pts[visible_in(pts, zcam, zbuf, cfg.visibility_tol)]
        if len(pts) < cfg.min_points:
            continue
        out.clouds[t] = (icp_subset(voxel_down(obs, cfg.voxel), cfg.icp_points, cfg.seed), pts)
        # Voxel centroids voxelise to themselves: align_frame gets the same ICP points.
        out.scales[t], out.offsets[t] = align_frame(pts, out.clouds[t][0], cfg)
    return out


def _offsets_for_scale(clouds: dict, T: int, cfg: HumanAlignmentConfig, s: float, frame_scales: np.ndarray,
                       frame_offsets: np.ndarray) -> np.ndarray:
    """(T, 3) translation of each aligned frame for the sequence scale ``s`` (NaN elsewhere);
    clouds[t] = (observed ICP points, visible body points). Each frame starts from its own
    alignment (scale s_t, offset d_t), moved so that the body centre c stays put
    (d = d_t + (s_t - s) c), and runs the fine ICP levels only."""
    from scipy.spatial import cKDTree

    d = np.full((T, 3), np.nan)
    for t, (obs, pts) in clouds.items():
        body = voxel_down(s * pts, cfg.voxel)
        d0 = frame_offsets[t] + (frame_scales[t] - s) * pts.mean(0)
        d[t] = icp_translation(obs, cKDTree(body), cfg.icp_iterations[1:], cfg.icp_max_dist[1:], t0=d0,
                               tol=cfg.icp_tol)
    return d


def _interp_offsets(d: np.ndarray, known: np.ndarray) -> np.ndarray:
    ts = np.arange(len(d))
    k = np.nonzero(known)[0]
    return np.stack([np.interp(ts, k, d[k, i]) for i in range(3)], -1)
