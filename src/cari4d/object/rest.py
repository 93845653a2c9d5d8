"""The rest hold of the object track (docs/object_track.md): when a resting object's image is
unchanged, and which frames then share one pose."""

from __future__ import annotations

import numpy as np

from cari4d.perception.object_pose import PoseObservation


def object_unmoved(before: PoseObservation, now: PoseObservation, cfg) -> bool:
    """True when the object's image in ``now`` is that of ``before``: where no person covers it
    in either frame, its masks overlap with IoU >= ``rest_mask_iou`` and its colour inside both
    differs by at most ``rest_rgb_diff`` levels on average (``cfg``: a `SelectionConfig`)."""
    free = np.ones(now.mask.shape, bool)
    for o in (before, now):
        if o.human_mask is not None:
            free &= ~o.human_mask
    a, b = before.mask & free, now.mask & free
    both = a & b
    if both.sum() < cfg.rest_min_pixels:
        return False
    if both.sum() / max((a | b).sum(), 1) < cfg.rest_mask_iou:
        return False
    diff = np.abs(now.rgb[both].astype(np.float32) - before.rgb[both].astype(np.float32)).mean()
    return bool(diff <= cfg.rest_rgb_diff)


def rest_ties(source) -> np.ndarray:
    """(T,) for each frame the frame whose pose it keeps: the anchor (the frame before a run of
    ``"rest"`` sources) for the frames of that run, the frame itself elsewhere."""
    src = np.asarray(source, dtype=object)
    tie = np.arange(len(src))
    for t in range(1, len(src)):
        if src[t] == "rest":
            tie[t] = tie[t - 1]
    return tie


def mark_flipped(source: np.ndarray, flipped: np.ndarray) -> None:
    """Label the ``flipped`` frames ``"flip"`` in ``source`` (in place), except those of a rest run:
    a half turn moves a rest run with its anchor (one run of frames is turned as one), so they
    still keep the anchor's pose and `rest_ties` must still tie them to it."""
    source[np.asarray(flipped, bool) & (np.asarray(source, dtype=object) != "rest")] = "flip"


def rest_run_length(source, t: int) -> int:
    """The number of consecutive frames up to ``t`` that hold their anchor's pose (``"rest"``)."""
    n = 0
    while t - n >= 0 and source[t - n] == "rest":
        n += 1
    return n
