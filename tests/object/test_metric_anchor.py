"""The object's metric scale without object depth: frame 0's anchor and the hands' ruler."""

import numpy as np
import pytest

from cari4d.core.types import Camera
from cari4d.geometry.rotations import random_rotation
from cari4d.geometry.sampling import sample_surface
from cari4d.object.metric_anchor import (
    MetricAnchorConfig,
    anchor_depth,
    contact_factor,
    hand_depth_ratios,
    provisional_scale,
)
from cari4d.perception.builtin_pose import BuiltinPoseConfig, BuiltinPoseGenerator

from object.test_scale_search import frame_of, unit_box

CAM = Camera.from_fov(320, 240, 60)


def _track(T=12, seed=0):
    """Metric poses of a 0.3 m box moving in front of the camera and hand centres on its surface."""
    rng = np.random.default_rng(seed)
    mesh = unit_box().scaled(0.15)
    pts, _, _ = sample_surface(mesh.vertices, mesh.faces, 2000, seed=1)
    poses = np.tile(np.eye(4), (T, 1, 1))
    poses[:, :3, :3] = random_rotation(seed, T)
    poses[:, :3, 3] = np.stack([rng.uniform(-0.3, 0.3, T), rng.uniform(-0.2, 0.2, T), rng.uniform(1.8, 3.0, T)], -1)
    hands = np.full((T, 2, 3), np.nan)
    for t in range(T):
        world = pts @ poses[t, :3, :3].T + poses[t, :3, 3]
        side = world[np.argmax(world[:, 0])]  # the hand on the object's right-most point (a side grasp)
        hands[t, 1] = side + [0.02, 0.0, 0.0]  # the palm centre ~2 cm off the surface
    return mesh, pts, poses, hands


def test_contact_factor_recovers_the_scale_of_a_provisional_track_within_3_percent():
    mesh, pts, poses, hands = _track()
    k_true = 1.3
    prov = poses.copy()
    prov[:, :3, 3] /= k_true  # what an RGB-only tracker gives at scale 1 / 1.3 of the truth
    k, info = contact_factor(prov, pts / k_true, hands, CAM, MetricAnchorConfig())
    assert info["hand_frames"] == len(poses) and "kept" not in info
    assert k == pytest.approx(k_true, rel=0.03)


def test_too_few_hand_frames_keep_the_provisional_scale_and_say_why():
    mesh, pts, poses, hands = _track(T=3)
    k, info = contact_factor(poses, pts, hands, CAM, MetricAnchorConfig(min_frames=5))
    assert k == 1.0 and "only 3 hand-frames" in info["kept"]
    far = hands.copy()
    far[:, 1, 0] += 1.0  # a metre to the side: the hand's image is off the object's
    assert len(hand_depth_ratios(poses, pts, far, CAM, MetricAnchorConfig())) == 0


def test_anchor_is_the_hand_on_the_object_s_mask_else_the_person():
    mask = np.zeros(CAM.size, bool)
    mask[100:140, 150:190] = True
    on = np.array([[np.nan] * 3, [(170 - CAM.cx) * 2.5 / CAM.fx, (120 - CAM.cy) * 2.5 / CAM.fy, 2.5]])
    assert anchor_depth(mask, on, 3.4, CAM, MetricAnchorConfig()) == (2.5, "hand")
    off = on.copy()
    off[1, 0] += 1.0
    assert anchor_depth(mask, off, 3.4, CAM, MetricAnchorConfig()) == (3.4, "person")


def test_provisional_scale_puts_the_silhouette_registered_mesh_at_the_anchor_depth():
    cam = Camera.from_fov(96, 72, 60)
    mesh = unit_box()
    pose = np.eye(4)
    pose[:3, :3] = random_rotation(1, 1)[0]
    pose[:3, 3] = [0.02, 0.01, 0.95]
    frame = frame_of(mesh, 0.15, pose, cam)
    frame.depth = None  # silhouette only
    gen = BuiltinPoseGenerator(BuiltinPoseConfig(n_views=12, n_inplane=4, roi_size=48, num_output=4,
                                                 rgb_refine_top=2))
    no_hands = np.full((2, 3), np.nan)
    # anchored at the object's true depth, the scale is the true one up to the silhouette's fit
    s, info = provisional_scale(frame, cam, mesh, gen, no_hands, 0.95, MetricAnchorConfig())
    assert info["anchor"] == "person" and s == pytest.approx(0.15, rel=0.08)
    # an anchor 30 % too far gives a scale 30 % too large: the image does not tell them apart
    s2, _ = provisional_scale(frame, cam, mesh, gen, no_hands, 0.95 * 1.3, MetricAnchorConfig())
    assert s2 / s == pytest.approx(1.3, rel=0.03)


def test_surface_samples_follow_the_object_s_area():
    from cari4d.object.metric_anchor import surface_samples

    cfg = MetricAnchorConfig()
    small, large = unit_box().scaled(0.1), unit_box().scaled(0.6)  # 0.2 m and 1.2 m boxes
    assert len(surface_samples(small, cfg)) == cfg.sample_bounds[0]
    area = 0.36 * 2 * (2.0 * 1.4 + 2.0 * 0.9 + 1.4 * 0.9)  # m^2 of the 1.2 x 0.84 x 0.54 m box
    assert len(surface_samples(large, cfg)) == int(area * cfg.sample_density)
    assert len(surface_samples(unit_box().scaled(2.0), cfg)) == cfg.sample_bounds[1]
