"""Surface samples of a track and the chamfer distances CD-h, CD-o and CD-c (the reference's).

Sampling follows the reference evaluation: the body is sampled afresh on every posed frame
(area-weighted, ``n`` points), the object once on its mesh and posed rigidly; prediction and
ground truth draw independently. A perfect prediction therefore scores the sampling floor
(about 1.4 cm CD-h at 8 196 samples on a body), never 0: figures on our own same-topology
synthetic data are not flattered by a shared draw.

CD-c is the chamfer between the unions of the human and object samples (n + n points each).
Every nearest neighbour into a union is the nearer of the neighbours into its two parts, so the
three distances come from the same part-to-part queries.

Speed (the protocol is unchanged by it): samples are stored in Morton order, so that the KD-tree
queries walk memory in order; the frames' queries run on threads (pykdtree releases the GIL) and
the two tracks are sampled on two threads.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from cari4d.eval.alignment import Similarity
from cari4d.core.types import HOITrack

M_TO_CM = 100.0
CHUNK = 16  # frames sampled per batch
MORTON_BITS = 5  # cells per axis: 2^5 (~6 cm on a body) already gives the whole speed-up


def _spread_bits(x: np.ndarray) -> np.ndarray:
    """Integers < 2^10 with two zero bits inserted after every bit (Morton interleave of one axis)."""
    x = x & 0x3FF
    x = (x | (x << 16)) & 0x30000FF
    x = (x | (x << 8)) & 0x300F00F
    x = (x | (x << 4)) & 0x30C30C3
    return (x | (x << 2)) & 0x9249249


def spatial_order(points: np.ndarray) -> np.ndarray:
    """(..., n, 3) -> (..., n) indices along a Morton curve of each point set's bounding box.

    Samples in this order put neighbouring points next to each other in memory: KD-tree queries
    made in this order, into trees built on points in this order, run ~1.4x faster (fewer cache
    misses). The order is kept under a similarity, so one sort serves every view."""
    # Axis-major copy: numpy's min/max over the point axis of (..., n, 3) is ~7x slower.
    axes = np.ascontiguousarray(np.moveaxis(points, -1, -2))  # (..., 3, n)
    lo = axes.min(-1, keepdims=True)
    span = np.maximum((axes.max(-1, keepdims=True) - lo).max(-2, keepdims=True), 1e-12)
    cells = ((axes - lo) / span * ((1 << MORTON_BITS) - 1)).astype(np.int32)
    key = _spread_bits(cells[..., 0, :]) | (_spread_bits(cells[..., 1, :]) << 1) | (_spread_bits(cells[..., 2, :]) << 2)
    return np.argsort(key.astype(np.uint16), axis=-1, kind="stable")  # 15-bit keys: a radix sort


def _in_spatial_order(points: np.ndarray) -> np.ndarray:
    """(K, n, 3) samples reordered by `spatial_order` (one flat gather: ~1.5x take_along_axis)."""
    K, n = points.shape[:2]
    flat = (spatial_order(points) + (np.arange(K) * n)[:, None]).ravel()
    return points.reshape(-1, 3)[flat].reshape(points.shape)


def sample_posed_surfaces(vertices: np.ndarray, faces: np.ndarray, n: int,
                          rng: np.random.Generator) -> np.ndarray:
    """(K, V, 3) posed meshes -> (K, n, 3) area-weighted samples, an independent draw per mesh."""
    v = np.asarray(vertices)
    faces = np.asarray(faces)
    K, V = v.shape[:2]
    # Areas in float32 (they only weight the faces), gathered coordinate-major: (K, 3, F) rows are
    # contiguous, which makes this step ~2x faster than (K, F, 3); the points are float64.
    vt = np.ascontiguousarray(v.astype(np.float32, copy=False).transpose(0, 2, 1))
    a, b, c = vt[:, :, faces[:, 0]], vt[:, :, faces[:, 1]], vt[:, :, faces[:, 2]]
    e1, e2 = b - a, c - a
    # |e1 x e2| written out: np.cross is several times slower on arrays of this size.
    cx = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    cy = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
    cz = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    areas = np.sqrt(cx * cx + cy * cy + cz * cz).astype(np.float64)  # twice the area; only ratios matter
    total = areas.sum(1, keepdims=True)
    if not np.all(np.isfinite(total)) or np.any(total <= 0):
        raise ValueError("cannot sample a body mesh with zero or non-finite surface area")
    F = areas.shape[1]
    # One searchsorted for all meshes: mesh k's normalised CDF shifted to [k, k + 1].
    cdf = (np.cumsum(areas, 1) / total + np.arange(K)[:, None]).ravel()
    u = rng.random((K, n)) + np.arange(K)[:, None]
    flat = np.searchsorted(cdf, u.ravel(), side="right").clip(0, K * F - 1).reshape(K, n)
    face_idx = (flat - np.arange(K)[:, None] * F).clip(0, F - 1)
    r1, r2 = np.sqrt(rng.random((K, n))), rng.random((K, n))
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], -1)  # uniform on a triangle (Osada 2002)
    # Gathered in the vertices' own precision (float32 in results), combined in float64.
    corners = v.reshape(-1, 3)[faces[face_idx] + (np.arange(K) * V)[:, None, None]].astype(np.float64)
    return (corners[:, :, 0] * bary[..., 0:1] + corners[:, :, 1] * bary[..., 1:2]
            + corners[:, :, 2] * bary[..., 2:3])


@dataclass
class TrackSamples:
    """Samples of one track at the K evaluated frames."""

    human: np.ndarray  # (K, n, 3)
    object: np.ndarray  # (K, n, 3)
    object_local: np.ndarray  # (n, 3) object-frame samples (before pose and alignment)


def track_samples(track: HOITrack, n: int, rng: np.random.Generator, positions: np.ndarray) -> TrackSamples:
    """Body samples drawn on each frame at ``positions``, object samples drawn once and posed."""
    from cari4d.geometry.sampling import sample_surface

    h, o = track.human, track.object
    # Chunks of frames bound the (K, F, 3, 3) triangle array to tens of MB on long sequences.
    human = np.concatenate([_in_spatial_order(sample_posed_surfaces(np.asarray(h.vertices)[positions[i:i + CHUNK]],
                                                                    h.faces, n, rng))
                            for i in range(0, len(positions), CHUNK)])
    local = _in_spatial_order(sample_surface(np.asarray(o.vertices, np.float64), o.faces, n,
                                             seed=int(rng.integers(2**31)))[0][None])[0]
    P = np.asarray(o.pose, np.float64)[positions]
    obj = local @ P[:, :3, :3].transpose(0, 2, 1) + P[:, None, :3, 3]
    return TrackSamples(human, obj, local)


def draw_samples(pred: HOITrack, gt: HOITrack, n: int, seed: int,
                 positions: np.ndarray) -> tuple[TrackSamples, TrackSamples]:
    """Camera-frame samples of the prediction and of the ground truth from two independent streams."""
    gt_rng, pred_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    # Two threads: numpy releases the GIL in the gathers and arithmetic that dominate sampling.
    with ThreadPoolExecutor(min(2, eval_workers())) as pool:
        pred_s = pool.submit(track_samples, pred, n, pred_rng, positions)
        gt_s = pool.submit(track_samples, gt, n, gt_rng, positions)
        return pred_s.result(), gt_s.result()


class _Part:
    """A KD-tree on one part's points in that part's own frame: the body of one frame, or the
    object mesh once for the sequence (its samples are rigid). ``to_local`` maps query points of a
    frame into the tree's frame; ``scale`` turns tree distances into distances of the view."""

    def __init__(self, points: np.ndarray):
        from pykdtree.kdtree import KDTree

        self.points = np.ascontiguousarray(points, np.float64)
        self.tree = KDTree(self.points)
        self.lo, self.hi = self.points.min(0), self.points.max(0)

    def nearest(self, query: np.ndarray, upper: np.ndarray | None = None) -> np.ndarray:
        """Distances of ``query`` (local frame) to the nearest point. With ``upper``, only the points
        whose distance to the bounding box is below their current best are queried, and no farther
        than the largest of those bests; the rest keep ``upper``."""
        query = np.ascontiguousarray(query, np.float64)
        if upper is None:
            return self.tree.query(query, k=1)[0]
        box = np.linalg.norm(np.maximum(self.lo - query, 0) + np.maximum(query - self.hi, 0), axis=1)
        out = upper.copy()
        todo = box < upper
        if todo.any():
            d = self.tree.query(query[todo], k=1, distance_upper_bound=float(upper[todo].max()))[0]
            out[todo] = np.minimum(upper[todo], d)  # inf where nothing is within the bound
        return out


def _inverse(sim: Similarity) -> Similarity:
    return Similarity(1.0 / sim.s, sim.R.T, -(sim.R.T @ sim.t) / sim.s)


def _rigid_inverse(pose: np.ndarray) -> Similarity:
    return Similarity(1.0, pose[:3, :3].T, -pose[:3, :3].T @ pose[:3, 3])


def _frame_chamfers(k: int, t: int, ps: TrackSamples, gs: TrackSamples, parts: tuple[_Part, _Part],
                    poses: tuple[np.ndarray, np.ndarray], views: dict[str, list[Similarity]]) -> dict[str, tuple]:
    """{view: (CD-h, CD-o, CD-c)} in cm at frame ``t`` (sample position ``k``)."""
    gt_obj, pred_obj = parts
    gt_pose, pred_pose = poses
    gh, ph = _Part(gs.human[k]), _Part(ps.human[k])
    to_go = _rigid_inverse(gt_pose[t])
    g_h, g_o = gs.human[k], gs.object[k]
    out = {}
    for view, sims in views.items():
        S = sims[t]
        to_ph = _inverse(S)  # view -> the prediction's camera frame (distances x S.s)
        to_po = Similarity(to_ph.s, pred_pose[t, :3, :3].T @ to_ph.R,
                           pred_pose[t, :3, :3].T @ (to_ph.t - pred_pose[t, :3, 3]))
        p_h, p_o = S.apply(ps.human[k]), S.apply(ps.object[k])  # the prediction in this view
        # Own-part distances (CD-h, CD-o) in view units.
        d_ph = gh.nearest(p_h)
        d_po = gt_obj.nearest(to_go.apply(p_o))
        d_gh = ph.nearest(to_ph.apply(g_h)) * S.s
        d_go = pred_obj.nearest(to_po.apply(g_o)) * S.s
        # Into the other part of the union, only where it can be nearer (CD-c).
        u_ph = gt_obj.nearest(to_go.apply(p_h), d_ph)
        u_po = gh.nearest(p_o, d_po)
        u_gh = pred_obj.nearest(to_po.apply(g_h), d_gh / S.s) * S.s
        u_go = ph.nearest(to_ph.apply(g_o), d_go / S.s) * S.s
        out[view] = ((d_ph.mean() + d_gh.mean()) * M_TO_CM, (d_po.mean() + d_go.mean()) * M_TO_CM,
                     (np.concatenate([u_ph, u_po]).mean() + np.concatenate([u_gh, u_go]).mean()) * M_TO_CM)
    return out


def eval_workers() -> int:
    """Threads of the chamfer queries: the cores this process may use (the KD-tree queries release
    the GIL, so frames run in parallel)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def chamfer_views(pred: HOITrack, gt: HOITrack, ps: TrackSamples, gs: TrackSamples, positions: np.ndarray,
                  views: dict[str, list[Similarity]], workers: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """CD-h, CD-o, CD-c (cm) of the prediction moved by each view's per-frame similarities.

    ``ps`` and ``gs`` are camera-frame samples at ``positions``. Every tree is built once and serves
    all views: the ground truth's body per frame, the prediction's body per frame in its camera
    frame (a view's query points are mapped back by the inverse similarity), and each object once
    in its own frame. Frames run on ``workers`` threads (0: `eval_workers`).
    Returns {view: {"cd_h" | "cd_o" | "cd_c": (T,) with NaN off ``positions``}}.
    """
    T = pred.num_frames
    out = {v: {k: np.full(T, np.nan) for k in ("cd_h", "cd_o", "cd_c")} for v in views}
    parts = (_Part(gs.object_local), _Part(ps.object_local))
    poses = (np.asarray(gt.object.pose, np.float64), np.asarray(pred.object.pose, np.float64))

    def frame(kt):
        return _frame_chamfers(kt[0], kt[1], ps, gs, parts, poses, views)

    with ThreadPoolExecutor(workers or eval_workers()) as pool:
        for t, values in zip(positions, pool.map(frame, enumerate(positions))):
            for view, (cd_h, cd_o, cd_c) in values.items():
                out[view]["cd_h"][t], out[view]["cd_o"][t], out[view]["cd_c"][t] = cd_h, cd_o, cd_c
    return out
