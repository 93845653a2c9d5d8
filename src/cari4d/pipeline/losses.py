"""Loss terms of the contact-aware joint optimisation (METHOD.md section 5), on plain tensors.

Every term returns a scalar that is a *mean over frames* of a per-frame quantity, so that the
balance between terms does not depend on the window length. Units are stated per term: the
weights of METHOD.md (contact 200, j2d 0.03, mask 0.002, pen 2.0, acc 1000, translation prior 100)
multiply these values. Only torch is imported here; this module is imported by heavy code only.

The body signed-distance proxy used by the penetration term also lives here: a union of tapered
capsules ("round cones") around the bone segments between joints, whose radii are fitted once to
the rest mesh (`fit_capsules`), so that the SDF follows the body from its joints alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


# ----------------------------------------------------------------------------------------------
# Contact, 2D joints, acceleration, translation prior


def contact_loss(hand_points: torch.Tensor, object_points: torch.Tensor, active: torch.Tensor,
                 reduce: str = "min") -> torch.Tensor:
    """Squared distance (m^2) from each hand to the nearest posed object surface sample.

    hand_points (B, H, P, 3) camera frame (H hands, P contact points per hand); object_points
    (B, N, 3); active (B, H) float weights (1 where contact is predicted). For each hand the
    distance is the ``min`` over its contact points (the hand touches with whichever point is
    closest; pulling all of them onto the surface would crush the hand) or the ``mean``.
    Returns sum over hands of active * d^2, averaged over the B frames.
    """
    B = hand_points.shape[0]
    t, h = (active > 0).nonzero(as_tuple=True)  # only (frame, hand) pairs in contact are evaluated
    if len(t) == 0:
        return hand_points.sum() * 0.0
    d2 = torch.cdist(hand_points[t, h], object_points[t]).pow(2).amin(-1)  # (n, P)
    per_hand = d2.amin(-1) if reduce == "min" else d2.mean(-1)
    return (active[t, h] * per_hand).sum() / B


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
    """Mean over frames of the squared distance (m^2) of the object translation t (B, 3) to t0."""
    return (t - t0).pow(2).sum(-1).mean()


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
    for t in range(T):  # one distance transform per frame; scipy has no batched EDT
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
        d = ndimage.distance_transform_edt(~(m | h)).astype(np.float32)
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
                      tolerance: torch.Tensor | float = 0.0) -> torch.Tensor:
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
    """
    w = has_mask.to(uv.dtype)
    # A mask pixel is inside when its centre is: the silhouette edge lies half a pixel further out.
    a = torch.relu(sample_roi_map(targets_dt, targets_roi, uv) - 0.5).pow(2).mean(-1)
    tol = torch.as_tensor(tolerance, dtype=uv.dtype, device=uv.device).reshape(-1, 1)
    d2 = torch.relu(torch.cdist(pixels, uv).amin(-1) - tol).pow(2)  # (B, M)
    b = (pix_valid * d2).sum(-1) / pix_valid.sum(-1).clamp(min=1.0)
    per_frame = a + b if scale is None else (a + b) * scale.pow(2)
    if area is not None:
        per_frame = per_frame * area
    return (w * per_frame).sum() / w.sum().clamp(min=1.0)


# ----------------------------------------------------------------------------------------------
# Body SDF proxy: tapered capsules on the bone segments


@dataclass
class CapsuleProxy:
    """Union of tapered capsules between joints: segment k goes from joint ``start[k]`` to joint
    ``end[k]`` with radius ``r0[k]`` at the start and ``r1[k]`` at the end (metres).

    Fitted once on the rest mesh (`fit_capsules`); evaluated on posed joints (T, J, 3).
    """

    start: np.ndarray  # (K,) int
    end: np.ndarray  # (K,) int
    r0: np.ndarray  # (K,) float
    r1: np.ndarray  # (K,) float
    fit_rmse: float = 0.0  # metres, RMS of the proxy SDF at the rest-mesh vertices

    @property
    def num_segments(self) -> int:
        return int(len(self.start))


def segment_sdf(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor, r0: torch.Tensor,
                r1: torch.Tensor) -> torch.Tensor:
    """Approximate signed distance (m) of points to tapered capsules, element-wise.

    points, a, b (..., 3); r0, r1 (...). The distance to the segment minus the radius interpolated
    at the closest point; exact for equal radii, a close approximation for gentle tapers.
    """
    ab = b - a
    s = (((points - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-12)).clamp(0.0, 1.0)
    closest = a + s[..., None] * ab
    d = (points - closest).pow(2).sum(-1).clamp(min=1e-12).sqrt()
    return d - (r0 + s * (r1 - r0))


def capsule_sdf(points: torch.Tensor, joints: torch.Tensor, proxy: CapsuleProxy) -> torch.Tensor:
    """Dense proxy SDF of the body (union = min over capsules): points (B, N, 3), joints (B, J, 3)
    -> (B, N). Memory O(B N K); use `PenetrationPairs` inside the optimisation loop."""
    dev, dt = points.device, points.dtype
    st, en = torch.as_tensor(proxy.start, device=dev), torch.as_tensor(proxy.end, device=dev)
    r0 = torch.as_tensor(proxy.r0, device=dev, dtype=dt)
    r1 = torch.as_tensor(proxy.r1, device=dev, dtype=dt)
    a, b = joints[:, st][:, None], joints[:, en][:, None]  # (B, 1, K, 3)
    return segment_sdf(points[:, :, None], a, b, r0, r1).amin(-1)


def skeleton_segments(rest_joints: np.ndarray, parents, exclude=()) -> tuple[np.ndarray, np.ndarray]:
    """Bone segments (parent -> child) with non-zero rest length, skipping joints in ``exclude``.

    rest_joints (J, 3); parents (J,) int, -1 for roots. Returns (start (K,), end (K,)).
    """
    parents = np.asarray(parents)
    ex = set(int(j) for j in exclude)
    child = np.arange(len(parents))
    keep = (parents >= 0)
    keep &= np.array([c not in ex and int(p) not in ex for c, p in zip(child, parents)])
    length = np.linalg.norm(rest_joints[child] - rest_joints[parents.clip(0)], axis=-1)
    keep &= length > 1e-3
    return parents[keep].astype(np.int64), child[keep].astype(np.int64)


def fit_capsules(rest_vertices: np.ndarray, rest_joints: np.ndarray, start: np.ndarray, end: np.ndarray,
                 vertex_mask: np.ndarray | None = None, min_radius: float = 0.004,
                 radius_scale: float = 1.0, inscribe_quantile: float | None = None) -> CapsuleProxy:
    """Fit per-segment start/end radii to the rest mesh by least squares.

    rest_vertices (V, 3), rest_joints (J, 3), segments start/end (K,). Each vertex (where
    ``vertex_mask``, default all) is assigned to its nearest segment; on each segment the vertex
    distances d are fitted as r0 (1 - s) + r1 s in the projection parameter s. With
    ``inscribe_quantile`` q the fit is lowered until only a fraction q of the segment's vertices
    lies inside the capsule (an inner approximation that never claims free space near the body,
    e.g. q = 0.05). ``radius_scale`` grows (> 1) or shrinks the radii. Returns the proxy with its
    RMS SDF at the vertices.
    """
    v = torch.as_tensor(rest_vertices, dtype=torch.float64)
    if vertex_mask is not None:
        v = v[torch.as_tensor(vertex_mask, dtype=torch.bool)]
    j = torch.as_tensor(rest_joints, dtype=torch.float64)
    a, b = j[start], j[end]  # (K, 3)
    K = len(start)
    best_d = torch.full((len(v),), float("inf"), dtype=torch.float64)
    best_k = torch.zeros(len(v), dtype=torch.long)
    best_s = torch.zeros(len(v), dtype=torch.float64)
    for c in range(0, len(v), 2048):  # chunks bound the (chunk, K) memory
        p = v[c : c + 2048, None]
        ab = b - a
        s = (((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-12)).clamp(0, 1)
        d = (p - (a + s[..., None] * ab)).norm(dim=-1)  # (n, K)
        dmin, k = d.min(-1)
        best_d[c : c + 2048], best_k[c : c + 2048] = dmin, k
        best_s[c : c + 2048] = s.gather(1, k[:, None])[:, 0]
    r0 = np.full(K, min_radius)
    r1 = np.full(K, min_radius)
    for k in range(K):  # K ~ 100 tiny least-squares problems
        sel = best_k == k
        if int(sel.sum()) < 2:
            continue
        s, d = best_s[sel].numpy(), best_d[sel].numpy()
        A = np.stack([1.0 - s, s], -1)
        if np.ptp(s) < 0.2:  # vertices only near one end: a sphere is all the data supports
            r0[k] = r1[k] = d.mean()
        else:
            sol, *_ = np.linalg.lstsq(A, d, rcond=None)
            r0[k], r1[k] = sol
        if inscribe_quantile is not None:
            shift = np.quantile(d - (r0[k] * (1.0 - s) + r1[k] * s), inscribe_quantile)
            r0[k], r1[k] = r0[k] + shift, r1[k] + shift
    r0 = np.maximum(r0 * radius_scale, min_radius)
    r1 = np.maximum(r1 * radius_scale, min_radius)
    proxy = CapsuleProxy(np.asarray(start), np.asarray(end), r0, r1)
    sdf = capsule_sdf(v[None].float(), j[None].float(), proxy)[0]
    proxy.fit_rmse = float(sdf.pow(2).mean().sqrt())
    return proxy


class PenetrationPairs:
    """Sparse (frame, object point, capsule) candidates for the penetration term.

    Evaluating every object point against every capsule in every step costs O(T N K); only pairs
    closer than ``margin`` matter, and poses move by millimetres per Adam step, so the candidate
    set is recomputed (without gradients) every few steps and the loss evaluated on it.
    """

    def __init__(self, proxy: CapsuleProxy, margin: float = 0.05, chunk: int = 2_000_000,
                 clearance: float = 0.0):
        self.proxy = proxy
        self.margin = margin + clearance
        self.clearance = clearance
        self.chunk = chunk
        self.t = self.n = self.k = None

    @torch.no_grad()
    def refresh(self, points: torch.Tensor, joints: torch.Tensor) -> int:
        """Recompute the candidates. points (T, N, 3) posed object samples, joints (T, J, 3).
        Returns the number of candidate pairs."""
        dev, dt = points.device, points.dtype
        p = self.proxy
        st, en = torch.as_tensor(p.start, device=dev), torch.as_tensor(p.end, device=dev)
        r0 = torch.as_tensor(p.r0, device=dev, dtype=dt)
        r1 = torch.as_tensor(p.r1, device=dev, dtype=dt)
        a, b = joints[:, st], joints[:, en]  # (T, K, 3)
        reach = torch.maximum(r0, r1) + self.margin
        lo = torch.minimum(a, b) - reach[:, None]
        hi = torch.maximum(a, b) + reach[:, None]
        olo, ohi = points.amin(1), points.amax(1)  # (T, 3)
        # Broad phase: capsule bounding boxes against the object's bounding box, per frame.
        hit = ((lo <= ohi[:, None]) & (hi >= olo[:, None])).all(-1)  # (T, K)
        tk = hit.nonzero()
        ts, ns, ks = [], [], []
        N = points.shape[1]
        step = max(1, self.chunk // max(N, 1))
        for c in range(0, len(tk), step):
            t, k = tk[c : c + step, 0], tk[c : c + step, 1]
            sdf = segment_sdf(points[t], a[t, k][:, None], b[t, k][:, None], r0[k][:, None], r1[k][:, None])
            i, n = (sdf < self.margin).nonzero(as_tuple=True)
            ts.append(t[i]), ns.append(n), ks.append(k[i])
        cat = lambda xs: torch.cat(xs) if xs else torch.zeros(0, dtype=torch.long, device=dev)  # noqa: E731
        self.t, self.n, self.k = cat(ts), cat(ns), cat(ks)
        return int(len(self.t))

    def loss(self, points: torch.Tensor, joints: torch.Tensor, frame0: int) -> torch.Tensor:
        """Penetration (m^2): per frame the sum over object points of ReLU(clearance - sdf)^2,
        where sdf is the min over candidate capsules; averaged over the window. A small clearance
        makes up for the proxy's shortfall between its spheres.

        points (B, N, 3), joints (B, J, 3) of window frames frame0 .. frame0 + B - 1.
        """
        B, N = points.shape[:2]
        if self.t is None:
            raise RuntimeError("PenetrationPairs.refresh must be called before loss")
        sel = (self.t >= frame0) & (self.t < frame0 + B)
        t, n, k = self.t[sel] - frame0, self.n[sel], self.k[sel]
        if len(t) == 0:
            return points.sum() * 0.0
        p = self.proxy
        dev, dt = points.device, points.dtype
        st, en = torch.as_tensor(p.start, device=dev)[k], torch.as_tensor(p.end, device=dev)[k]
        r0 = torch.as_tensor(p.r0, device=dev, dtype=dt)[k]
        r1 = torch.as_tensor(p.r1, device=dev, dtype=dt)[k]
        sdf = segment_sdf(points[t, n], joints[t, st], joints[t, en], r0, r1)
        flat = t * N + n
        # Where capsules overlap (at joints) a point is only as deep as in its shallowest capsule.
        per_point = torch.full((B * N,), float("inf"), device=dev, dtype=dt)
        per_point = per_point.scatter_reduce(0, flat, sdf, "amin", include_self=False)
        depth = torch.relu(self.clearance - per_point[torch.isfinite(per_point)])
        return depth.pow(2).sum() / B
