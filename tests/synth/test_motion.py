"""Scripted interactions: hands reach the grasp points, contacts agree with mesh distances, the
object moves rigidly with the hands while held and is static otherwise, feet stay on the floor."""

import numpy as np
import pytest

from cari4d.synth.motion import MotionConfig, animate
from cari4d.synth.objects import make_object


@pytest.fixture(scope="module")
def body():
    from cari4d.body import load_body_model

    return load_body_model("anny")


@pytest.fixture(scope="module")
def carry(body):
    obj = make_object("crate", 3)
    return obj, animate(obj, body, "lift_carry", 18, seed=3)


def _relative(P, Q):
    return np.linalg.inv(P) @ Q


def test_contacts_agree_with_mesh_distances(body, carry):
    from cari4d.geometry.mesh_query import closest_points

    obj, m = carry
    thr = MotionConfig().contact_threshold
    for side, s in ((0, "left"), (1, "right")):
        pts = m.joints[:, body.hand_point_indices(s)]  # (T, N, 3) world
        local = np.einsum("tij,tnj->tni", np.linalg.inv(m.object_pose)[:, :3, :3], pts) + \
            np.linalg.inv(m.object_pose)[:, None, :3, 3]
        _, _, d = closest_points(local.reshape(-1, 3), obj.vertices, obj.faces)
        d = d.reshape(len(pts), -1).min(1)
        # Exact near the object; farther than 5 cm from its box only a lower bound is stored.
        near = d < 0.05
        np.testing.assert_allclose(m.hand_dist[near, side], d[near], atol=1e-6)
        assert (m.hand_dist[~near, side] >= 0.05 - 1e-9).all() and (m.hand_dist[~near, side] <= d[~near] + 1e-9).all()
        np.testing.assert_array_equal(m.contacts[:, side], d < thr)
    # Two-handed carry: both hands touch for a good part of the sequence, never at the start.
    assert m.contacts.all(1).sum() >= 6 and not m.contacts[0].any() and not m.contacts[-1].any()


def test_object_static_then_rigid_with_the_hands(body, carry):
    obj, m = carry
    held = m.attached
    assert m.contacts[held].all()
    first = int(np.flatnonzero(held)[0])
    P = m.object_pose
    # Static before the grasp.
    np.testing.assert_allclose(P[:first - 1], np.repeat(P[:1], first - 1, 0), atol=1e-9)
    # While held, each palm keeps its position in the object frame (rigid grip, mm level).
    palms = m.joints[:, [body.palm_index("left"), body.palm_index("right")]]
    loc = np.einsum("tij,tnj->tni", np.linalg.inv(P)[:, :3, :3], palms) + np.linalg.inv(P)[:, None, :3, 3]
    idx = np.flatnonzero(held)
    spread = np.abs(loc[idx] - loc[idx[0]]).max()
    assert spread < 1e-3, spread
    # It really moved (lifted and carried), by more than 10 cm.
    assert np.linalg.norm(P[idx[-1], :3, 3] - P[0, :3, 3]) > 0.1


def test_grasp_ik_residual_and_floor(body, carry):
    obj, m = carry
    r = m.ik_residual[~np.isnan(m.ik_residual)]
    assert len(r) > 0 and np.median(r) < 0.004 and r.max() < 0.02
    feet = m.joints[:, [body.joint_names.index(n) for n in ("kp_heel.L", "kp_heel.R", "kp_foot_index.L",
                                                             "kp_foot_index.R")]]
    # The recorded feet on the floor (the height is smoothed over changes of supporting foot, which
    # 18 frames, a whole walk in 0.6 s, make abrupt; tests/synth/test_mocap.py checks 150 frames).
    low = feet[..., 2].min(1)
    assert np.abs(low).max() < 0.03 and np.abs(np.median(low)) < 0.004


def test_one_hand_grasp_uses_the_right_hand_only(body):
    obj = make_object("bottle", 4)
    m = animate(obj, body, "one_hand", 14, seed=4)
    assert not m.contacts[:, 0].any() and m.contacts[:, 1].sum() >= 4


@pytest.mark.parametrize("interaction", ["lift_carry", "one_hand", "push", "rotate", "turn"])
@pytest.mark.parametrize("frames", [3, 4])
def test_very_short_sequences_are_scripted(body, interaction, frames):
    obj = make_object("box", 1)
    m = animate(obj, body, interaction, frames, seed=5)
    assert m.object_pose.shape == (frames, 4, 4) and np.isfinite(m.joints).all()


def test_a_turn_turns_the_held_box_90_to_180_degrees_about_the_axis_between_the_hands(body):
    from cari4d.eval.measures import rotation_error_deg

    obj = make_object("box", 2)
    m = animate(obj, body, "turn", 40, seed=2, cfg=MotionConfig(fps=10.0))  # 4 s: the turn takes 1-2 s
    P, held = m.object_pose, np.flatnonzero(m.attached)
    turned = rotation_error_deg(P[:, :3, :3], np.repeat(P[:1, :3, :3], len(P), 0))
    assert 90.0 - 1.0 < turned.max() < 180.0 + 1.0
    # turned while held, about the line between the palms: they keep their place in the object
    # frame and their distance to the pivot, the wrists turn
    palms = m.joints[:, [body.palm_index("left"), body.palm_index("right")]]
    loc = np.einsum("tij,tnj->tni", np.linalg.inv(P)[:, :3, :3], palms) + np.linalg.inv(P)[:, None, :3, 3]
    assert np.abs(loc[held] - loc[held[0]]).max() < 2e-3
    axis = palms[held, 1] - palms[held, 0]
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    R0 = P[held[0], :3, :3]
    for i, t in enumerate(held):
        rel = P[t, :3, :3] @ R0.T
        assert np.linalg.norm(rel @ axis[0] - axis[i]) < 0.05  # the axis is (nearly) what turned it
    assert (m.contacts[held].all(1)).mean() > 0.9
    # put down as turned: it ends where it stood, turned
    assert turned[-1] > 89.0 and abs(P[-1, 2, 3] - P[0, 2, 3]) < 0.25


def test_a_turn_of_a_given_angle_turns_exactly_that_and_keeps_the_rest_of_the_seed(body):
    from cari4d.eval.measures import rotation_error_deg

    obj = make_object("box", 2)
    drawn = animate(obj, body, "turn", 40, seed=2, cfg=MotionConfig(fps=10.0))
    half = animate(obj, body, "turn", 40, seed=2, cfg=MotionConfig(fps=10.0, turn_deg=180.0))
    P = half.object_pose
    turned = rotation_error_deg(P[:, :3, :3], np.repeat(P[:1, :3, :3], len(P), 0))
    assert abs(turned[-1] - 180.0) < 0.5
    # the same draws otherwise: up to the grasp the two sequences are identical
    first = int(np.flatnonzero(drawn.attached)[0])
    np.testing.assert_allclose(half.object_pose[:first], drawn.object_pose[:first], atol=1e-12)


def test_too_few_frames_is_a_clear_error(body):
    from cari4d.core.errors import InputError

    with pytest.raises(InputError, match="at least 3 frames"):
        animate(make_object("box", 1), body, "lift_carry", 2, seed=5)
