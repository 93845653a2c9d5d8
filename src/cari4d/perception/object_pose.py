"""Object 6-DoF pose hypotheses: the generator protocol, the hypotheses it returns and the image
helpers its backends share.

A :class:`PoseHypothesisGenerator` returns K ranked ``(pose, score)`` hypotheses (best first) for
one observation, either from scratch (``register``) or around a previous pose (``track``). Both
work in RGB-D mode (``obs.depth`` set) and RGB-only mode (``obs.depth is None``). The backends are
`builtin_pose` (the default) and `foundationpose`; `factory.make_pose_generator` picks one by name.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Protocol, runtime_checkable

import numpy as np

from cari4d.core.types import Camera, Frame


# --------------------------------------------------------------------------------------- data types


@dataclass
class PoseObservation:
    """What a generator sees of one frame. ``depth is None`` means RGB-only mode."""

    camera: Camera
    rgb: np.ndarray  # (H, W, 3) uint8
    mask: np.ndarray  # (H, W) bool, observed object mask
    depth: np.ndarray | None = None  # (H, W) float metres, 0 = invalid
    human_mask: np.ndarray | None = None  # (H, W) bool, pixels where the human may hide the object

    @classmethod
    def from_frame(cls, frame: Frame, camera: Camera, use_depth: bool = True, human_mask=None) -> "PoseObservation":
        mask = frame.object_mask
        if mask is None:
            mask = np.zeros(camera.size, bool)
        hm = human_mask if human_mask is not None else frame.human_mask
        depth = frame.depth if use_depth else None
        return cls(camera, frame.rgb, np.asarray(mask, bool), depth, None if hm is None else np.asarray(hm, bool))

    def rgb_only(self) -> "PoseObservation":
        return PoseObservation(self.camera, self.rgb, self.mask, None, self.human_mask)

    @property
    def mode(self) -> str:
        return "rgbd" if self.depth is not None else "rgb"


@dataclass
class PoseHypotheses:
    """K hypotheses ranked best first. ``poses (K, 4, 4)`` object -> camera, ``scores (K,)`` higher = better."""

    poses: np.ndarray
    scores: np.ndarray
    mode: np.ndarray | None = None  # (K,) str, "rgbd" / "rgb" / "track", where each one came from

    def __post_init__(self):
        self.poses = np.asarray(self.poses, np.float64).reshape(-1, 4, 4)
        self.scores = np.asarray(self.scores, np.float64).reshape(-1)
        if self.mode is None:
            self.mode = np.array([""] * len(self.scores), dtype=object)
        self.mode = np.asarray(self.mode, dtype=object).reshape(-1)

    def __len__(self) -> int:
        return len(self.scores)

    def __iter__(self) -> Iterator[tuple[np.ndarray, float]]:
        return iter(zip(self.poses, self.scores.tolist()))

    @classmethod
    def empty(cls) -> "PoseHypotheses":
        return cls(np.zeros((0, 4, 4)), np.zeros(0))

    def ranked(self) -> "PoseHypotheses":
        order = np.argsort(-self.scores, kind="stable")
        return PoseHypotheses(self.poses[order], self.scores[order], self.mode[order])

    def top(self, k: int) -> "PoseHypotheses":
        return PoseHypotheses(self.poses[:k], self.scores[:k], self.mode[:k])

    @staticmethod
    def concat(items: list["PoseHypotheses"]) -> "PoseHypotheses":
        items = [h for h in items if len(h)]
        if not items:
            return PoseHypotheses.empty()
        return PoseHypotheses(np.concatenate([h.poses for h in items]), np.concatenate([h.scores for h in items]),
                              np.concatenate([h.mode for h in items]))

    @staticmethod
    def interleave(items: list["PoseHypotheses"]) -> "PoseHypotheses":
        """Ranked lists merged by rank (scores of different modes are not comparable)."""
        items = [h for h in items if len(h)]
        if not items:
            return PoseHypotheses.empty()
        order = [(i, r) for r in range(max(len(h) for h in items)) for i, h in enumerate(items) if r < len(h)]
        return PoseHypotheses(np.stack([items[i].poses[r] for i, r in order]),
                              np.array([items[i].scores[r] for i, r in order]),
                              np.array([items[i].mode[r] for i, r in order], dtype=object))


@runtime_checkable
class PoseHypothesisGenerator(Protocol):
    """Backends: ``builtin`` (this module), ``foundationpose`` (:mod:`cari4d.perception.foundationpose`)."""

    name: str

    def register(self, obs: PoseObservation, mesh, seed: int = 0) -> PoseHypotheses:
        """K ranked hypotheses from scratch; ``seed`` varies the search for re-registration."""

    def track(self, obs: PoseObservation, mesh, previous: np.ndarray) -> PoseHypotheses:
        """K ranked hypotheses near ``previous (4, 4)``; the first is the tracked pose."""


# ----------------------------------------------------------------------------------------- helpers


def cluster_poses(poses: np.ndarray, order: np.ndarray | None = None, angle_deg: float = 10.0,
                  dist: float = 0.1) -> np.ndarray:
    """Greedy non-maximum suppression: indices of poses (in ``order``) with no earlier kept pose within
    ``angle_deg`` AND ``dist`` metres. poses (N, 4, 4) -> (M,) int indices into poses."""
    n = len(poses)
    order = np.arange(n) if order is None else np.asarray(order)
    if n == 0:
        return order[:0]
    R = poses[order, :3, :3]
    t = poses[order, :3, 3]
    cos_thr = np.cos(np.radians(angle_deg))
    # trace(R_i^T R_j) = 1 + 2 cos(angle)
    tr = np.einsum("iab,jab->ij", R, R)
    close = ((tr - 1.0) / 2.0 > cos_thr) & (np.linalg.norm(t[:, None] - t[None], axis=-1) < dist)
    keep = np.zeros(len(order), bool)
    suppressed = np.zeros(len(order), bool)
    for i in range(len(order)):  # N is at most a few hundred hypotheses
        if suppressed[i]:
            continue
        keep[i] = True
        suppressed |= close[i]
    return order[keep]


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3) via roma."""
    import roma
    import torch

    rv = np.asarray(rv, np.float64)
    return roma.rotvec_to_rotmat(torch.from_numpy(rv.reshape(-1, 3))).numpy().reshape(*rv.shape[:-1], 3, 3)


def mask_roi(mask: np.ndarray, margin: float, min_side: float = 8.0) -> tuple[float, float, float, float] | None:
    """Square ``(x0, y0, x1, y1)`` around the mask's bbox, enlarged by ``margin``; None for an empty mask."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    cx, cy = (xs.min() + xs.max()) / 2.0, (ys.min() + ys.max()) / 2.0
    side = max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1, min_side) * margin
    return (cx - side / 2 + 0.5, cy - side / 2 + 0.5, cx + side / 2 + 0.5, cy + side / 2 + 0.5)


def sample_into_roi(img: np.ndarray, roi, size: int, fill=0) -> np.ndarray:
    """Nearest-neighbour resample of a full image into the (size, size) crop ``roi`` (Camera.crop grid)."""
    x0, y0, x1, y1 = roi
    s = (np.arange(size) + 0.5) / size
    u = np.round(x0 + s * (x1 - x0) - 0.5).astype(np.int64)
    v = np.round(y0 + s * (y1 - y0) - 0.5).astype(np.int64)
    H, W = img.shape[:2]
    ok = (v[:, None] >= 0) & (v[:, None] < H) & (u[None] >= 0) & (u[None] < W)
    out = img[v.clip(0, H - 1)][:, u.clip(0, W - 1)]
    out = np.where(ok.reshape(ok.shape + (1,) * (out.ndim - 2)), out, fill)
    return out.astype(img.dtype)


def filter_depth(depth: np.ndarray, mask: np.ndarray, radius: int = 2, sigma_range: float = 0.02,
                 erode_px_at_1m: float = 2.0, max_depth: float = 3.8) -> np.ndarray:
    """Eroded (radius shrinking with distance, so small far objects survive) and bilateral-filtered
    depth restricted to ``mask``; (H, W) -> (H, W) with 0 = invalid. Works on the mask's bbox only."""
    from scipy import ndimage

    out = np.zeros(depth.shape, np.float64)
    valid = mask & (depth > 0) & (depth < max_depth)
    if not valid.any():
        return out
    ys, xs = np.nonzero(valid)
    y0, y1 = max(ys.min() - radius - 1, 0), min(ys.max() + radius + 2, depth.shape[0])
    x0, x1 = max(xs.min() - radius - 1, 0), min(xs.max() + radius + 2, depth.shape[1])
    d = depth[y0:y1, x0:x1].astype(np.float64)
    v = valid[y0:y1, x0:x1]
    r_er = int(round(erode_px_at_1m / max(float(np.median(d[v])), 1e-3)))
    if r_er > 0:
        ve = ndimage.binary_erosion(v, iterations=r_er)
        if ve.sum() >= 0.3 * v.sum():
            v = ve
    dz = np.where(v, d, 0.0)
    num = np.zeros_like(d)
    den = np.zeros_like(d)
    pad = np.pad(dz, radius)
    h, w = d.shape
    sig_s = max(radius / 2.0, 0.5)
    for oy in range(-radius, radius + 1):  # (2r+1)^2 shifted copies, not a per-pixel loop
        for ox in range(-radius, radius + 1):
            nb = pad[radius + oy : radius + oy + h, radius + ox : radius + ox + w]
            wgt = np.exp(-(ox * ox + oy * oy) / (2 * sig_s**2)) * np.exp(-((nb - dz) ** 2) / (2 * sigma_range**2))
            wgt = wgt * (nb > 0)
            num += wgt * nb
            den += wgt
    filt = np.where(v & (den > 0), num / np.maximum(den, 1e-12), 0.0)
    out[y0:y1, x0:x1] = filt
    return out
