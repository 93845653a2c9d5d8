"""The builtin object pose backend: FoundationPose-style, no learned parts (docs/method.md §2).

Steps:

1. rotations: ``n_views`` view directions x ``n_inplane`` spins (40 x 6 = 240), clustered at 30 deg;
2. translation: ray through the mask centre at the median masked depth (RGB-D) or at the distance
   where the mesh's extent matches the mask's size (RGB-only);
3. render-and-compare: every hypothesis is rendered in a small crop around the mask (``roi_size``
   px); its translation is corrected so that the rendered mask centre (and median depth, or area in
   RGB-only mode) matches the observation;
4. RGB-D: point-to-plane ICP of the masked depth points against the front-facing model surface
   (scipy cKDTree in the object frame, batched over hypotheses); RGB-only: a local random search
   over small rotations of the best hypotheses scored by render-and-compare;
5. score = mask IoU - w_depth x clipped depth residual - w_color x chromaticity difference
   (pixels covered by the human mask are ignored), ranked, clustered (10 deg, 0.1 m), top K.

Tracking refines the previous pose and ``track_perturbations`` random perturbations of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cari4d.core.types import Camera
from cari4d.perception.object_pose import (
    PoseHypotheses,
    PoseObservation,
    cluster_poses,
    filter_depth,
    mask_roi,
    rotvec_to_matrix,
    sample_into_roi,
)


@dataclass
class BuiltinPoseConfig:
    n_views: int = 40  # icosphere / Fibonacci view directions (docs/method.md §2: >= 40)
    n_inplane: int = 6  # in-plane spins (60 degree steps)
    grid_cluster_deg: float = 30.0  # the rotation grid is clustered at this angle
    num_output: int = 16  # K hypotheses returned
    output_cluster_deg: float = 10.0  # docs/method.md §2: cluster (10 deg, 0.1 m)
    output_cluster_dist: float = 0.1
    roi_size: int = 64  # render-and-compare crop side in px
    roi_margin: float = 1.5  # crop = mask bbox x this
    align_iters: int = 2  # translation corrections from rendered mask centre / depth / area
    icp_iters: int = 10
    icp_points: int = 400  # observed depth points used by ICP
    model_points: int = 2000  # model surface samples (KD-tree in the object frame)
    icp_max_corr_start: float = 0.5  # correspondence cut-off, x object diameter, first iteration
    icp_max_corr_end: float = 0.05  # ... last iteration
    icp_polish_iters: int = 4
    icp_huber: float = 0.01  # metres, robust weight threshold of point-to-plane residuals
    icp_coarse_iters: int = 4  # every hypothesis gets this many ICP iterations on icp_coarse_points
    icp_coarse_points: int = 150
    icp_refine_top: int = 24  # the best this many then get icp_iters iterations on icp_points
    rgb_refine_top: int = 8  # RGB-only: hypotheses refined by local rotation search
    rgb_refine_iters: int = 8
    rgb_refine_deg: float = 16.0  # first pattern-search step; shrinks when no step improves
    w_depth: float = 1.0
    w_color: float = 1.0
    depth_clip: float = 0.03  # metres; per-pixel depth residual is clipped here, then normalised
    depth_radius: int = 2  # bilateral filter radius (docs/method.md §1)
    depth_sigma: float = 0.02
    erode_px_at_1m: float = 2.0
    max_depth: float = 3.8  # docs/method.md §2: far plane (8 m in the wild)
    min_mask_px: int = 10  # fewer observed pixels than this: no registration possible
    track_perturbations: int = 7
    track_rot_deg: float = 8.0
    track_trans: float = 0.02  # metres
    track_output: int = 8
    track_align_iters: int = 2
    track_icp_iters: int = 10
    track_icp_points: int = 200  # observed depth points used by tracking's ICP
    track_polish_top: int = 2  # the best this many tracked poses get icp_polish_iters on icp_points
    icp_tol: float = 2e-5  # ICP stops once every hypothesis's update is below this (rad / m)
    seed: int = 0


@dataclass
class _Model:
    diameter: float
    points: np.ndarray  # (N, 3) object frame
    normals: np.ndarray  # (N, 3)
    tree: object
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None

    def __post_init__(self):
        self.points_normals = np.concatenate([self.points, self.normals], -1)  # (N, 6)


@dataclass
class _RoiObs:
    camera: Camera  # crop camera
    roi: tuple
    scale: float  # crop px per full-image px
    mask: np.ndarray  # (S, S) bool, observed object pixels not covered by the human
    free: np.ndarray  # (S, S) bool, pixels not covered by the human
    depth: np.ndarray | None  # (S, S) filtered depth, 0 invalid
    chroma: np.ndarray  # (S, S, 3)
    points: np.ndarray | None  # (N, 3) observed camera-frame points for ICP
    area: float
    centroid: np.ndarray  # (2,) crop px
    median_depth: float


def _masked_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(K, H, W) values, (K, H, W) bool -> (K,) float64 median of each image's masked values (nan if
    none), by one sort of all images in their own dtype (masked-out pixels sorted to the end as inf;
    float32 sorts 2x faster than float64)."""
    K = len(values)
    v = np.sort(np.where(mask, values, values.dtype.type(np.inf)).reshape(K, -1), axis=1)
    n = mask.reshape(K, -1).sum(1)
    lo = v[np.arange(K), np.clip((n - 1) // 2, 0, None)].astype(np.float64)
    hi = v[np.arange(K), np.clip(n // 2, 0, None)]
    return np.where(n > 0, (lo + hi) / 2.0, np.nan)


def _solve_spd(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, n, n) symmetric positive definite, (K, n) -> (K, n) solutions by Gaussian elimination
    batched over K (LAPACK's per-matrix calls cost ~0.5 ms each for 6x6 systems here)."""
    A, b = A.copy(), b.copy()
    n = A.shape[-1]
    for i in range(n):  # over the 6 unknowns, not over data
        f = A[:, i + 1 :, i] / A[:, i, i, None]
        A[:, i + 1 :, i:] -= f[:, :, None] * A[:, None, i, i:]
        b[:, i + 1 :] -= f * b[:, i, None]
    x = np.zeros_like(b)
    for i in range(n - 1, -1, -1):
        x[:, i] = (b[:, i] - (A[:, i, i + 1 :] * x[:, i + 1 :]).sum(-1)) / A[:, i, i]
    return x


def _chroma(rgb: np.ndarray) -> np.ndarray:
    c = rgb.astype(np.float64) + 1.0
    return c / c.sum(-1, keepdims=True)


class BuiltinPoseGenerator:
    """Render-and-compare + ICP pose hypotheses on the CPU (see the module docstring)."""

    name = "builtin"

    def __init__(self, cfg: BuiltinPoseConfig | None = None):
        self.cfg = cfg or BuiltinPoseConfig()
        self._models: dict[int, tuple[object, _Model]] = {}
        self._grid: np.ndarray | None = None

    # ---- setup
    def _model(self, mesh) -> _Model:
        key = id(mesh.vertices)
        hit = self._models.get(key)
        if hit is not None and hit[0] is mesh.vertices:
            return hit[1]
        from scipy.spatial import cKDTree

        from cari4d.geometry.sampling import sample_surface

        V = np.asarray(mesh.vertices, np.float64)
        F = np.asarray(mesh.faces, np.int64)
        pts, fidx, _ = sample_surface(V, F, self.cfg.model_points, seed=0)
        tri = V[F[fidx]]
        nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
        diam = float(np.linalg.norm(V.max(0) - V.min(0)))
        colors = getattr(mesh, "vertex_colors", None)
        m = _Model(diam, pts, nrm, cKDTree(pts), V, F, None if colors is None else np.asarray(colors, np.uint8))
        if len(self._models) > 64:
            self._models.clear()
        self._models[key] = (mesh.vertices, m)
        return m

    def rotation_grid(self, seed: int = 0) -> np.ndarray:
        """(N, 3, 3) clustered object->camera rotations; ``seed`` > 0 rotates the whole grid randomly
        by up to half a grid step (a different sampling for re-registration)."""
        from cari4d.geometry.rotations import view_rotations

        if self._grid is None:
            R = view_rotations(self.cfg.n_views, self.cfg.n_inplane)
            P = np.tile(np.eye(4), (len(R), 1, 1))
            P[:, :3, :3] = R
            keep = cluster_poses(P, angle_deg=self.cfg.grid_cluster_deg, dist=np.inf)
            self._grid = R[np.sort(keep)]
        if seed == 0:
            return self._grid
        rng = np.random.default_rng(seed)
        ax = rng.standard_normal(3)
        ax /= np.linalg.norm(ax)
        ang = np.radians(self.cfg.grid_cluster_deg) * (0.25 + 0.25 * rng.random())
        return np.matmul(self._grid, rotvec_to_matrix(ax * ang))

    # ---- observation in the crop
    def _roi_obs(self, obs: PoseObservation, model: _Model) -> _RoiObs | None:
        cfg = self.cfg
        free_full = np.ones(obs.mask.shape, bool) if obs.human_mask is None else ~obs.human_mask
        vis_mask = obs.mask & free_full
        if vis_mask.sum() < cfg.min_mask_px:
            return None
        # Crop around the full object mask (human pixels included) so occluded parts stay inside.
        roi = mask_roi(obs.mask, cfg.roi_margin)
        S = cfg.roi_size
        cam = obs.camera.crop(roi, (S, S))
        scale = S / (roi[2] - roi[0])
        m = sample_into_roi(vis_mask, roi, S, False)
        free = sample_into_roi(free_full, roi, S, True)
        chroma = _chroma(sample_into_roi(np.asarray(obs.rgb)[..., :3], roi, S, 0))
        depth = points = None
        med = float("nan")
        if obs.depth is not None:
            dfilt = filter_depth(np.asarray(obs.depth, np.float64), vis_mask, cfg.depth_radius, cfg.depth_sigma,
                                 cfg.erode_px_at_1m, cfg.max_depth)
            if (dfilt > 0).sum() >= cfg.min_mask_px:
                depth = sample_into_roi(dfilt, roi, S, 0.0)
                vs, us = np.nonzero(dfilt > 0)
                rng = np.random.default_rng(cfg.seed)
                if len(vs) > cfg.icp_points:
                    sel = rng.choice(len(vs), cfg.icp_points, replace=False)
                    vs, us = vs[sel], us[sel]
                z = dfilt[vs, us]
                c = obs.camera
                points = np.stack([(us - c.cx) / c.fx * z, (vs - c.cy) / c.fy * z, z], -1)
                med = float(np.median(dfilt[dfilt > 0]))
        ys, xs = np.nonzero(m)
        if len(xs) == 0:
            return None
        return _RoiObs(cam, roi, scale, m, free, depth, chroma, points, float(len(xs)),
                       np.array([xs.mean(), ys.mean()]), med)

    # ---- render-and-compare
    def _render(self, cam: Camera, model: _Model, poses: np.ndarray, maps=None):
        from cari4d.geometry.render import render_object_poses

        return render_object_poses(cam, model.vertices, model.faces, poses, vertex_colors=model.colors, maps=maps)

    def _evaluate(self, ro: _RoiObs, model: _Model, poses: np.ndarray, color: bool = True) -> dict:
        """Render poses (K, 4, 4) in the crop; per-hypothesis stats and score (without the colour
        term when ``color`` is False: translation alignment needs only masks and depth)."""
        cfg = self.cfg
        color = color and model.colors is not None and cfg.w_color > 0
        out = self._render(ro.camera, model, poses, ("instance", "depth", "rgb") if color else ("instance", "depth"))
        rend = (out.instance >= 0) & ro.free[None]  # (K, S, S)
        inter = (rend & ro.mask[None]).sum((1, 2))
        union = (rend | ro.mask[None]).sum((1, 2))
        iou = inter / np.maximum(union, 1)
        area = rend.sum((1, 2)).astype(np.float64)
        # column and row counts times their index: integer sums, as exact as summing u over pixels
        cen = np.stack([rend.sum(1) @ np.arange(rend.shape[2]), rend.sum(2) @ np.arange(rend.shape[1])],
                       -1) / np.maximum(area, 1)[:, None]
        both = rend & ro.mask[None]
        depth_term = np.zeros(len(poses))
        med_r = np.full(len(poses), np.nan)
        rdepth = out.depth.astype(np.float64)
        if ro.depth is not None:
            ok = both & (ro.depth[None] > 0) & (rdepth > 0)
            res = np.clip(np.abs(rdepth - ro.depth[None]), 0, cfg.depth_clip) / cfg.depth_clip
            n_ok = ok.sum((1, 2))
            depth_term = np.where(n_ok > 0, (res * ok).sum((1, 2)) / np.maximum(n_ok, 1), 1.0)
            med_r = _masked_median(out.depth, rend & (out.depth > 0))
        color_term = np.zeros(len(poses))
        if color:
            diff = np.abs(_chroma(out.rgb[..., :3]) - ro.chroma[None]).sum(-1) / (2.0 / 3.0)
            nb = both.sum((1, 2))
            color_term = np.where(nb > 0, (diff * both).sum((1, 2)) / np.maximum(nb, 1), 1.0)
        score = iou - cfg.w_depth * depth_term - cfg.w_color * color_term
        return dict(iou=iou, area=area, centroid=cen, median_depth=med_r, depth_term=depth_term,
                    color_term=color_term, score=score)

    def _align_translation(self, ro: _RoiObs, model: _Model, poses: np.ndarray, rgbd: bool,
                           iters: int | None = None) -> np.ndarray:
        """Shift translations so rendered mask centre, and median depth (RGB-D) or area (RGB), match."""
        poses = poses.copy()
        cam = ro.camera
        for _ in range(self.cfg.align_iters if iters is None else iters):
            ev = self._evaluate(ro, model, poses, color=False)
            seen = ev["area"] > 0
            t = poses[:, :3, 3]
            z = t[:, 2].copy()
            if rgbd and np.isfinite(ro.median_depth):
                dz = np.where(seen & np.isfinite(ev["median_depth"]), ro.median_depth - ev["median_depth"], 0.0)
                z_new = z + dz
            else:
                ratio = np.sqrt(np.maximum(ev["area"], 1.0) / ro.area)
                z_new = np.where(seen, z * ratio, z)
            # Object centre's pixel moves by the mask-centre offset; re-cast through the new depth.
            u_c = cam.fx * t[:, 0] / z + cam.cx + np.where(seen, ro.centroid[0] - ev["centroid"][:, 0], 0.0)
            v_c = cam.fy * t[:, 1] / z + cam.cy + np.where(seen, ro.centroid[1] - ev["centroid"][:, 1], 0.0)
            z_new = np.clip(z_new, 0.05, None)
            poses[:, 0, 3] = (u_c - cam.cx) / cam.fx * z_new
            poses[:, 1, 3] = (v_c - cam.cy) / cam.fy * z_new
            poses[:, 2, 3] = z_new
        return poses

    def _icp(self, ro: _RoiObs, model: _Model, poses: np.ndarray, iters: int | None = None,
             n_points: int | None = None) -> np.ndarray:
        """Batched point-to-plane ICP of observed points against front-facing model points."""
        cfg = self.cfg
        P = ro.points if n_points is None else ro.points[:n_points]  # (N, 3) camera frame, random order
        poses = poses.copy()
        K = len(poses)
        n_it = cfg.icp_iters if iters is None else iters
        kn = 4
        # Everything in the object frame (dot products are rotation invariant): no rotation of the
        # kn neighbours per hypothesis, and the 6x6 systems map back by blockdiag(R, R).
        for it in range(n_it):
            frac = it / max(n_it - 1, 1)
            max_d = model.diameter * (cfg.icp_max_corr_start * (1 - frac) + cfg.icp_max_corr_end * frac)
            R, t = poses[:, :3, :3], poses[:, :3, 3]
            q = np.einsum("kni,kij->knj", P[None] - t[:, None], R)  # R^T (p - t), (K, N, 3)
            # k nearest model points; the first front-facing one is used (the camera sees one side).
            dist, idx = model.tree.query(q.reshape(-1, 3), k=kn)
            idx = idx.reshape(K, -1, kn)
            dist = dist.reshape(K, -1, kn)
            eye = -np.einsum("kji,kj->ki", R, t)  # camera centre in the object frame
            pn = model.points_normals[idx]  # (K, N, kn, 6): one gather instead of two
            mo, no = pn[..., :3], pn[..., 3:]
            front = ((mo - eye[:, None, None]) * no).sum(-1) < 0
            first = np.argmax(front, axis=-1)  # 0 when none is front-facing (rejected below)
            kk, nn = np.ogrid[:K, : q.shape[1]]
            mc, nc = mo[kk, nn, first], no[kk, nn, first]
            ok = front[kk, nn, first] & (dist[kk, nn, first] < max_d)
            r = ((q - mc) * nc).sum(-1)  # (K, N)
            w = ok * np.where(np.abs(r) < cfg.icp_huber, 1.0, cfg.icp_huber / np.maximum(np.abs(r), 1e-12))
            J = np.concatenate([np.cross(mc, nc), nc], -1)  # (K, N, 6) object frame
            Jw = J * w[..., None]
            A = np.einsum("kni,knj->kij", Jw, J) + 1e-6 * np.eye(6)
            b = np.einsum("kni,kn->ki", Jw, r)
            x = _solve_spd(A, b)
            x[ok.sum(1) < 6] = 0.0
            if np.abs(x).max() < cfg.icp_tol:
                break
            dR = rotvec_to_matrix(np.einsum("kij,kj->ki", R, x[:, :3]))
            poses[:, :3, :3] = np.matmul(dR, R)
            poses[:, :3, 3] = t + np.einsum("kij,kj->ki", R, x[:, 3:])
        return poses

    def _rgb_refine(self, ro: _RoiObs, model: _Model, poses: np.ndarray, scores: np.ndarray) -> tuple:
        """Pattern search over rotations about the object centre (+-step about each camera axis, step
        halving) scored by render-and-compare; translations re-aligned to the mask after each step."""
        cfg = self.cfg
        best, best_s = poses.copy(), scores.copy()
        ang = np.radians(cfg.rgb_refine_deg)
        M = len(poses)
        axes = np.concatenate([np.eye(3), -np.eye(3)])  # (6, 3)
        for _ in range(cfg.rgb_refine_iters):
            dR = rotvec_to_matrix(axes * ang)  # (6, 3, 3)
            cand = np.repeat(best[:, None], 6, 1).copy()
            cand[:, :, :3, :3] = np.matmul(dR[None], best[:, None, :3, :3])
            cand = cand.reshape(-1, 4, 4)
            sc = self._evaluate(ro, model, cand)["score"].reshape(M, 6)
            j = sc.argmax(1)
            better = sc[np.arange(M), j] > best_s
            best[better] = cand.reshape(M, 6, 4, 4)[np.arange(M), j][better]
            if better.any():
                best[better] = self._align_translation(ro, model, best[better], rgbd=False)
                best_s[better] = self._evaluate(ro, model, best[better])["score"]
            else:
                ang /= 2.0
            ang = ang if better.all() else ang / 1.5
        return best, best_s

    def _finish(self, poses: np.ndarray, scores: np.ndarray, mode: str, k: int) -> PoseHypotheses:
        order = np.argsort(-scores, kind="stable")
        keep = cluster_poses(poses, order, self.cfg.output_cluster_deg, self.cfg.output_cluster_dist)[:k]
        return PoseHypotheses(poses[keep], scores[keep], np.array([mode] * len(keep), dtype=object))

    # ---- protocol
    def register(self, obs: PoseObservation, mesh, seed: int = 0) -> PoseHypotheses:
        cfg = self.cfg
        model = self._model(mesh)
        ro = self._roi_obs(obs, model)
        if ro is None:
            return PoseHypotheses.empty()
        rgbd = ro.points is not None
        R = self.rotation_grid(seed)
        K = len(R)
        poses = np.tile(np.eye(4), (K, 1, 1))
        poses[:, :3, :3] = R
        cam = obs.camera
        u = ro.roi[0] + (ro.centroid[0] + 0.5) / ro.scale - 0.5
        v = ro.roi[1] + (ro.centroid[1] + 0.5) / ro.scale - 0.5
        if rgbd:
            z0 = ro.median_depth + 0.25 * model.diameter  # centre lies behind the visible surface
        else:
            # Mesh extent vs mask size: a sphere of the model's diameter covering the mask's area.
            px = np.sqrt(ro.area / np.pi) * 2.0 / ro.scale
            z0 = cam.fx * model.diameter * 0.8 / max(px, 1.0)
        poses[:, :3, 3] = [(u - cam.cx) / cam.fx * z0, (v - cam.cy) / cam.fy * z0, z0]
        poses = self._align_translation(ro, model, poses, rgbd)
        if rgbd:
            # Coarse ICP on every hypothesis, then a full ICP on the best few.
            poses = self._icp(ro, model, poses, cfg.icp_coarse_iters, cfg.icp_coarse_points)
            scores = self._evaluate(ro, model, poses)["score"]
            top = np.argsort(-scores)[: cfg.icp_refine_top]
            poses[top] = self._icp(ro, model, poses[top])
            # ICP on flat faces can stall sliding along them: re-centre on the mask, then polish.
            poses[top] = self._icp(ro, model, self._align_translation(ro, model, poses[top], True), cfg.icp_polish_iters)
            scores[top] = self._evaluate(ro, model, poses[top])["score"]
        else:
            scores = self._evaluate(ro, model, poses)["score"]
            top = np.argsort(-scores)[: cfg.rgb_refine_top]
            poses[top], scores[top] = self._rgb_refine(ro, model, poses[top], scores[top])
        return self._finish(poses, scores, obs.mode, cfg.num_output)

    def track(self, obs: PoseObservation, mesh, previous: np.ndarray) -> PoseHypotheses:
        cfg = self.cfg
        previous = np.asarray(previous, np.float64)
        model = self._model(mesh)
        ro = self._roi_obs(obs, model)
        if ro is None:  # nothing observed (e.g. fully occluded): the pose is held
            return PoseHypotheses(previous[None], np.zeros(1), np.array(["track"], dtype=object))
        rng = np.random.default_rng(cfg.seed)
        n = cfg.track_perturbations
        poses = np.repeat(previous[None], n + 1, 0)
        rv = rng.standard_normal((n, 3))
        rv *= (np.radians(cfg.track_rot_deg) * rng.random((n, 1))) / np.linalg.norm(rv, axis=-1, keepdims=True)
        poses[1:, :3, :3] = np.einsum("kij,jl->kil", rotvec_to_matrix(rv), previous[:3, :3])
        poses[1:, :3, 3] += rng.uniform(-1, 1, (n, 3)) * cfg.track_trans
        rgbd = ro.points is not None
        poses = self._align_translation(ro, model, poses, rgbd, cfg.track_align_iters)
        if rgbd:
            poses = self._icp(ro, model, poses, cfg.track_icp_iters, cfg.track_icp_points)
            scores = self._evaluate(ro, model, poses)["score"]
            if cfg.track_polish_top > 0:  # the cheap ICP above used fewer points: polish the best
                top = np.argsort(-scores)[: cfg.track_polish_top]
                poses[top] = self._icp(ro, model, poses[top], cfg.icp_polish_iters)
                scores[top] = self._evaluate(ro, model, poses[top])["score"]
        else:
            scores = self._evaluate(ro, model, poses)["score"]
            top = np.argsort(-scores)[: max(1, cfg.rgb_refine_top // 2)]
            poses[top], scores[top] = self._rgb_refine(ro, model, poses[top], scores[top])
        return self._finish(poses, scores, "track", cfg.track_output)
