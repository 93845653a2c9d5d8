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
"""

from __future__ import annotations

import numpy as np

from cari4d.core.types import Camera, HumanTrack


def hand_centres(track: HumanTrack, body_model) -> np.ndarray:
    """(T, 2, 3) mean of each hand's contact points (wrist, palm, knuckles, fingers), left, right."""
    joints = np.asarray(track.joints, np.float64)
    return np.stack([joints[:, np.asarray(body_model.hand_point_indices(side))].mean(1)
                     for side in ("left", "right")], 1)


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
