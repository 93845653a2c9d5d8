"""Baselines the hypothesis selection (`cari4d.object.selection`) is measured against: plain
frame-to-frame tracking, and the best registration of every frame on its own."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from cari4d.core.types import Camera, Frame
from cari4d.perception.object_pose import PoseObservation


def plain_tracking(frames: Sequence[Frame], camera: Camera, mesh, generator, human_masks=None) -> np.ndarray:
    """Baseline: register frame 0 (top-1), then track every frame from the previous one. -> (T, 4, 4)."""
    T = len(frames)
    poses = np.tile(np.eye(4), (T, 1, 1))
    for t in range(T):
        hm = None if human_masks is None else human_masks[t]
        obs = PoseObservation.from_frame(frames[t], camera, human_mask=hm)
        h = generator.register(obs, mesh) if t == 0 else generator.track(obs, mesh, poses[t - 1])
        poses[t] = h.poses[0] if len(h) else (poses[t - 1] if t else poses[t])
    return poses


def top1_per_frame(frames: Sequence[Frame], camera: Camera, mesh, generator, human_masks=None) -> np.ndarray:
    """Baseline: the generator's best RGB-D registration in every frame (held when none). -> (T, 4, 4)."""
    T = len(frames)
    poses = np.tile(np.eye(4), (T, 1, 1))
    for t in range(T):
        hm = None if human_masks is None else human_masks[t]
        h = generator.register(PoseObservation.from_frame(frames[t], camera, human_mask=hm), mesh)
        poses[t] = h.poses[0] if len(h) else (poses[t - 1] if t else poses[t])
    return poses
