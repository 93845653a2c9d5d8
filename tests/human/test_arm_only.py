"""The stand-in body of an arm-only video: its hand on the seen hand, frames interpolated."""

import numpy as np
import pytest

from cari4d.core.errors import InputError
from cari4d.core.types import Camera
from cari4d.human.arm_only import body_at_the_hand, fill_track, seen_hand
from cari4d.perception.human_pose import HumanObservations


def test_fill_track_interpolates_and_holds():
    p = np.full((5, 3), np.nan)
    p[1], p[3] = [0.0, 0.0, 1.0], [0.2, 0.0, 1.4]
    out = fill_track(p)
    np.testing.assert_allclose(out[:, 0], [0.0, 0.0, 0.1, 0.2, 0.2])
    np.testing.assert_allclose(out[:, 2], [1.0, 1.0, 1.2, 1.4, 1.4])
    c = np.full((4, 2, 3), np.nan)
    c[:3, 1] = 1.0
    c[0, 0] = 1.0
    assert seen_hand(c) == 1


def _hand_obs(cam, centre, T=4, seen=(0, 2)):
    """Observations with only a right hand (slot 1): a flat 21-point hand at ``centre``."""
    obs = HumanObservations.empty(T)
    rng = np.random.default_rng(0)
    rel = rng.normal(scale=0.03, size=(21, 3))
    rel -= rel.mean(0)
    for t in seen:
        obs.hands3d[t, 1] = rel
        obs.hands2d[t, 1] = cam.project(rel + centre)
        obs.hands_conf[t, 1] = 1.0
    return obs


def test_the_stand_in_body_holds_the_seen_hand():
    from cari4d.body import load_body_model
    from cari4d.human.body_depth import hand_centres
    from cari4d.human.fit import make_track

    cam = Camera.from_fov(320, 240, 60)
    centre = np.array([0.05, 0.02, 0.6])
    obs = _hand_obs(cam, centre)
    body = load_body_model("anny")
    params, side = body_at_the_hand(obs, cam, body)
    assert side == "right"
    track = make_track(params, body, detected=obs.detected)
    hands = hand_centres(track, body)[:, 1]
    # the hand's centre within 1 cm of the seen hand's in every frame (seen or filled)
    assert np.abs(hands - centre).max() < 0.01


def test_no_hand_at_all_is_one_sentence():
    from cari4d.body import load_body_model

    cam = Camera.from_fov(320, 240, 60)
    obs = HumanObservations.empty(3)
    with pytest.raises(InputError, match="No person and no hand was found"):
        body_at_the_hand(obs, cam, load_body_model("anny"))
