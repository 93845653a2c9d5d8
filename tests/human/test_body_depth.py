"""The body depth source: the fitted body's depth inside the person mask, and the hand rulers."""

import numpy as np
import pytest
import trimesh

from cari4d.core.types import Camera, HumanTrack
from cari4d.human.body_depth import BodyDepth, hand_centres, render_body_depth

CAM = Camera.from_fov(64, 48, 60)


def _slab(z_front: float):
    """A 1 m x 1 m x 0.2 m box whose front face is at depth ``z_front``, centred on the axis."""
    m = trimesh.creation.box((1.0, 1.0, 0.2))
    return np.asarray(m.vertices) + [0.0, 0.0, z_front + 0.1], np.asarray(m.faces)


def test_the_render_is_the_front_surface_s_depth_and_zero_off_the_person():
    v, f = _slab(2.0)
    mask = np.zeros(CAM.size, bool)
    mask[:, :32] = True  # the person covers the image's left half
    d = render_body_depth(v, f, CAM, mask)
    assert d.dtype == np.float32
    assert d[24, 24] == pytest.approx(2.0, abs=1e-5)  # on the box and on the person
    assert d[24, 40] == 0.0  # on the box, off the person mask
    assert render_body_depth(v, f, CAM)[24, 40] == pytest.approx(2.0, abs=1e-5)  # no mask: all of it


def test_body_depth_renders_each_frame_of_a_track():
    v0, f = _slab(2.0)
    verts = np.stack([v0, v0 + [0, 0, 1.0]]).astype(np.float32)
    track = HumanTrack(verts, f, np.zeros((2, 1, 3)), ["root"])
    src = BodyDepth(track, CAM, person_masks=[None, None])
    assert src.depth(0)[24, 32] == pytest.approx(2.0, abs=1e-5)
    assert src.depth(1)[24, 32] == pytest.approx(3.0, abs=1e-5)


def test_hand_centres_average_each_hand_s_contact_points():
    class _Model:
        def hand_point_indices(self, side):
            return [0, 1] if side == "left" else [2, 3]

    joints = np.array([[[0, 0, 1.0], [0, 0, 3.0], [1, 1, 2.0], [1, 3, 2.0]]])
    track = HumanTrack(np.zeros((1, 3, 3), np.float32), np.zeros((1, 3), int), joints, list("abcd"))
    assert hand_centres(track, _Model()).tolist() == [[[0, 0, 2.0], [1, 2, 2.0]]]


def _hand_obs(centres, T=6, seed=0):
    """Observations whose hands are 21 camera-aligned metric points around ``centres`` (T, 2, 3)."""
    from cari4d.perception.human_pose import HumanObservations

    rng = np.random.default_rng(seed)
    obs = HumanObservations.empty(T)
    rel = rng.normal(0, 0.04, (T, 2, 21, 3))
    rel -= rel.mean(2, keepdims=True)
    obs.hands3d = rel.astype(np.float32)
    obs.hands2d = CAM.project(rel + centres[:, :, None]).astype(np.float32)
    obs.hands_conf[:] = 0.9
    return obs


def test_hands_alone_are_placed_by_their_own_metric_landmarks():
    from cari4d.human.body_depth import hand_pnp_centres

    centres = np.tile([[-0.2, 0.1, 0.6], [0.15, 0.05, 0.55]], (6, 1, 1))
    obs = _hand_obs(centres)
    obs.hands_conf[2, 1] = 0.1  # not confident: unknown
    got = hand_pnp_centres(obs, CAM)
    assert np.isnan(got[2, 1]).all()
    ok = np.isfinite(got[..., 0])
    np.testing.assert_allclose(got[ok], centres[ok], atol=2e-3)


def test_an_arm_alone_makes_the_hands_the_ruler():
    from cari4d.human.body_depth import choose_ruler

    hands = np.tile([[0.0, 0.0, 0.5], [0.1, 0.0, 0.5]], (6, 1, 1))
    assert choose_ruler(hands * 1.2, hands)[0] == "body"  # the fit's usual error: keep the body
    ruler, ratio = choose_ruler(hands * 5.6, hands)  # a skeleton squeezed into the arm
    assert ruler == "hands" and ratio == pytest.approx(5.6)
    assert choose_ruler(hands[:2] * 5.6, hands[:2])[0] == "body"  # too few hand-frames to judge
    # The legs in view: not an arm alone, whatever the hands' own landmarks say.
    assert choose_ruler(hands * 5.6, hands, legs=0.9) == ("body", pytest.approx(5.6))
    assert choose_ruler(hands * 5.6, hands, legs=0.2)[0] == "hands"


def test_legs_seen_counts_frames_with_hips_knees_and_ankles():
    from cari4d.human.body_depth import legs_seen

    conf = np.zeros((4, 33))
    conf[:3] = 0.9  # three frames with a person, the last without
    conf[1, 27] = 0.2  # an ankle missed
    conf[2, :23] = 0.9
    conf[2, 23:] = 0.1  # the upper body only (an arm or a torso in view)
    assert legs_seen(conf) == pytest.approx(1 / 3)
    assert legs_seen(np.zeros((3, 33))) == 0.0
