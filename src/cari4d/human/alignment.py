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


def _voxel_down(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N, 3) -> one point (the centroid) per occupied voxel, in lexicographic voxel order."""
    if len(points) == 0 or voxel <= 0:
        return points
    inv, n = _voxel_ids(points, voxel)
    counts = np.bincount(inv, minlength=n)
    out = np.stack([np.bincount(inv, weights=points[:, i], minlength=n) for i in range(3)], -1)
    return out / counts[:, None]


def _voxel_ids(points: np.ndarray, voxel: float) -> tuple[np.ndarray, int]:
    """(N,) voxel id of each point (ids sorted like the voxels' integer coordinates) and the
    number of voxels. One int64 key per point: a 1-D unique is ~10x faster than unique(axis=0)."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(0)
    dims = keys.max(0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    uniq, inv = np.unique(flat, return_inverse=True)
    return inv.reshape(-1), len(uniq)


def icp_translation(src: np.ndarray, dst_tree, iterations, max_dists, t0=None, tol: float = 1e-5) -> np.ndarray:
    """Translation t minimising |src + t - nn(dst)| by point-to-point ICP (trimmed by distance).

    src (N, 3) are the observed depth points, dst_tree a cKDTree of body points; returns the
    translation to apply to the *body* (i.e. minus the shift of the observations).
    """
    t = np.zeros(3) if t0 is None else np.asarray(t0, float).copy()
    for iters, dmax in zip(iterations, max_dists):
        for _ in range(iters):
            d, j = dst_tree.query(src - t, distance_upper_bound=dmax)
            ok = np.isfinite(d)
            if ok.sum() < 10:
                break
            step = np.mean(src[ok] - t - dst_tree.data[j[ok]], axis=0)
            t = t + step
            if np.linalg.norm(step) < tol:
                break
    return t


def _mask_crop(frame: Frame, pad: int):
    """(mask, depth, row offset, column offset) of the human mask's bounding box grown by ``pad``
    pixels (mask = human mask with valid depth); None without depth, mask or mask pixels."""
    if frame.depth is None or frame.human_mask is None:
        return None
    m = frame.human_mask.astype(bool) & (frame.depth > 0)
    rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    if len(rows) == 0:
        return None
    H, W = m.shape
    r0, r1 = max(rows[0] - pad, 0), min(rows[-1] + pad + 1, H)
    c0, c1 = max(cols[0] - pad, 0), min(cols[-1] + pad + 1, W)
    return m[r0:r1, c0:c1], np.asarray(frame.depth[r0:r1, c0:c1], np.float64), r0, c0


def _backproject_crop(camera: Camera, depth: np.ndarray, r0: int, c0: int) -> np.ndarray:
    """(h, w) depth of the crop starting at pixel (r0, c0) -> (h, w, 3) camera-frame points (float64)."""
    h, w = depth.shape
    return camera.crop((c0, r0, c0 + w, r0 + h), (h, w)).pixel_rays() * depth[..., None]


def _depth_points(frame: Frame, camera: Camera, erode: int) -> np.ndarray | None:
    crop = _mask_crop(frame, erode + 1)
    if crop is None:
        return None if frame.depth is None or frame.human_mask is None else np.zeros((0, 3))
    m, depth, r0, c0 = crop
    if erode > 0:
        from scipy.ndimage import binary_erosion

        m = binary_erosion(m, iterations=erode)
    return _backproject_crop(camera, depth, r0, c0)[m]


def _zbuffer(vertices: np.ndarray, faces: np.ndarray, camera: Camera, downscale: int = 1):
    """(camera at 1/downscale of the image size, depth map of the body rendered with it)."""
    from cari4d.geometry.render import MeshInstance, render

    cam = _downscaled(camera, downscale)
    return cam, render(cam, [MeshInstance(vertices, faces)], maps=("depth",)).depth[0]


def _downscaled(camera: Camera, downscale: int) -> Camera:
    if downscale <= 1:
        return camera
    return camera.crop((0, 0, camera.width, camera.height),
                       (max(camera.height // downscale, 1), max(camera.width // downscale, 1)))


def _visible_in(points: np.ndarray, cam: Camera, depth: np.ndarray, tol: float) -> np.ndarray:
    """(N,) bool: points not behind the z-buffer ``depth`` of camera ``cam`` by more than tol."""
    uv = np.rint(cam.project(points)).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    u, v = uv[:, 0].clip(0, cam.width - 1), uv[:, 1].clip(0, cam.height - 1)
    zbuf = depth[v, u]
    return inside & (zbuf > 0) & (points[:, 2] <= zbuf + tol)


def _visible(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, camera: Camera, tol: float,
             downscale: int = 1) -> np.ndarray:
    """(N,) bool: body points not hidden by the body itself (z-buffer of the body rendered at
    1/downscale of the image size)."""
    cam, depth = _zbuffer(vertices, faces, camera, downscale)
    return _visible_in(points, cam, depth, tol)


def _icp_subset(obs: np.ndarray, n: int, seed: int) -> np.ndarray:
    """At most ``n`` of the (voxelised) observed points, a fixed random subset."""
    if n <= 0 or len(obs) <= n:
        return obs
    return obs[np.random.default_rng(seed).choice(len(obs), n, replace=False)]


def align_frame(body_pts: np.ndarray, obs_pts: np.ndarray, cfg: HumanAlignmentConfig):
    """Align one frame: body_pts (N, 3) onto obs_pts (M, 3) -> (scale s, translation d) with the
    aligned body = s * body + d."""
    from scipy.spatial import cKDTree

    obs = _icp_subset(_voxel_down(obs_pts, cfg.voxel), cfg.icp_points, cfg.seed)
    body = _voxel_down(body_pts, cfg.voxel)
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

    from cari4d.geometry.sampling import points_from_barycentric, sample_surface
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
    scales = np.full(T, np.nan)
    offsets = np.full((T, 3), np.nan)
    clouds = {}  # t -> (observed ICP points, visible body points): reused for the global scale
    want_refit = cfg.refit_iters > 0 and cfg.refit_w_depth > 0
    want_proj = want_refit and cfg.refit_w_proj > 0
    refit_pn = {}  # t -> (points, normals) for the depth refit: each frame is read once
    vidx = surface_vertex_subset(body_model, cfg.refit_vertices, cfg.seed) if want_refit else None
    # Visibility of the refit's vertex subset, from the same z-buffer as the ICP samples: scaling
    # about the camera centre keeps the depth order, so it holds for the aligned body too.
    vis = np.zeros((T, len(vidx)), bool) if want_proj else None
    for t in use:
        frame = frames[t]
        if want_refit:
            refit_pn[t] = _points_and_normals(frame, camera, cfg.mask_erode, cfg.refit_normal_step)
        obs = _depth_points(frame, camera, cfg.mask_erode)
        if obs is None or len(obs) < cfg.min_points:
            continue
        verts = track.vertices[t].astype(np.float64)
        pts = points_from_barycentric(verts, faces, face_idx, bary)
        if cfg.visible_only or want_proj:
            zcam, zbuf = _zbuffer(verts, faces, camera, cfg.visibility_downscale)
            if want_proj:
                vis[t] = _visible_in(verts[vidx], zcam, zbuf, cfg.visibility_tol)
            if cfg.visible_only:
                pts = pts[_visible_in(pts, zcam, zbuf, cfg.visibility_tol)]
        if len(pts) < cfg.min_points:
            continue
        clouds[t] = (_icp_subset(_voxel_down(obs, cfg.voxel), cfg.icp_points, cfg.seed), pts)
        # Voxel centroids voxelise to themselves: align_frame gets the same ICP points.
        scales[t], offsets[t] = align_frame(pts, clouds[t][0], cfg)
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
        obs_pts = _refit_points(frames, camera, cfg, T, refit_pn)
        maps = _projective_maps(frames, camera, cfg, T) if want_proj else None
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


def _offsets_for_scale(clouds: dict, T: int, cfg: HumanAlignmentConfig, s: float, frame_scales: np.ndarray,
                       frame_offsets: np.ndarray) -> np.ndarray:
    """(T, 3) translation of each aligned frame for the sequence scale ``s`` (NaN elsewhere);
    clouds[t] = (observed ICP points, visible body points). Each frame starts from its own
    alignment (scale s_t, offset d_t), moved so that the body centre c stays put
    (d = d_t + (s_t - s) c), and runs the fine ICP levels only."""
    from scipy.spatial import cKDTree

    d = np.full((T, 3), np.nan)
    for t, (obs, pts) in clouds.items():
        body = _voxel_down(s * pts, cfg.voxel)
        d0 = frame_offsets[t] + (frame_scales[t] - s) * pts.mean(0)
        d[t] = icp_translation(obs, cKDTree(body), cfg.icp_iterations[1:], cfg.icp_max_dist[1:], t0=d0,
                               tol=cfg.icp_tol)
    return d


def _interp_offsets(d: np.ndarray, known: np.ndarray) -> np.ndarray:
    ts = np.arange(len(d))
    k = np.nonzero(known)[0]
    return np.stack([np.interp(ts, k, d[k, i]) for i in range(3)], -1)


def surface_vertex_subset(body_model, n: int, seed: int = 0) -> np.ndarray:
    """About ``n`` distinct vertex indices spread uniformly over the zero-pose surface (one vertex
    of each of n area-weighted sample faces)."""
    import torch

    from cari4d.geometry.sampling import sample_surface

    with torch.no_grad():
        v = body_model.forward(body_model.zero_params(1), vertices=True).vertices[0].cpu().numpy()
    faces = np.asarray(body_model.faces)
    _, face_idx, _ = sample_surface(v.astype(np.float64), faces, n, seed=seed)
    return np.unique(faces[face_idx, 0])


def _points_and_normals(frame: Frame, camera: Camera, erode: int, step: int):
    """Human-mask depth points (N, 3) with unit normals (N, 3) facing the camera, from central
    differences ``step`` pixels wide on the back-projected depth map (pixels whose neighbours
    are all on the person); None without depth or mask pixels."""
    crop = _mask_crop(frame, max(erode, step) + 1)
    if crop is None:
        return None
    from scipy.ndimage import binary_erosion

    m, depth, r0, c0 = crop
    xyz = _backproject_crop(camera, np.where(m, depth, 0.0), r0, c0)
    m = binary_erosion(m, iterations=max(erode, step))
    # The eroded pixels' neighbours +-step away lie inside the crop: no wrap-around of roll.
    du = np.roll(xyz, -step, 1) - np.roll(xyz, step, 1)
    dv = np.roll(xyz, -step, 0) - np.roll(xyz, step, 0)
    n = np.cross(du[m], dv[m])
    p = xyz[m]
    n /= np.linalg.norm(n, axis=-1, keepdims=True).clip(min=1e-12)
    n *= -np.sign((n * p).sum(-1, keepdims=True) + 1e-12)  # towards the camera
    return p, n


def _refit_points(frames, camera: Camera, cfg: HumanAlignmentConfig, T: int, known: dict | None = None) -> np.ndarray:
    """(T, refit_points, 7) observed depth points: x, y, z, normal (3), weight (0 = padding);
    ``known`` {t: (points, normals) or None} saves reading those frames again."""
    rng = np.random.default_rng(cfg.seed)
    out = np.zeros((T, cfg.refit_points, 7))
    known = known or {}
    for t in range(T):
        pn = known[t] if t in known else _points_and_normals(frames[t], camera, cfg.mask_erode, cfg.refit_normal_step)
        if pn is None or len(pn[0]) < cfg.min_points:
            continue
        pts, nrm = pn
        # One point per voxel (the first), so that near body parts do not dominate.
        inv, _ = _voxel_ids(pts, cfg.voxel)
        _, first = np.unique(inv, return_index=True)
        if len(first) > cfg.refit_points:
            first = rng.choice(first, cfg.refit_points, replace=False)
        k = len(first)
        out[t, :k, :3], out[t, :k, 3:6], out[t, :k, 6] = pts[first], nrm[first], 1.0
    return out


def _projective_maps(frames, camera: Camera, cfg: HumanAlignmentConfig, T: int) -> dict:
    """Depth and human mask of every frame at 1/refit_map_downscale of the image size, for the
    projective term of the refit.

    Returns {"camera": the downscaled camera, "depth" (T, h*w) (0: no depth), "mask" (T, h*w)
    bool (human mask with depth), "has" (T,) bool}."""
    k = max(cfg.refit_map_downscale, 1)
    cam = _downscaled(camera, k)
    h, w = cam.height, cam.width
    depth, mask, has = np.zeros((T, h * w), np.float32), np.zeros((T, h * w), bool), np.zeros(T, bool)
    for t in range(T):
        f = frames[t]
        if f.depth is None or f.human_mask is None:
            continue
        m = np.asarray(f.human_mask, bool)[: h * k: k, : w * k: k][:h, :w]
        if not m.any():
            continue
        d = np.asarray(f.depth, np.float32)[: h * k: k, : w * k: k][:h, :w]
        depth[t], mask[t], has[t] = d.reshape(-1), (m & (d > 0)).reshape(-1), True
    return {"camera": cam, "depth": depth, "mask": mask, "has": has}


def _projective_loss(V, maps: dict, vis, cfg: HumanAlignmentConfig):
    """Mean Geman-McClure of z - depth(pixel of the vertex) over the body vertices V (T, M, 3)
    that were visible (vis (T, M) bool) and project onto the human mask. The depth at the pixel
    is a constant (its image gradient at depth edges would be meaningless): the term moves the
    vertices in depth; their image is held by the 2D term and the nearest-neighbour depth term."""
    import torch

    cam = maps["camera"]
    h, w = cam.height, cam.width
    uv = cam.project(V)
    z = V[..., 2]
    with torch.no_grad():
        ui, vi = uv[..., 0].round().long(), uv[..., 1].round().long()
        inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & maps["has"][:, None]
        idx = (vi.clamp(0, h - 1) * w + ui.clamp(0, w - 1))
        D = torch.gather(maps["depth"], 1, idx)
        on_mask = torch.gather(maps["mask"], 1, idx) & inside
        obs = on_mask & vis & (D > 0)
    r2 = (z - D) ** 2
    return ((r2 / (r2 + cfg.refit_proj_sigma ** 2)) * obs).sum() / obs.sum().clamp(min=1)


def _nearest_vertices(q: np.ndarray, w: np.ndarray, V: np.ndarray) -> np.ndarray:
    """(T, N) index of the nearest of the vertices V[t] (T, M, 3) to each point q[t] (T, N, 3)
    with weight w > 0 (0 for padding). A k-d tree per frame: ~5x cheaper than a dense
    (T, N, M) distance matrix and its argmin here."""
    from scipy.spatial import cKDTree

    nn = np.zeros(q.shape[:2], np.int64)
    for t in range(len(q)):
        k = w[t] > 0
        if k.any():
            nn[t, k] = cKDTree(V[t]).query(q[t, k])[1]
    return nn


def refit_to_depth(params, body_model, target_joints: np.ndarray, obs_points: np.ndarray, camera: Camera,
                   cfg: HumanAlignmentConfig, vidx: np.ndarray | None = None, maps: dict | None = None,
                   vis: np.ndarray | None = None):
    """Refit shape, pose and translation to the depth points, keeping the fit's image.

    L = w_depth * mean GM(|q - nn_body(q)|) over observed points q (obs_points (T, N, 7): point,
        normal, weight) against the body vertices ``vidx`` (Geman-McClure, scale sigma)
      + w_proj * mean GM(z_v - depth(pixel of v)) over those vertices visible in ``vis`` (T, M)
        and on the human mask of ``maps`` (``_projective_maps``; None: no such term)
      + w_2d |proj(J) - proj(J_target)|^2 (px^2) + w_joints |J - J_target|^2 + w_acc |acc(J)|^2
      + pose prior (to the input pose) + knee/elbow limits + shape prior; target_joints (T, J, 3)
    are the scaled fitted joints. The nearest neighbours are recomputed every ``refit_nn_every``
    steps. With ``refit_pelvis_lr_scale`` > 0 a pelvis-only turn (``_PelvisTurn``) is optimised
    too and folded into the returned pose. Returns (params, mean joint distance to target_joints
    in metres).
    """
    import torch

    from cari4d.human.fit import (
        HumanFitConfig, _clamp_shape, cosine_lr, hinge_axes, hinge_limit_loss, shape_prior,
    )

    p = params.clone()
    dev, dt = p.transl.device, p.transl.dtype
    names = ["global_orient", "body_pose", "transl", "shape"]
    p.requires_grad_(names)
    leaves = [getattr(p, n) for n in names]
    _, bounds = shape_prior(body_model, HumanFitConfig())
    tgt = torch.as_tensor(target_joints, dtype=dt, device=dev)
    tgt_uv = camera.project(tgt)
    q = torch.as_tensor(obs_points[..., :3], dtype=dt, device=dev)
    qn = torch.as_tensor(obs_points[..., 3:6], dtype=dt, device=dev)
    qw = torch.as_tensor(obs_points[..., 6], dtype=dt, device=dev)
    q_np, w_np = obs_points[..., :3], obs_points[..., 6]
    if vidx is None:
        vidx = surface_vertex_subset(body_model, cfg.refit_vertices, cfg.seed)
    if maps is not None:
        maps = {k: (torch.as_tensor(v, device=dev) if isinstance(v, np.ndarray) else v) for k, v in maps.items()}
        maps["depth"] = maps["depth"].to(dt)
        vis_t = torch.as_tensor(vis, device=dev)
    shape0, pose0 = p.shape.detach().clone(), p.body_pose.detach().clone()
    with torch.no_grad():
        zero = body_model.forward(body_model.zero_params(1).to(device=dev, dtype=dt), vertices=False).joints[0]
    hinges = [(b, torch.as_tensor(a, dtype=dt, device=dev), torch.as_tensor(d, dtype=dt, device=dev), m)
              for b, a, d, m in hinge_axes(body_model, zero.cpu().numpy())]
    sig2 = cfg.refit_depth_sigma ** 2
    # The whole-body orientation and position are what the depth fixes most; they move faster.
    base = [cfg.refit_lr * cfg.refit_global_lr_scale, cfg.refit_lr]
    groups = [{"params": leaves[:1] + leaves[2:3], "lr": base[0]}, {"params": leaves[1:2] + leaves[3:], "lr": base[1]}]
    turn = None
    if cfg.refit_pelvis_lr_scale > 0 and any(n in body_model.pose_joint_names for n in _ROOT_SPINE):
        turn = _PelvisTurn(p, body_model)
    if turn is not None:
        base.append(cfg.refit_lr * cfg.refit_pelvis_lr_scale)
        groups.append({"params": [turn.delta], "lr": base[-1]})
    opt = torch.optim.Adam(groups)
    for step in range(cfg.refit_iters):
        for g, lr in zip(opt.param_groups, base):
            g["lr"] = cosine_lr(step, cfg.refit_iters, lr)
        opt.zero_grad(set_to_none=True)
        out = body_model.forward(p if turn is None else turn.apply(p), vertices=vidx)
        J, V = out.joints, out.vertices
        if step % max(cfg.refit_nn_every, 1) == 0:
            nn = torch.as_tensor(_nearest_vertices(q_np, w_np, V.detach().cpu().numpy()), device=dev)
        r = q - torch.gather(V, 1, nn[..., None].expand(-1, -1, 3))
        # Point-to-plane (the observed surface's normal): a sparse vertex subset must not pull
        # the body smaller to bring more vertices near the points; a little point-to-point
        # keeps the correspondence from sliding off.
        d2 = (r * qn).sum(-1) ** 2 + cfg.refit_point_to_point * (r ** 2).sum(-1)
        loss = cfg.refit_w_depth * ((d2 / (d2 + sig2)) * qw).sum() / qw.sum().clamp(min=1.0)
        if maps is not None:
            loss = loss + cfg.refit_w_proj * _projective_loss(V, maps, vis_t, cfg)
        loss = loss + cfg.refit_w_2d * ((camera.project(J) - tgt_uv) ** 2).sum(-1).mean()
        loss = loss + cfg.refit_w_joints * ((J - tgt) ** 2).sum(-1).mean()
        if J.shape[0] >= 3:
            loss = loss + cfg.refit_w_acc * ((J[2:] - 2 * J[1:-1] + J[:-2]) ** 2).sum(-1).mean()
        loss = loss + cfg.refit_w_shape * ((p.shape - shape0) ** 2).sum() \
            + 1e-3 * ((p.body_pose - pose0) ** 2).sum(-1).mean()
        if hinges:
            loss = loss + cfg.refit_w_limit * hinge_limit_loss(p.body_pose, hinges, 0.05, 1.0, 0.05)
        loss.backward()
        opt.step()
        _clamp_shape(p, body_model, bounds)
    p = p.detach() if turn is None else turn.apply(p).detach()
    with torch.no_grad():
        err = float((body_model.forward(p, vertices=False).joints - tgt).norm(dim=-1).mean())
    return p, err


_ROOT_SPINE = ("spine05", "spine1")  # the spine bone under the root: anny, SMPL(-H)


class _PelvisTurn:
    """A per-frame rotation ``delta`` of the pelvis alone: the root turns by R(delta) (in its own
    frame) and the first spine bone by R(delta)^-1, so the chest keeps its orientation (its
    position moves by the turn of the short root -> spine offset). Gradient descent on the root
    orientation turns the whole body; this lets the depth turn the hips and legs under a
    fixed upper body (a torso twist that the landmarks put in the pelvis)."""

    def __init__(self, p, body_model):
        import torch

        self.delta = torch.zeros_like(p.global_orient, requires_grad=True)
        names = body_model.pose_joint_names
        self.spine = next(names.index(n) for n in _ROOT_SPINE if n in names)

    def apply(self, p):
        import roma
        import torch

        go = roma.rotvec_composition([p.global_orient, self.delta])
        sp = roma.rotvec_composition([-self.delta, p.body_pose[:, self.spine]])
        pose = torch.cat([p.body_pose[:, :self.spine], sp[:, None], p.body_pose[:, self.spine + 1:]], 1)
        return replace(p, global_orient=go, body_pose=pose)


def refit_to_joints(params, body_model, target_joints: np.ndarray, cfg: HumanAlignmentConfig):
    """Refit shape, pose and translation so that the body's joints match ``target_joints`` (T, J, 3).

    Returns (params, mean joint error in metres).
    """
    import torch

    from cari4d.human.fit import _clamp_shape, cosine_lr

    p = params.clone()
    names = ["global_orient", "body_pose", "transl", "shape"]
    p.requires_grad_(names)
    leaves = [getattr(p, n) for n in names]
    tgt = torch.as_tensor(target_joints, dtype=p.transl.dtype, device=p.transl.device)
    shape0 = p.shape.detach().clone()
    pose0 = p.body_pose.detach().clone()
    opt = torch.optim.Adam(leaves, lr=cfg.refit_lr)
    for step in range(cfg.refit_iters):
        for g in opt.param_groups:
            g["lr"] = cosine_lr(step, cfg.refit_iters, cfg.refit_lr)
        opt.zero_grad(set_to_none=True)
        J = body_model.forward(p, vertices=False).joints
        loss = ((J - tgt) ** 2).sum(-1).mean() * 1e4 + cfg.refit_w_shape * ((p.shape - shape0) ** 2).sum() \
            + 1e-3 * ((p.body_pose - pose0) ** 2).sum(-1).mean()
        loss.backward()
        opt.step()
        _clamp_shape(p, body_model)
    p = p.detach()
    with torch.no_grad():
        err = float((body_model.forward(p, vertices=False).joints - tgt).norm(dim=-1).mean())
    return p, err
