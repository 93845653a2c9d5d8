"""Flips of near-symmetric objects: the pose turned 180 degrees that explains the mask as well.

A box, a crate or a bottle turned half a turn about one of its axes has the same silhouette (and
nearly the same depth), so the tracked or registered pose can be its twin; the paper lists these
flips as its limitation 2. Per frame (`check_flips`), the three twins of the chosen pose (half
turns about the mesh's principal axes through its centroid, `principal_axes`) are scored like any candidate: the IoU of their
silhouette (occlusion-aware, the selection's) and, for those within ``iou_slack`` of the chosen
pose's, the agreement of their rendered texture with the image (`flow.texture_agreement`). A run
of frames without a half turn between neighbours (`continuous_runs`) is decided as one: where
most of its judged frames prefer one twin, by ``margin``, and at least ``min_run`` do, the twin
replaces the pose on all of it (the flip is resolved); frames that prefer a twin their run does
not take, and frames where neither side wins by that much, are marked ambiguous (``object_pose_ambiguous`` in
result.npz). A mesh without colours has no texture to compare: a twin that explains the mask as
well marks the frame ambiguous and nothing is replaced. A twin the silhouette rejects, but not by
much, is first tracked to the frame (``refine_twins``, every ``refine_every``-th frame, where the
pose's own texture agreement is low; the frames of a run that turns are all tracked then): the half-turned twin of a pose a few degrees off is off
by more in the image, and a round board's twin, 6-17 deg off in tilt, was never a rival (synth-flip
02: resolved on 0 % of its turned frames without, 100 % with).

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
    # a run of frames takes a twin only where at least this many of its frames prefer it (and
    # most of its judged frames do): a lone winner is noise (it turned one frame of synth-bench 15's crate
    # upside down)
    min_run: int = 3
    # a twin the silhouette rejects (IoU below the pose's by more than iou_slack) but not by much
    # (>= refine_min_iou) is tracked to the frame first: the half-turned twin of a pose a few degrees
    # off is off by more in the image (a round board's: IoU 0.60, refined 0.97)
    refine_twins: bool = True
    refine_min_iou: float = 0.5
    # ... on every n-th frame, whose vote counts n times; a run that turns has its other frames tracked then
    refine_every: int = 4
    # ... and only where the texture could decide and the pose's own agreement is below this (a
    # pose whose texture agrees well needs no rival: a crate's 0.9, the lost board's 0.03-0.10)
    refine_below_agreement: float = 0.5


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


def continuous_runs(poses: np.ndarray, max_step_deg: float = 90.0) -> np.ndarray:
    """(T,) labels of the runs of frames whose rotation changes by at most ``max_step_deg`` from one
    frame to the next: tracking and gated registrations keep it small, so a twin taken anywhere in
    a run is taken in all of it; a larger step (a jump's registration) starts a new run."""
    from cari4d.geometry.rotations import geodesic_angle

    step = np.degrees(geodesic_angle(poses[1:, :3, :3], poses[:-1, :3, :3]))
    return np.concatenate([[0], np.cumsum(step > max_step_deg)])


def check_flips(poses: np.ndarray, iou: np.ndarray, visibility: np.ndarray, judged: np.ndarray,
                iou_of: Callable[[int, np.ndarray], np.ndarray],
                agree_of: Callable[[int, np.ndarray], np.ndarray] | None, centre: np.ndarray,
                cfg: FlipConfig, axes: np.ndarray | None = None, refine_of=None) -> tuple[np.ndarray, np.ndarray]:
    """(flipped (T,) bool, ambiguous (T,) bool); ``poses`` is updated in place where a twin wins.

    ``iou_of(t, poses (K, 4, 4)) -> (K,)`` and ``agree_of(t, poses) -> (K,)`` score frame t's
    candidates (``agree_of`` None: no texture); ``judged``: the frames to look at. A run of
    frames without a half turn between them (`continuous_runs`) is turned as one, to the twin that
    most of its judged frames prefer on at least ``min_run`` of them, never frame by frame: that
    turned a crate back and forth by half turns about its symmetry axis (synth-flip 01), which the
    joint optimisation's smoothness could then not follow."""
    T = len(poses)
    runs = continuous_runs(poses)
    vote, ambiguous = np.full(T, -1), np.zeros(T, bool)  # vote: -1 none, -2 the pose, k the twin k
    M = half_turns(centre, axes)
    refine = refine_of if cfg.refine_twins else None
    offset = np.tile(M[None], (T, 1, 1, 1))  # (T, 3, 4, 4): the twin of frame t is poses[t] @ offset[t, k]
    refined = np.zeros((T, 3), bool)
    for t in np.flatnonzero(judged & (visibility >= cfg.min_visibility)):
        tw = poses[t][None] @ M
        tw_iou = iou_of(t, tw)
        redo = np.flatnonzero((tw_iou < iou[t] - cfg.iou_slack) & (tw_iou >= cfg.refine_min_iou))
        if (refine is not None and agree_of is not None and t % cfg.refine_every == 0 and len(redo)
                and agree_of(t, poses[t][None])[0] < cfg.refine_below_agreement):
            tw[redo], tw_iou[redo] = refine(t, tw[redo])
            offset[t, redo], refined[t, redo] = np.linalg.inv(poses[t])[None] @ tw[redo], True
        rival = np.flatnonzero(tw_iou >= iou[t] - cfg.iou_slack)
        if not len(rival):
            continue
        agree = None if agree_of is None else agree_of(t, np.concatenate([poses[t][None], tw[rival]]))
        if agree is None or agree[0] <= -1.0:  # no texture, or too little seen to compare
            ambiguous[t] = True
            continue
        k = int(np.argmax(agree[1:]))
        if agree[1 + k] > agree[0] + cfg.margin:
            vote[t] = rival[k]
        elif agree[1 + k] > agree[0] - cfg.margin:
            ambiguous[t] = True
        else:
            vote[t] = -2
    flipped = np.zeros(T, bool)
    for s in np.unique(runs):
        frames = np.flatnonzero(runs == s)
        # a frame whose twins were tracked speaks for the refine_every frames it samples
        weight = np.where(refined[frames].any(1), cfg.refine_every, 1)
        twins = np.unique(vote[frames][vote[frames] >= 0])
        if not len(twins):
            continue
        counts = np.array([weight[vote[frames] == k].sum() for k in twins])
        k = int(np.argmax(counts))
        if counts[k] >= cfg.min_run and 2 * counts[k] > weight[vote[frames] != -1].sum():
            k = twins[k]
            if refine is not None and refined[frames, k].any():  # the run's other frames: their twin tracked too
                for t in frames[~refined[frames, k]]:
                    offset[t, k] = np.linalg.inv(poses[t]) @ refine(t, poses[t][None] @ M[k][None])[0][0]
            poses[frames] = poses[frames] @ offset[frames, k]
            flipped[frames] = True
        else:  # some frames prefer a twin, their run does not: say so where they do
            ambiguous[frames[vote[frames] >= 0]] = True
    return flipped, ambiguous
