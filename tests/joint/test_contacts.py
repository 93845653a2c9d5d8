"""Geometric contact estimator: hysteresis, run-length filter and hand-object distances."""

import numpy as np
import pytest
import torch
import trimesh

from cari4d.joint.contacts import ContactConfig, estimate_contacts, hand_object_distance, hysteresis
from cari4d.core.types import HumanTrack, ObjectTrack


def test_hysteresis_switches_on_below_on_and_off_above_off():
    d = np.array([0.10, 0.04, 0.02, 0.04, 0.045, 0.06, 0.04, 0.02, 0.02, 0.10])
    got = hysteresis(d, on=0.03, off=0.05)
    # on at 0.02, stays on through 0.04 / 0.045, off at 0.06, stays off at 0.04, on again at 0.02.
    assert got.tolist() == [False, False, True, True, True, False, False, True, True, False]


def test_hysteresis_drops_short_runs():
    d = np.array([0.1, 0.01, 0.1, 0.1, 0.01, 0.01, 0.01, 0.1])
    assert hysteresis(d, 0.03, 0.05, min_frames=3).tolist() == [False] * 4 + [True] * 3 + [False]
    with pytest.raises(ValueError):
        hysteresis(d, 0.05, 0.03)


class _TwoPointHands:
    """A stand-in body with two joints per hand (joint 0..1 left, 2..3 right)."""

    joint_names = ["l0", "l1", "r0", "r1"]

    def hand_point_indices(self, side):
        return [0, 1] if side == "left" else [2, 3]


def _track(joints):
    T = len(joints)
    return HumanTrack(np.zeros((T, 1, 3), np.float32), np.zeros((0, 3), int), joints, list("abcd"))


def test_distance_to_rotated_box_and_contacts():
    T = 6
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    R = trimesh.transformations.rotation_matrix(np.pi / 4, [0, 0, 1])
    pose = np.tile(R, (T, 1, 1))
    pose[:, :3, 3] = [0.0, 0.0, 2.0]
    obj = ObjectTrack(np.asarray(box.vertices), np.asarray(box.faces), pose)
    # The right hand approaches along the rotated box's local +x axis (camera direction (1, 1)/sqrt2).
    axis = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    gaps = np.array([0.10, 0.04, 0.02, 0.01, 0.04, 0.08])
    joints = np.zeros((T, 4, 3))
    joints[:, 0] = [-1.0, 0.0, 2.0]
    joints[:, 1] = [-1.0, 0.1, 2.0]
    joints[:, 2] = [0.0, 0.0, 2.0] + (0.1 + gaps)[:, None] * axis  # nearest right point
    joints[:, 3] = joints[:, 2] + 0.05 * axis
    d = hand_object_distance(_track(joints), obj, _TwoPointHands())
    assert np.allclose(d[:, 1], gaps, atol=1e-5)
    assert np.allclose(d[:, 0], 1.0 - 0.1 * np.sqrt(2), atol=1e-5)  # to the rotated box's -x corner
    c = estimate_contacts(_track(joints), obj, _TwoPointHands(), ContactConfig(min_frames=1))
    assert c[:, 0].tolist() == [0.0] * T
    assert c[:, 1].tolist() == [0.0, 0.0, 1.0, 1.0, 1.0, 0.0]
    pred = np.full((T, 2), 0.7)
    assert np.allclose(estimate_contacts(_track(joints), obj, _TwoPointHands(), ContactConfig(backend="coconet"),
                                         predicted=pred), 0.7)


def test_contacts_with_anny_hand_touching_box():
    from cari4d.body import load_body_model

    torch.set_num_threads(1)
    bm = load_body_model("anny")
    p = bm.zero_params(2)
    with torch.no_grad():
        J = bm.forward(p, vertices=False).joints.numpy()
    palm = J[0, bm.palm_index("right")]
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    pose = np.tile(np.eye(4), (2, 1, 1))
    pose[0, :3, 3] = palm + [-0.05, 0.0, 0.0]  # the palm point inside the box's face region
    pose[1, :3, 3] = palm + [-0.5, 0.0, 0.0]  # 45 cm away
    obj = ObjectTrack(np.asarray(box.vertices), np.asarray(box.faces), pose)
    human = HumanTrack(np.zeros((2, 1, 3), np.float32), np.zeros((0, 3), int), J, bm.joint_names)
    c = estimate_contacts(human, obj, bm, ContactConfig(min_frames=1))
    assert c.tolist() == [[0.0, 1.0], [0.0, 0.0]]
