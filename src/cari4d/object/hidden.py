"""Poses for the frames where the object is hidden: interpolated between the reliable frames around."""

from __future__ import annotations

import numpy as np


def interpolate_runs(poses: np.ndarray, hidden: np.ndarray, reliable: np.ndarray, source: np.ndarray) -> None:
    """In place: each run of ``hidden`` frames with a ``reliable`` frame on both sides gets the
    slerp (rotation) and lerp (translation) of those two poses, ``source`` "interpolated"."""
    import roma
    import torch

    T = len(poses)
    good = np.nonzero(reliable)[0]
    t = 0
    while t < T:
        if not hidden[t]:
            t += 1
            continue
        end = t
        while end + 1 < T and hidden[end + 1]:
            end += 1
        before, after = good[good < t], good[good > end]
        if len(before) and len(after):
            a, b = int(before[-1]), int(after[0])
            w = (np.arange(t, end + 1) - a) / (b - a)
            q = roma.rotmat_to_unitquat(torch.from_numpy(poses[[a, b], :3, :3]))
            qs = roma.utils.unitquat_slerp(q[0:1], q[1:2], torch.from_numpy(w))[:, 0]
            poses[t : end + 1, :3, :3] = roma.unitquat_to_rotmat(qs).numpy()
            poses[t : end + 1, :3, 3] = (1 - w)[:, None] * poses[a, :3, 3] + w[:, None] * poses[b, :3, 3]
            source[t : end + 1] = "interpolated"
        t = end + 1
