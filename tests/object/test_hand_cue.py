"""The holding hand's turn (`cari4d.object.hand_cue`): the palm landmarks' rotation is recovered,
only for a hand on the object, and it keeps the selection's rotation through a spin of a plain
object that neither silhouette, depth, colour nor texture can see."""

import numpy as np
import pytest

from cari4d.core.types import Camera, Frame
from cari4d.geometry.rotations import geodesic_angle
from cari4d.object.hand_cue import PALM, HandCueConfig, HandLandmarks, hand_turn, kabsch, turned
from cari4d.object.selection import select_object_track
from cari4d.object.selection_config import SelectionConfig
from cari4d.perception.factory import make_pose_generator
from cari4d.perception.object_mesh import ObjectMesh
from cari4d.perception.object_pose import rotvec_to_matrix

from object.test_flow import _angle, _image, _pose


def _hand(rng) -> np.ndarray:
    return rng.normal(0, 0.03, (21, 3))


def _landmarks(points3d: np.ndarray, uv: np.ndarray, conf: float = 0.9) -> HandLandmarks:
    """Both hands' slots: the left hand far off to the side, the right one at ``uv``."""
    T = len(points3d)
    p2 = np.zeros((T, 2, 21, 2))
    p2[:, 0] = [1.0, 1.0]  # the left hand in a corner, away from the object
    p2[:, 1] = uv
    p3 = np.zeros((T, 2, 21, 3))
    p3[:, 0] = points3d[:, :]
    p3[:, 1] = points3d
    return HandLandmarks(p2, p3, np.full((T, 2, 21), conf))


def test_kabsch_and_turned_recover_a_known_rotation():
    rng = np.random.default_rng(0)
    R = rotvec_to_matrix(np.array([0.2, -0.4, 0.1]))
    a = rng.normal(size=(6, 3))
    np.testing.assert_allclose(kabsch(a, a @ R.T + [1.0, 2.0, 3.0]), R, atol=1e-12)
    pose, centre = _pose([0.1, 0.2, 0.3], [0.0, 0.1, 1.0]), np.array([0.01, 0.02, 0.03])
    out = turned(pose, R, centre)
    np.testing.assert_allclose(out[:3, :3], R @ pose[:3, :3], atol=1e-12)
    np.testing.assert_allclose(out[:3, :3] @ centre + out[:3, 3], pose[:3, :3] @ centre + pose[:3, 3], atol=1e-12)


def test_the_turn_of_the_hand_on_the_object_and_only_of_it():
    rng = np.random.default_rng(1)
    R = rotvec_to_matrix(np.radians(12.0) * np.array([0.0, 0.6, 0.8]))
    a = _hand(rng)
    pts = np.stack([a, a @ R.T])
    mask = np.zeros((60, 80), bool)
    mask[20:40, 30:50] = True
    on = _landmarks(pts, np.full((21, 2), [45.0, 30.0]))
    np.testing.assert_allclose(hand_turn(on, 0, 1, mask), R, atol=1e-9)
    off = _landmarks(pts, np.full((21, 2), [75.0, 5.0]))  # the hand away from the object
    assert hand_turn(off, 0, 1, mask) is None
    unsure = _landmarks(pts, np.full((21, 2), [45.0, 30.0]), conf=0.3)
    assert hand_turn(unsure, 0, 1, mask) is None
    jump = rotvec_to_matrix(np.radians(60.0) * np.array([1.0, 0.0, 0.0]))
    assert hand_turn(_landmarks(np.stack([a, a @ jump.T]), on.points2d[0, 1]), 0, 1, mask) is None
    assert len(PALM) == 5 and HandCueConfig().min_points <= 21


@pytest.mark.parametrize("cue", [True, False])
def test_the_selection_follows_a_plain_spin_with_the_hand(cue):
    """A plain grey cylinder spins 60 degrees about its axis in 13 frames, turned by a hand whose
    landmarks turn with it: only the hand shows the spin."""
    import trimesh

    cam = Camera.from_fov(160, 120, 60)
    m = trimesh.creation.cylinder(radius=0.06, height=0.2, sections=48)
    mesh = ObjectMesh(np.asarray(m.vertices), np.asarray(m.faces), np.full((len(m.vertices), 3), 150, np.uint8))
    tilt = rotvec_to_matrix(np.array([1.1, 0.0, 0.3]))
    T = 13
    gt = np.stack([_pose(np.zeros(3), [0.0, 0.0, 0.6]) for _ in range(T)])
    for t in range(T):
        gt[t, :3, :3] = tilt @ rotvec_to_matrix(np.array([0.0, 0.0, np.radians(5.0 * t)]))
    frames = [Frame(t, *(lambda im: (im[0], im[2], im[1], None))(_image(cam, mesh, gt[t]))) for t in range(T)]
    a = _hand(np.random.default_rng(2))
    hands = _landmarks(np.stack([a @ (gt[t, :3, :3] @ gt[0, :3, :3].T).T for t in range(T)]),
                       np.full((21, 2), cam.project(gt[0, :3, 3][None])[0]))
    cfg = SelectionConfig(register_interval=0)
    cfg.hand.enabled = cue
    res = select_object_track(frames, cam, mesh, make_pose_generator("builtin"), cfg, start_pose=gt[0], hands=hands)
    errors = [_angle(res.poses[t], gt[t]) for t in range(T)]
    if cue:
        # it follows the spin; where the start stops explaining the mask, the refined candidate it
        # gives way to slides about the axis by a few degrees (7.7 and 15.2 deg here: measured)
        assert set(res.source[1:]) == {"hand"} and max(errors) < 20.0, (res.source, errors)
        assert res.ambiguous[1:].all()  # plain and symmetric: every twin explains it as well
    else:
        assert errors[-1] > 50.0, errors  # without the hand the spin is invisible (60 deg)
    assert np.degrees(geodesic_angle(res.poses[0, :3, :3], gt[0, :3, :3])) < 4.0  # frame 0 from the start pose


def test_a_hand_turning_beside_a_resting_object_does_not_turn_it():
    """A plain box rests while a hand on its edge turns 5 degrees a frame (reaching for it): its
    silhouette contradicts the hand's turn, so the selection keeps it still (before the check the
    hand turned synth-bench 16's resting object by 27 degrees in two frames)."""
    import trimesh

    cam = Camera.from_fov(160, 120, 60)
    m = trimesh.creation.box((0.2, 0.1, 0.06))
    mesh = ObjectMesh(np.asarray(m.vertices), np.asarray(m.faces), np.full((len(m.vertices), 3), 150, np.uint8))
    T = 9
    gt = np.stack([_pose([0.5, -0.3, 0.2], [0.0, 0.0, 0.6]) for _ in range(T)])
    frames = [Frame(t, *(lambda im: (im[0], im[2], im[1], None))(_image(cam, mesh, gt[t]))) for t in range(T)]
    a = _hand(np.random.default_rng(3))
    spin = [rotvec_to_matrix(np.array([0.0, np.radians(5.0 * t), 0.0])) for t in range(T)]
    hands = _landmarks(np.stack([a @ R.T for R in spin]), np.full((21, 2), cam.project(gt[0, :3, 3][None])[0]))
    assert hand_turn(hands, 0, 1, frames[0].object_mask) is not None  # the hand is on it and turns
    res = select_object_track(frames, cam, mesh, make_pose_generator("builtin"), SelectionConfig(register_interval=0),
                              start_pose=gt[0], hands=hands)
    assert "hand" not in set(res.source)
    assert max(_angle(res.poses[t], gt[t]) for t in range(T)) < 3.0
