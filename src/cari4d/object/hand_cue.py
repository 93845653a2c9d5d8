"""The hand's own turn as a cue for the object it holds (issue "Object rotation").

A rigid grasp turns the object with the hand. mediapipe's hand world landmarks are metric and
camera-aligned, so the rotation of the palm's rigid points (wrist and the four knuckles) between
two frames is the hand's turn (Kabsch); turns under ``min_turn_deg`` are taken for the landmarks'
noise and over ``max_turn_deg`` for a failure. `hand_turn` returns it for the hand that holds the object
in the previous frame: the one with the most palm and finger landmarks (confidence >= ``min_conf``)
inside the object's mask grown by ``near_px``, at least ``min_points`` of them. The selection turns
the previous pose by it, about the object's centre, where the texture flow has no prediction (a
plain-coloured object) and the turned pose explains the mask as well as the unturned one, and a
frame the hand turns is not held at rest: `cari4d.object.selection`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PALM = (0, 5, 9, 13, 17)  # wrist and knuckles: rigid while the fingers move


@dataclass
class HandCueConfig:
    enabled: bool = True
    min_conf: float = 0.5
    near_px: int = 10
    min_points: int = 4
    max_turn_deg: float = 30.0  # a larger turn in one frame is a landmark failure, not a motion
    min_turn_deg: float = 1.0  # a smaller one is the landmarks' noise: no cue (the rest hold may hold)
    # the hand's turn is taken only where the object turned by it explains the mask within this IoU
    # of the unturned pose: a hand reaching for a resting object turns as well (synth-bench 16: 27
    # deg in two frames); a plain box turned 5 deg loses 0.013-0.02, a spinning cylinder nothing
    iou_slack: float = 0.005


@dataclass
class HandLandmarks:
    """Per-frame hand landmarks of the person (mediapipe's layout, slot 0 left, 1 right)."""

    points2d: np.ndarray  # (T, 2, 21, 2) px
    points3d: np.ndarray  # (T, 2, 21, 3) metres, hand-centred, camera-aligned axes
    conf: np.ndarray  # (T, 2, 21)


def kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the rotation R minimising |R (a - mean a) - (b - mean b)| over the rows."""
    a, b = a - a.mean(0), b - b.mean(0)
    U, _, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def holding_hand(hands: HandLandmarks, t: int, mask: np.ndarray, cfg: HandCueConfig) -> int | None:
    """The hand (0 left, 1 right) touching the object's mask in frame t, or None."""
    grown = cv2.dilate(np.asarray(mask, np.uint8), np.ones((2 * cfg.near_px + 1,) * 2, np.uint8)) > 0
    H, W = grown.shape
    best, count = None, cfg.min_points - 1
    for h in (0, 1):
        ok = hands.conf[t, h] >= cfg.min_conf
        uv = np.round(hands.points2d[t, h][ok]).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        n = int(grown[uv[inside, 1], uv[inside, 0]].sum())
        if n > count:
            best, count = h, n
    return best


def hand_turn(hands: HandLandmarks, prev: int, t: int, prev_mask: np.ndarray,
              cfg: HandCueConfig | None = None) -> np.ndarray | None:
    """(3, 3) camera-frame rotation of the hand holding the object from frame ``prev`` to ``t``, or
    None (no hand on the object, its palm not seen in both frames, or an implausible jump)."""
    cfg = cfg or HandCueConfig()
    h = holding_hand(hands, prev, prev_mask, cfg)
    if h is None:
        return None
    idx = list(PALM)
    if (hands.conf[[prev, t], h][:, idx] < cfg.min_conf).any():
        return None
    a, b = hands.points3d[prev, h, idx], hands.points3d[t, h, idx]
    if not (np.isfinite(a).all() and np.isfinite(b).all()) or np.ptp(a, 0).max() < 1e-3:
        return None
    R = kabsch(a, b)
    angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
    return R if cfg.min_turn_deg <= angle <= cfg.max_turn_deg else None


def turned(pose: np.ndarray, R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """``pose`` turned by the camera-frame rotation ``R`` about the object point ``centre``."""
    from cari4d.geometry.rotations import turn_about

    return turn_about(R, pose[:3, :3] @ centre + pose[:3, 3]) @ pose
