"""Flips of near-symmetric objects: the pose turned 180 degrees that explains the mask as well.

A box, a crate or a bottle turned half a turn about one of its axes has the same silhouette (and
nearly the same depth), so the tracked or registered pose can be its twin; the paper lists these
flips as its limitation 2. Per frame (`check_flips`), the three twins of the chosen pose (half
turns about the mesh's principal axes through its centroid, `principal_axes`) are scored like any candidate: the IoU of their
silhouette (occlusion-aware, the selection's) and, for those within ``iou_slack`` of the chosen
pose's, the agreement of their rendered texture with the image (`flow.texture_agreement`). A twin
whose agreement beats the chosen pose's by ``margin`` on ``min_run`` consecutive frames replaces
it there (the flip is resolved; a lone winner is marked ambiguous instead); where
neither side wins by that much the frame is marked ambiguous (``object_pose_ambiguous`` in
result.npz). A mesh without colours has no texture to compare: a twin that explains the mask as
well marks the frame ambiguous and nothing is replaced.

Across a gap (`segment_flip`): the frames tracked back from a forward jump's target start from
that registration, which may have taken the twin (the temporal gate's allowance grows with the
frames jumped, 13 + 2.5 per frame, enough to pass a twin); where the segment's first frame is
half a turn from the frame before the gap and its twin is not, the whole segment is turned.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass
class FlipConfig:
    enabled: bool = True
    iou_slack: float = 0.02  # a twin this close to the chosen pose's IoU is a rival
    margin: float = 0.1  # texture agreement (normalised cross-correlation) one side must win by
    min_visibility: float = 0.3  # frames with less of the object seen are not judged
    # a twin replaces the pose only on runs of this many consecutive frames that prefer the same
    # twin: a flipped track stays flipped until its next registration, a lone winner is noise (on
    # synth-bench 15 one frame of a crate was turned upside down by it)
    min_run: int = 3


def principal_axes(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centre (3,), axes (3, 3) as columns): the mesh's centroid and principal axes, the axes
    about which a near-symmetric shape has its twins (a box's own axes, a blob's long one)."""
    v = np.asarray(vertices, np.float64)
    centre = v.mean(0)
    return centre, np.linalg.eigh(np.cov((v - centre).T))[1]


def half_turns(centre: np.ndarray, axes: np.ndarray | None = None) -> np.ndarray:
    """(3, 4, 4) object-frame transforms: half a turn about each of ``axes`` (columns; default the
    object frame's) through ``centre`` (``pose @ M`` is the pose's twin)."""
    from cari4d.geometry.rotations import turn_about

    a = np.eye(3) if axes is None else np.asarray(axes, np.float64)
    a = (a / np.linalg.norm(a, axis=0)).T  # (3, 3) one axis per row
    return turn_about(2.0 * a[:, :, None] * a[:, None, :] - np.eye(3), centre)


def segment_flip(before: np.ndarray, first: np.ndarray, centre: np.ndarray, axes: np.ndarray | None = None,
                 min_gain_deg: float = 90.0):
    """The half turn M (4, 4) that makes the first pose of a segment, ``first @ M``, continue the
    pose ``before`` it by at least ``min_gain_deg`` less rotation than ``first`` does, or None: a
    segment tracked back from a jump target that took its twin arrives turned half round."""
    from cari4d.geometry.rotations import geodesic_angle

    M = half_turns(centre, axes)
    now = float(np.degrees(geodesic_angle(first[None, :3, :3], before[None, :3, :3]))[0])
    turned = np.degrees(geodesic_angle((first[None] @ M)[:, :3, :3], before[None, :3, :3]))
    k = int(np.argmin(turned))
    return M[k] if turned[k] < now - min_gain_deg else None


def check_flips(poses: np.ndarray, iou: np.ndarray, visibility: np.ndarray, judged: np.ndarray,
                iou_of: Callable[[int, np.ndarray], np.ndarray],
                agree_of: Callable[[int, np.ndarray], np.ndarray] | None, centre: np.ndarray,
                cfg: FlipConfig, axes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(flipped (T,) bool, ambiguous (T,) bool); ``poses`` is updated in place where a twin wins.

    ``iou_of(t, poses (K, 4, 4)) -> (K,)`` and ``agree_of(t, poses) -> (K,)`` score frame t's
    candidates (``agree_of`` None: no texture); ``judged``: the frames to look at."""
    T = len(poses)
    winner, ambiguous = np.full(T, -1), np.zeros(T, bool)
    M = half_turns(centre, axes)
    for t in np.flatnonzero(judged & (visibility >= cfg.min_visibility)):
        tw = poses[t][None] @ M
        rival = np.flatnonzero(iou_of(t, tw) >= iou[t] - cfg.iou_slack)
        if not len(rival):
            continue
        agree = None if agree_of is None else agree_of(t, np.concatenate([poses[t][None], tw[rival]]))
        if agree is None or agree[0] <= -1.0:  # no texture, or too little seen to compare
            ambiguous[t] = True
            continue
        k = int(np.argmax(agree[1:]))
        if agree[1 + k] > agree[0] + cfg.margin:
            winner[t] = rival[k]
        elif agree[1 + k] > agree[0] - cfg.margin:
            ambiguous[t] = True
    flipped = np.zeros(T, bool)
    starts = np.flatnonzero(np.diff(np.r_[-2, winner]) != 0)
    for a, b in zip(starts, np.r_[starts[1:], T]):  # runs of one winning twin
        if winner[a] < 0:
            continue
        if b - a >= cfg.min_run:
            poses[a:b] = poses[a:b] @ M[winner[a]]
            flipped[a:b] = True
        else:
            ambiguous[a:b] = True
    return flipped, ambiguous
