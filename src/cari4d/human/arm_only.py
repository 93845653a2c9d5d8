"""A stand-in body for videos where only an arm and a hand are in view.

With no body landmarks in any frame there is nothing to fit a body to, but the hand is metric on
its own (mediapipe's hand world landmarks, `body_depth.hand_pnp_centres`), and it is what holds
the object: the object track, its metric scale and the contacts need only the hand. The result
format still has a body per frame, so the rest-pose body (upright, facing the camera) is placed
with the centre of its hand on the seen hand's centre in every frame (interpolated between the
frames the hand is seen, held before and after). Every frame is marked not detected
(``human_detected`` False in result.npz), and the stages that would move the object with the
body's shape (CoCoNet, the joint optimisation) leave the object as tracked.
"""

from __future__ import annotations

import numpy as np

from cari4d.core.errors import InputError
from cari4d.core.types import Camera

SIDES = ("left", "right")  # the hand slots' order (perception/human_pose.py)


def seen_hand(centres: np.ndarray) -> int:
    """The hand slot (0 left, 1 right) seen in most frames of ``centres`` (T, 2, 3), NaN = unseen."""
    return int(np.argmax(np.isfinite(centres[..., 2]).sum(0)))


def fill_track(points: np.ndarray) -> np.ndarray:
    """(T, 3) ``points`` with NaN rows interpolated linearly and held beyond the first and last seen."""
    seen = np.flatnonzero(np.isfinite(points).all(-1))
    t = np.arange(len(points))
    return np.stack([np.interp(t, seen, points[seen, k]) for k in range(3)], -1)


def body_at_the_hand(obs, camera: Camera, body_model):
    """BodyParams (T frames): the rest body with its hand centre on the seen hand, per frame."""
    import torch

    from cari4d.human.body_depth import hand_pnp_centres

    pnp = hand_pnp_centres(obs, camera)
    if not np.isfinite(pnp[..., 2]).any():
        raise InputError("No person and no hand was found in any frame; the method needs a hand (or a person) "
                         "in view handling the object (check the video; for small, distant people try "
                         "--max-size 0 to keep the native resolution).")
    side = seen_hand(pnp)
    target = fill_track(pnp[:, side])
    params = body_model.zero_params(obs.num_frames)
    with torch.no_grad():
        joints = body_model.forward(body_model.zero_params(1), vertices=False).joints[0].cpu().numpy()
    rest = joints[np.asarray(body_model.hand_point_indices(SIDES[side]))].mean(0)
    params.transl = torch.as_tensor(target - rest, dtype=params.transl.dtype)
    return params, SIDES[side]
