"""Loss terms of the contact-aware joint optimisation (docs/method.md §5), on plain tensors.

Every term returns a scalar that is a *mean over frames* of a per-frame quantity, so that the
balance between terms does not depend on the window length. Units are stated per term: the
weights of docs/method.md §5 (contact 200, j2d 0.03, mask 0.002, pen 2.0, acc 1000, translation prior 100)
multiply these values, except the mask term's, whose unit differs from the reference's
(`JointOptConfig.w_mask`). Only torch is imported here; this module is imported by heavy code only.

The body signed-distance proxy of the penetration term is in `cari4d.joint.penetration`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cari4d.geometry.gather import take, take2


# ----------------------------------------------------------------------------------------------
# Contact, 2D joints, acceleration, translation prior


def contact_loss(hand_points: torch.Tensor, object_points: torch.Tensor | None, active: torch.Tensor,
                 reduce: str = "min", object_fn=None, nearest: torch.Tensor | None = None,
                 offset: torch.Tensor | None = None) -> torch.Tensor:
    """Squared distance (m^2) from each hand to the nearest posed object surface sample.

    hand_points (B, H, P, 3) camera frame (H hands, P contact points per hand); object_points
    (B, N, 3); active (B, H) float weights (1 where contact is predicted). For each hand the
    distance is the ``min`` over its contact points (the hand touches with whichever point is
    closest; pulling all of them onto the surface would crush the hand) or the ``mean``.
    ``object_fn`` (frame (M,), sample (M,)) -> (M, 3), if given, poses the chosen samples with
    gradients, so ``object_points`` may be a detached tensor (only the search uses it).
    ``nearest`` (B, H, P) long, if given, is each hand point's nearest sample, found by the
    caller (`track_nearest`); the search is skipped and ``object_points`` may be None.
    ``offset`` (H, P) metres, if given, is each hand point's depth under the skin: the point is
    pulled to that distance from the surface, (d - offset)^2, so that the skin, not the joint
    inside the finger, touches the object (with offset 0 the fingers end up inside it).
    Returns sum over hands of active * d^2, averaged over the B frames.
    """
    B = hand_points.shape[0]
    t, h = (active > 0).nonzero(as_tuple=True)  # only (frame, hand) pairs in contact are evaluated
    if len(t) == 0:
        return hand_points.sum() * 0.0
    x = take2(hand_points, t, h)  # (n, P, 3)
    if nearest is not None:
        q = take2(nearest, t, h)  # (n, P)
        tq = t[:, None].expand_as(q)
        ys = object_fn(tq.reshape(-1), q.reshape(-1)).reshape(*q.shape, 3) if object_fn is not None \
            else take2(object_points, tq, q)
        d = _offset_sq(x - ys, None if offset is None else take(offset, h))
        per_hand = d.amin(-1) if reduce == "min" else d.mean(-1)
        return (take2(active, t, h) * per_hand).sum() / B
    # Only the nearest sample of each hand point gets a gradient (as through cdist + amin): the
    # search runs without autograd and only the chosen pairs are differentiated.
    with torch.no_grad():
        d2 = sq_dist_rows(x, object_points[t])  # (n, P, N), less |x|^2
        if reduce == "min":  # one (hand point, sample) pair per hand; amin first: argmin is slow
            dmin = d2.amin(-1) + x.pow(2).sum(-1)  # (n, P) squared distance to the nearest sample
            if offset is not None:
                dmin = (dmin.clamp_min(0).sqrt() - offset[h]).pow(2)
            p = dmin.argmin(-1, keepdim=True)  # (n, 1)
            q = d2.gather(1, p[..., None].expand(-1, -1, d2.shape[-1])).argmin(-1)  # (n, 1)
        else:
            p = torch.arange(x.shape[1], device=x.device).expand(len(t), -1)
            q = d2.min(-1).indices
    xs = x.gather(1, p[..., None].expand(-1, -1, 3))
    tq = t[:, None].expand_as(q)
    ys = object_fn(tq.reshape(-1), q.reshape(-1)).reshape(*q.shape, 3) if object_fn is not None \
        else object_points[tq, q]
    off = None if offset is None else offset[h].gather(1, p)
    d = _offset_sq(xs - ys, off)
    per_hand = d[:, 0] if reduce == "min" else d.mean(-1)
    return (active[t, h] * per_hand).sum() / B


def hand_penetration_loss(signed: torch.Tensor, active: torch.Tensor,
                          offset: torch.Tensor | None = None) -> torch.Tensor:
    """Squared depth (m^2) by which hand points sit closer to the object's inside than their skin.

    signed (B, H, P) signed distance of each hand point to the object, negative inside; active
    (B, H) weights; ``offset`` (H, P) each point's depth under the skin (0 if None): below it
    the skin is inside the object. The contact term alone cannot see this: its unsigned distance
    has a second zero one skin depth inside the surface.
    Returns the sum over points and active hands, averaged over the B frames.
    """
    r = 0.0 if offset is None else offset
    depth = (r - signed).clamp_min(0.0).pow(2).sum(-1)  # (B, H)
    return (active * depth).sum() / signed.shape[0]


class SDFGrid:
    """Signed distance of a closed mesh sampled on a regular grid (its own frame), looked up
    trilinearly; differentiable in the query points. Outside the grid the distance to the grid's
    box is added to the border value, so far points stay outside."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, resolution: int = 64, margin: float = 0.03,
                 dtype=None, device=None):
        from cari4d.geometry.mesh_query import signed_distance

        V = np.asarray(vertices, np.float64)
        lo, hi = V.min(0) - margin, V.max(0) + margin
        axes = [np.linspace(lo[i], hi[i], resolution) for i in range(3)]
        g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        sd = signed_distance(g, V, faces).reshape((resolution,) * 3)  # [x, y, z]
        dtype = dtype or torch.float32
        # grid_sample reads volumes as (D, H, W) = (z, y, x) and coordinates as (x, y, z)
        self.volume = torch.as_tensor(sd.transpose(2, 1, 0).copy(), dtype=dtype, device=device)[None, None]
        self.lo = torch.as_tensor(lo, dtype=dtype, device=device)
        self.hi = torch.as_tensor(hi, dtype=dtype, device=device)
        self.voxel = float((hi - lo).max() / (resolution - 1))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """(..., 3) points -> (...) signed distance (m), negative inside."""
        u = 2.0 * (x - self.lo) / (self.hi - self.lo) - 1.0
        val = torch.nn.functional.grid_sample(self.volume, u.reshape(1, -1, 1, 1, 3), mode="bilinear",
                                              padding_mode="border", align_corners=True)
        beyond = (x - torch.maximum(torch.minimum(x, self.hi), self.lo)).norm(dim=-1)
        return val.reshape(x.shape[:-1]) + beyond


def _offset_sq(diff: torch.Tensor, offset: torch.Tensor | None) -> torch.Tensor:
    """(|diff| - offset)^2, or |diff|^2 without an offset; diff (..., 3), offset diff.shape[:-1]."""
    sq = diff.pow(2).sum(-1)
    if offset is None:
        return sq
    return (sq.add(1e-12).sqrt() - offset).pow(2)  # eps: the sqrt's gradient at 0


def sq_dist_rows(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """|y|^2 - 2 x.y (n, P, N) for x (n, P, D), y (n, N, D): the squared distances less |x|^2,
    which does not change a search over y. One bmm and one in-place add (on CPU these passes
    over (n, P, N) are the cost; cdist adds a sqrt, a clamp and the |x|^2 term)."""
    d = torch.bmm(-2.0 * x, y.transpose(1, 2))
    return d.add_(y.pow(2).sum(-1)[:, None])


def nearest_sq_dist(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Squared distance from each x (n, P, D) to its nearest y (n, N, D) -> (n, P).

    The nearest neighbour is searched without autograd and only the chosen pairs are
    differentiated: the same value and gradient as ``cdist(x, y).pow(2).amin(-1)`` (which
    back-propagates through the argmin only) without the (n, P, N) backward pass.
    """
    with torch.no_grad():
        idx = sq_dist_rows(x, y).min(-1).indices  # (n, P); faster than argmin on CPU
    near = torch.gather(y, 1, idx[..., None].expand(*idx.shape, y.shape[-1]))
    return (x - near).pow(2).sum(-1)


def knn_graph(points: torch.Tensor, k: int) -> torch.Tensor:
    """(N, k) indices of each point's k nearest points (itself first) among points (N, D)."""
    k = min(k, points.shape[0])
    return torch.cdist(points, points).topk(k, -1, largest=False).indices


def nearest_index(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Index (n, P) of the nearest y (n, N, D) of each x (n, P, D), no autograd."""
    with torch.no_grad():
        return sq_dist_rows(x, y).min(-1).indices


def track_nearest(x: torch.Tensor, y: torch.Tensor, current: torch.Tensor, graph: torch.Tensor,
                  hops: int = 1) -> torch.Tensor:
    """Up to ``hops`` hops of a greedy nearest-neighbour search on a k-NN graph of the y samples,
    no autograd.

    x (n, P, D) query points; y (n, N, D) the samples now;
    current (n, P) each query's nearest sample from an earlier step; graph (N, k) sample
    neighbours (`knn_graph`, itself first). Returns (n, P): per hop, the nearest of the current
    sample's neighbours (stops early when no query moves).
    The samples move by a fraction of their spacing per step, so the true nearest neighbour is
    almost always among the old one's neighbours; the caller runs an exact search
    (`nearest_index`) every few steps to bound what a miss can cost.
    """
    with torch.no_grad():
        rows = torch.arange(current.shape[0], device=y.device)[:, None, None]
        # one coordinate at a time: a size-2/3 last axis makes every pass slow on CPUs
        comp = [y[..., c].contiguous() for c in range(y.shape[-1])]
        for _ in range(hops):
            cand = take(graph, current)  # (n, P, k)
            d = sum((x[..., c, None] - take2(yc, rows, cand)).pow(2) for c, yc in enumerate(comp))
            best = d.argmin(-1, keepdim=True)
            nxt = cand.gather(-1, best)[..., 0]
            if torch.equal(nxt, current):
                break
            current = nxt
        return current


def joints2d_loss(joints: torch.Tensor, fx: float, fy: float, cx: float, cy: float,
                  uv: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean squared pixel error (px^2) of projected joints against detected keypoints.

    joints (B, K, 3) camera frame, already gathered to the keypoints' joints; uv (B, K, 2) pixels;
    valid (B, K) float (0 for keypoints below the confidence gate or without a body joint).
    The mean is over valid keypoints of the window (0 when there are none).
    """
    z = joints[..., 2].clamp(min=1e-3)
    proj = torch.stack([fx * joints[..., 0] / z + cx, fy * joints[..., 1] / z + cy], -1)
    err = (proj - uv).pow(2).sum(-1)
    return (valid * err).sum() / valid.sum().clamp(min=1.0)


def acceleration_loss(x: torch.Tensor) -> torch.Tensor:
    """Mean squared second difference (m^2 / frame^4) of a trajectory x (B, ..., 3) over frames.

    Per frame the squared norms are averaged over the points; frames are the first axis.
    Returns 0 for fewer than 3 frames.
    """
    if x.shape[0] < 3:
        return x.sum() * 0.0
    acc = x[2:] - 2.0 * x[1:-1] + x[:-2]
    return acc.pow(2).sum(-1).mean()


def translation_prior(t: torch.Tensor, t0: torch.Tensor) -> torch.Tensor:
    """Mean over frames (and points) of the squared distance (m^2) of t (B, ..., 3) to t0: the
    object translation, or body joints, held near their initial values."""
    return (t - t0).pow(2).sum(-1).mean()


def rotation_prior(R: torch.Tensor, R0: torch.Tensor) -> torch.Tensor:
    """Mean over frames of 2 (1 - cos angle(R, R0)), the squared angle (rad^2) for small angles, of
    rotations R (B, 3, 3) to R0: the object's rotation held near the tracked one."""
    return 0.5 * (R - R0).pow(2).sum((-2, -1)).mean()


# ----------------------------------------------------------------------------------------------
# Occlusion-aware mask term as a 2D chamfer against distance transforms


@dataclass
class MaskTargets:
    """Per-frame mask targets in a square ROI, precomputed once from the masks (numpy -> torch).

    dt (T, S, S): distance (full-image pixels) to the nearest pixel where the object may appear
    (object mask or human mask: an object point hidden behind the person is not an error), sampled
    on the ROI grid; roi (T, 4) = (x0, y0, x1, y1) full-image pixel coordinates of the ROI corners
    (centres of its first/last sample), and ``scale`` = roi_pixels / (object size x (1 + 2
    margin)); pixels (T, M, 2) samples of the object-only pixels
    (object mask minus human mask), the pixels a projected object must cover; pix_valid (T, M);
    has_mask (T,) frames with an object mask; scale (T,) ROI pixels per image pixel: the loss is
    measured in pixels of a fixed-size object ROI (256 px in the reference), so that its weight does
    not depend on the image resolution or on the object's distance.
    """

    dt: torch.Tensor
    roi: torch.Tensor
    pixels: torch.Tensor
    pix_valid: torch.Tensor
    has_mask: torch.Tensor
    scale: torch.Tensor
    area: torch.Tensor  # (T,) object-only mask area in ROI pixels

    def to(self, device) -> "MaskTargets":
        return MaskTargets(*(getattr(self, f).to(device)
                             for f in ("dt", "roi", "pixels", "pix_valid", "has_mask", "scale", "area")))


def build_mask_targets(object_masks, human_masks, image_size: tuple[int, int], roi_size: int = 128,
                       n_pixels: int = 128, roi_margin: float = 0.25, seed: int = 0,
                       roi_pixels: float = 256.0) -> MaskTargets:
    """Distance transforms and pixel samples of the occlusion-aware object masks.

    object_masks: (T, H, W) bool array or a length-T sequence of (H, W) bool | None (None or an
    empty mask: no mask term on that frame); human_masks likewise or None. image_size (H, W).
    The ROI is the bounding box of the mask (and of the person's pixels next to it) grown by
    ``roi_margin`` of the mask's size on each side, made square; the distance transform is computed at full resolution and resampled bilinearly on
    a ``roi_size`` grid, so its values stay in full-image pixels (``scale`` converts them).
    """
    import cv2
    from scipy import ndimage

    H, W = image_size
    T = len(object_masks)
    rng = np.random.default_rng(seed)
    dt = np.zeros((T, roi_size, roi_size), np.float32)
    roi = np.zeros((T, 4), np.float32)
    roi[:, 2:] = 1.0
    pixels = np.zeros((T, n_pixels, 2), np.float32)
    pix_valid = np.zeros((T, n_pixels), np.float32)
    has_mask = np.zeros(T, bool)
    scale = np.ones(T, np.float32)
    area = np.zeros(T, np.float32)
    for t in range(T):  # one distance transform per frame
        m = object_masks[t]
        if m is None or not np.any(m):
            continue
        m = np.asarray(m, bool)
        h = None if human_masks is None else human_masks[t]
        h = np.zeros_like(m) if h is None else np.asarray(h, bool)
        ys, xs = np.nonzero(m)
        size = max(xs.max() - xs.min(), ys.max() - ys.min()) + 1.0
        cxm, cym = 0.5 * (xs.max() + xs.min()), 0.5 * (ys.max() + ys.min())
        # The hidden part of the object may reach past its visible mask: the ROI also takes in the
        # person's pixels up to one object size around the mask.
        yy0, xx0 = int(max(cym - size, 0)), int(max(cxm - size, 0))
        hy, hx = np.nonzero(h[yy0 : int(cym + size) + 1, xx0 : int(cxm + size) + 1])
        ax = np.concatenate([xs, hx + xx0])
        ay = np.concatenate([ys, hy + yy0])
        half = 0.5 * (max(ax.max() - ax.min(), ay.max() - ay.min()) + 1.0) + roi_margin * size
        cxm, cym = 0.5 * (ax.max() + ax.min()), 0.5 * (ay.max() + ay.min())
        x0, y0, x1, y1 = cxm - half, cym - half, cxm + half, cym + half
        # OpenCV's exact ("precise") L2 transform: the same float32 values as scipy's EDT, 5x faster.
        d = cv2.distanceTransform((~(m | h)).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        gx = np.linspace(x0, x1, roi_size)
        gy = np.linspace(y0, y1, roi_size)
        yy, xx = np.meshgrid(gy, gx, indexing="ij")
        inside = ndimage.map_coordinates(d, [yy.clip(0, H - 1), xx.clip(0, W - 1)], order=1)
        # Outside the image the nearest allowed pixel is at least as far as the image border.
        outside = np.hypot(xx - xx.clip(0, W - 1), yy - yy.clip(0, H - 1))
        dt[t] = inside + outside
        roi[t] = (x0, y0, x1, y1)
        scale[t] = roi_pixels / (size * (1.0 + 2.0 * roi_margin))
        oy, ox = np.nonzero(m & ~h)
        area[t] = len(ox) * scale[t] ** 2
        if len(ox):
            pick = rng.choice(len(ox), size=min(n_pixels, len(ox)), replace=False)
            pixels[t, : len(pick)] = np.stack([ox[pick], oy[pick]], -1)
            pix_valid[t, : len(pick)] = 1.0
        has_mask[t] = True
    return MaskTargets(torch.from_numpy(dt), torch.from_numpy(roi), torch.from_numpy(pixels),
                       torch.from_numpy(pix_valid), torch.from_numpy(has_mask), torch.from_numpy(scale),
                       torch.from_numpy(area))


def sample_roi_map(maps: torch.Tensor, roi: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of per-frame ROI maps (B, S, S) at pixels uv (B, N, 2) -> (B, N).

    Outside the ROI the value at the clamped position plus the distance to the ROI is returned, so
    the distance keeps growing (and keeps its gradient) for points far from the mask.
    """
    lo, hi = roi[:, None, :2], roi[:, None, 2:]
    g = (uv - lo) / (hi - lo) * 2.0 - 1.0  # align_corners=True: -1 / +1 are the first / last sample
    gc = g.clamp(-1.0, 1.0)
    val = torch.nn.functional.grid_sample(maps[:, None], gc[:, :, None, :], mode="bilinear",
                                          padding_mode="border", align_corners=True)[:, 0, :, 0]
    excess = ((g - gc) * 0.5 * (hi - lo)).norm(dim=-1)
    return val + excess


def mask_chamfer_loss(uv: torch.Tensor, targets_dt: torch.Tensor, targets_roi: torch.Tensor,
                      pixels: torch.Tensor, pix_valid: torch.Tensor, has_mask: torch.Tensor,
                      scale: torch.Tensor | None = None, area: torch.Tensor | None = None,
                      tolerance: torch.Tensor | float = 0.0, nearest: torch.Tensor | None = None) -> torch.Tensor:
    """Occlusion-aware 2D chamfer (px^2) between projected object surface points and the mask.

    uv (B, N, 2) projected object surface samples. Two directions, each a mean of squared pixel
    distances: projected points -> allowed region (object or human mask, distance-transform
    lookup), and object-only mask pixels -> nearest projected point (so the object cannot shrink
    away in depth or slide off part of its mask). Averaged over frames that have a mask.
    ``scale`` (B,) multiplies the distances (image pixels -> ROI pixels); None = 1. ``area`` (B,)
    multiplies each frame's means: the term then approximates a *sum* over the object's ROI
    pixels (px^4), on the scale of the reference's summed silhouette error (M - I S)^2.
    ``tolerance`` (B,) or float, image pixels: a mask pixel this close to a projected point counts
    as covered; it removes the floor (and its bias) that the finite point spacing leaves.
    ``nearest`` (B, M) long, if given, is each mask pixel's nearest projected point, found by the
    caller (`track_nearest`); the search is skipped.
    """
    w = has_mask.to(uv.dtype)
    # A mask pixel is inside when its centre is: the silhouette edge lies half a pixel further out.
    a = torch.relu(sample_roi_map(targets_dt, targets_roi, uv) - 0.5).pow(2).mean(-1)
    tol = torch.as_tensor(tolerance, dtype=uv.dtype, device=uv.device).reshape(-1, 1)
    if nearest is None:
        sq = nearest_sq_dist(pixels, uv)
    else:
        rows = torch.arange(uv.shape[0], device=uv.device)[:, None]
        sq = (pixels - take2(uv, rows, nearest)).pow(2).sum(-1)
    d2 = torch.relu(sq.clamp(min=1e-12).sqrt() - tol).pow(2)  # (B, M)
    b = (pix_valid * d2).sum(-1) / pix_valid.sum(-1).clamp(min=1.0)
    per_frame = a + b if scale is None else (a + b) * scale.pow(2)
    if area is not None:
        per_frame = per_frame * area
    return (w * per_frame).sum() / w.sum().clamp(min=1.0)
