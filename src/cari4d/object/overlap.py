"""How a rendered object mask overlaps the observed one where the person does not hide it."""

from __future__ import annotations

import numpy as np


def occlusion_aware_iou(rendered: np.ndarray, observed: np.ndarray, human: np.ndarray | None) -> np.ndarray:
    """rendered (K, H, W) bool, observed (H, W) bool, human (H, W) bool | None -> (K,) IoU with the human
    pixels removed from both masks (0 where both are empty)."""
    free = np.ones(observed.shape, bool) if human is None else ~human
    mj = rendered & free[None]
    mo = (observed & free)[None]
    inter = (mj & mo).sum((1, 2))
    union = (mj | mo).sum((1, 2))
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def visibility_of(rendered: np.ndarray, human: np.ndarray | None) -> np.ndarray:
    """(K, H, W) rendered masks -> (K,) fraction not covered by the human mask (0 when nothing renders)."""
    area = rendered.sum((1, 2))
    if human is None:
        return (area > 0).astype(np.float64)
    free = (rendered & ~human[None]).sum((1, 2))
    return np.where(area > 0, free / np.maximum(area, 1), 0.0)


def _downsample_mask(m: np.ndarray, f: int, h: int, w: int) -> np.ndarray:
    if f == 1:
        return m[:h, :w].astype(bool)
    return m[: h * f, : w * f].reshape(h, f, w, f).mean((1, 3)) >= 0.5
