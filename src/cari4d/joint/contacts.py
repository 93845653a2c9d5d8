"""Hand-object contacts per frame: the geometric estimator (fallback when CoCoNet is absent).

A hand is in contact where its nearest contact point (wrist, palm, knuckles, finger joints and
tips: ``body_model.hand_point_indices``) lies within a distance of the posed object surface after
initialisation. Initial poses are off by centimetres, so the thresholds are wider than the 1.5 cm
of the ground-truth label, and a hysteresis (switch on below ``on_distance``, off only above
``off_distance``) plus a minimum run length keep the label from flickering with pose noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from cari4d.core.types import HumanTrack, ObjectTrack

CONTACT_BACKENDS = ("geometric", "coconet")


@dataclass
class ContactConfig:
    backend: Literal["geometric", "coconet"] = "geometric"  # coconet: the refine stage's predictions, when given
    on_distance: float = 0.03  # metres: a free hand touches below this
    off_distance: float = 0.05  # metres: a touching hand lets go above this
    min_frames: int = 3  # contact runs shorter than this are dropped


def hand_object_distance(human: HumanTrack, obj: ObjectTrack, body_model) -> np.ndarray:
    """(T, 2) distance (m) from each hand's nearest contact point to the posed object surface
    (left, right), unsigned. One mesh query in the object frame."""
    from cari4d.geometry.mesh_query import closest_points

    T = human.num_frames
    idx = [np.asarray(body_model.hand_point_indices(s)) for s in ("left", "right")]
    out = np.zeros((T, 2))
    R, t = obj.pose[:, :3, :3], obj.pose[:, :3, 3]
    for h, ix in enumerate(idx):
        p = np.asarray(human.joints, np.float64)[:, ix]  # (T, P, 3) camera frame
        local = np.einsum("tji,tpj->tpi", R, p - t[:, None])  # R^T (p - t): object frame
        _, _, d = closest_points(local.reshape(-1, 3), obj.vertices, obj.faces)
        out[:, h] = d.reshape(T, len(ix)).min(-1)
    return out


def hysteresis(distance: np.ndarray, on: float, off: float, min_frames: int = 1) -> np.ndarray:
    """(T,) distances -> (T,) bool contact with hysteresis: on below ``on``, stays on until above
    ``off``; runs shorter than ``min_frames`` are removed."""
    if off < on:
        raise ValueError(f"off_distance ({off}) must be >= on_distance ({on})")
    state = np.zeros(len(distance), bool)
    cur = False
    for i, d in enumerate(distance):  # a sequential state machine: O(T), T is small
        cur = d < on if not cur else d <= off
        state[i] = cur
    if min_frames > 1:
        edges = np.diff(np.concatenate([[0], state.astype(np.int8), [0]]))
        for a, b in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]):
            if b - a < min_frames:
                state[a:b] = False
    return state


def estimate_contacts(human: HumanTrack, obj: ObjectTrack, body_model, cfg: ContactConfig | None = None,
                      predicted: np.ndarray | None = None) -> np.ndarray:
    """(T, 2) contact probability of the left / right hand.

    With ``cfg.backend == "coconet"`` and CoCoNet's ``predicted`` (T, 2) probabilities given they
    are returned; otherwise (the fallback) the geometric estimator's 0 / 1 labels.
    """
    cfg = cfg or ContactConfig()
    if cfg.backend not in CONTACT_BACKENDS:
        raise ValueError(f"Unknown contact backend {cfg.backend!r}; available: {', '.join(CONTACT_BACKENDS)}.")
    if cfg.backend == "coconet" and predicted is not None:
        return np.asarray(predicted, np.float64).reshape(human.num_frames, 2)
    d = hand_object_distance(human, obj, body_model)
    return np.stack([hysteresis(d[:, h], cfg.on_distance, cfg.off_distance, cfg.min_frames)
                     for h in range(2)], -1).astype(np.float64)
