"""The ``body`` depth source: the person is the metric ruler (docs/monocular.md).

Without a depth sensor or a depth network, metric scale comes from the body fit: mediapipe's world
landmarks are metric, and the whole-sequence fit (`cari4d.human.fit`) places the body so that
those landmarks reproject onto the 2D ones (its initial translation is the linear perspective-n-
point solve of `fit_init.translation_init`), with an adult shape prior for the size. This module
turns the fitted body into what later stages read as depth:

- ``BodyDepth.depth(t)``: the fitted body's depth rendered inside the person mask (0 elsewhere):
  sparse metric depth, valid on the person only;
- ``hand_centres``: each hand's metric position per frame, the ruler of the object's scale in the
  frames where a hand touches it (`cari4d.object.metric_anchor`).

When only an arm and a hand are in view, mediapipe still returns a whole skeleton, squeezed into
the arm, and the body fit places that "person" metres too far. ``choose_ruler`` catches it: the
hands' own metric landmarks, solved for their translation (``hand_pnp_centres``), put the hands
at a depth that does not depend on the body; where the fitted body's hands are off that by more
than ``trust_factor`` in the median, the hands are the ruler instead of the body.
"""

from __future__ import annotations

import logging

import numpy as np

from cari4d.core.types import Camera, HumanTrack
from cari4d.perception.human_pose import HAND_CONFIDENCE

log = logging.getLogger(__name__)


def hand_centres(track: HumanTrack, body_model) -> np.ndarray:
    """(T, 2, 3) mean of each hand's contact points (wrist, palm, knuckles, fingers), left, right."""
    joints = np.asarray(track.joints, np.float64)
    return np.stack([joints[:, np.asarray(body_model.hand_point_indices(side))].mean(1)
                     for side in ("left", "right")], 1)


def hand_pnp_centres(obs, camera: Camera, min_conf: float = HAND_CONFIDENCE) -> np.ndarray:
    """(T, 2, 3) each hand's centre from its own metric landmarks (mediapipe's hand world
    landmarks, hand-centred, camera-aligned) and their 2D: NaN where no confident hand was seen."""
    from cari4d.human.fit_init import ls_translation

    T = obs.num_frames
    out = np.full((T, 2, 3), np.nan)
    if obs.hands3d is None:
        return out
    for h in range(2):
        conf = np.asarray(obs.hands_conf[:, h], np.float64)
        seen = (conf.reshape(T, -1).mean(-1) if conf.ndim > 1 else conf) >= min_conf
        if not seen.any():
            continue
        rel = np.asarray(obs.hands3d[seen, h], np.float64)
        H, ok = ls_translation(np.asarray(obs.hands2d[seen, h], np.float64), rel, np.ones(rel.shape[:2]), camera)
        ok &= H[:, 2] > 0.05
        idx = np.flatnonzero(seen)[ok]
        out[idx, h] = H[ok] + rel[ok].mean(1)
    return out


LEG_LANDMARKS = (23, 24, 25, 26, 27, 28)  # mediapipe's hips, knees, ankles


def legs_seen(pose_conf: np.ndarray, min_conf: float = 0.5) -> float:
    """Fraction of the frames with a detected person whose hips, knees and ankles are all seen."""
    conf = np.asarray(pose_conf, np.float64)
    detected = conf.max(1) > 0
    if not detected.any():
        return 0.0
    return float((conf[detected][:, LEG_LANDMARKS] > min_conf).all(1).mean())


def choose_ruler(body_hands: np.ndarray, pnp_hands: np.ndarray, trust_factor: float = 3.0,
                 min_frames: int = 5, legs: float = 0.0, legs_min: float = 0.5) -> tuple[str, float]:
    """("body" or "hands", median depth ratio fitted body / hands alone) over the hand-frames
    where both are known; "body" when fewer than ``min_frames`` such hand-frames exist, or when
    the legs are seen (``legs``, a ``legs_seen`` fraction, of at least ``legs_min``): a view that
    shows the legs is not an arm alone, and small hands far away make their own landmarks the
    worse ruler."""
    both = np.isfinite(body_hands[..., 2]) & np.isfinite(pnp_hands[..., 2]) & (pnp_hands[..., 2] > 0)
    if both.sum() < min_frames:
        return "body", float("nan")
    ratio = float(np.median(body_hands[..., 2][both] / pnp_hands[..., 2][both]))
    if max(ratio, 1.0 / ratio) <= trust_factor:
        return "body", ratio
    if legs >= legs_min:
        log.info("the body fit puts the hands %.1fx as far as their own size says, but the legs are in view: "
                 "the body stays the metric ruler", ratio)
        return "body", ratio
    log.warning("the body fit puts the hands %.1fx as far as their own size says: probably only an arm and "
                "a hand are in view, so the hands are the metric ruler", ratio)
    return "hands", ratio


def render_body_depth(vertices: np.ndarray, faces: np.ndarray, camera: Camera,
                      person_mask: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float32 metres: the body's depth, kept where the person mask agrees (0 elsewhere).

    The mask keeps the depth off pixels the body model covers but the person does not (loose
    clothing aside, those are fit errors, and often the object in the hand)."""
    from cari4d.geometry.render import MeshInstance, render

    d = render(camera, [MeshInstance(np.asarray(vertices, np.float64), np.asarray(faces))], maps=("depth",)).depth[0]
    if person_mask is not None:
        d = np.where(np.asarray(person_mask, bool), d, 0.0)
    return d.astype(np.float32)


class BodyDepth:
    """Per-frame body depth of a fitted track, rendered on demand (one render is ~20 ms, and a
    (T, H, W) stack would be ~180 MB per 150 frames in the stage cache)."""

    def __init__(self, track: HumanTrack, camera: Camera, person_masks=None):
        self.track, self.camera, self.person_masks = track, camera, person_masks

    def depth(self, t: int) -> np.ndarray:
        mask = None if self.person_masks is None else self.person_masks[t]
        return render_body_depth(self.track.vertices[t], self.track.faces, self.camera, mask)
