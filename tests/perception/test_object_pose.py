"""Builtin pose generator: a known pose of a rendered, textured, noisy box is recovered."""

import numpy as np
import pytest

from cari4d.geometry.render import render_object_poses
from cari4d.geometry.rotations import geodesic_angle, random_rotation
from cari4d.perception.builtin_pose import BuiltinPoseGenerator
from cari4d.perception.factory import make_pose_generator
from cari4d.perception.object_pose import (
    PoseHypotheses,
    PoseObservation,
    cluster_poses,
    filter_depth,
    mask_roi,
    sample_into_roi,
)
from cari4d.perception.object_mesh import ObjectMesh
from cari4d.core.types import Camera


def textured_box(ext=(0.3, 0.2, 0.12)) -> ObjectMesh:
    """A box with one distinct colour per side (so no pose symmetry survives the colour term)."""
    import trimesh

    m = trimesh.creation.box(ext)
    m.unmerge_vertices()
    colours = {(0, 1): [220, 40, 40], (0, -1): [40, 220, 40], (1, 1): [40, 40, 220],
               (1, -1): [220, 220, 40], (2, 1): [220, 40, 220], (2, -1): [40, 220, 220]}
    vc = np.zeros((len(m.vertices), 3), np.uint8)
    for fi, n in enumerate(m.face_normals):
        a = int(np.argmax(np.abs(n)))
        vc[m.faces[fi]] = colours[(a, int(np.sign(n[a])))]
    return ObjectMesh(np.asarray(m.vertices), np.asarray(m.faces), vc)


def observe(cam, mesh, pose, rng, depth_noise=0.003, rgb_noise=8.0):
    out = render_object_poses(cam, mesh.vertices, mesh.faces, pose[None], vertex_colors=mesh.vertex_colors)
    mask = out.instance[0] >= 0
    depth = np.where(mask, out.depth[0] + rng.normal(0, depth_noise, mask.shape), 0.0).astype(np.float32)
    rgb = np.clip(out.rgb[0] + rng.normal(0, rgb_noise, out.rgb[0].shape), 0, 255).astype(np.uint8)
    return PoseObservation(cam, rgb, mask, depth)


@pytest.fixture(scope="module")
def scene():
    cam = Camera.from_fov(160, 120, 60)
    mesh = textured_box()
    pose = np.eye(4)
    pose[:3, :3] = random_rotation(5, 1)[0]
    pose[:3, 3] = [0.05, -0.03, 1.2]
    return cam, mesh, pose, observe(cam, mesh, pose, np.random.default_rng(3))


def errors(poses, gt):
    return np.degrees(geodesic_angle(poses[:, :3, :3], gt[None, :3, :3])), np.linalg.norm(poses[:, :3, 3] - gt[:3, 3], axis=-1)


def test_register_rgbd_recovers_known_pose(scene):
    cam, mesh, pose, obs = scene
    gen = make_pose_generator("builtin")
    assert len(gen.rotation_grid()) >= 240
    # Re-registration seeds rotate the whole grid by one fixed rotation of 7.5-15 deg.
    g0, g1 = gen.rotation_grid(0), gen.rotation_grid(1)
    d = np.degrees(geodesic_angle(g0, g1))
    assert np.allclose(d, d[0]) and 7.4 < d[0] < 15.1
    h = gen.register(obs, mesh)
    assert 1 < len(h) <= gen.cfg.num_output
    assert np.all(np.diff(h.scores) <= 0)  # ranked best first
    rot, tr = errors(h.poses, pose)
    assert rot[0] < 5.0 and tr[0] < 0.02
    # The others are genuinely different hypotheses (clustered at 10 deg / 0.1 m).
    assert np.all((rot[1:] > 9.9) | (tr[1:] > 0.099))


def test_register_rgb_only_recovers_known_pose(scene):
    cam, mesh, pose, obs = scene
    h = BuiltinPoseGenerator().register(obs.rgb_only(), mesh)
    rot, tr = errors(h.poses, pose)
    assert h.mode[0] == "rgb"
    assert rot[0] < 5.0 and tr[0] < 0.03  # distance from size alone: a little looser


def test_track_from_perturbed_previous_pose(scene):
    cam, mesh, pose, obs = scene
    prev = pose.copy()
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    from cari4d.perception.object_pose import rotvec_to_matrix

    prev[:3, :3] = rotvec_to_matrix(axis * np.radians(6.0)) @ pose[:3, :3]
    prev[:3, 3] += [0.012, -0.008, 0.015]
    h = BuiltinPoseGenerator().track(obs, mesh, prev)
    rot, tr = errors(h.poses, pose)
    assert rot[0] < 2.0 and tr[0] < 0.005
    # Nothing observed (full occlusion): the previous pose is held.
    empty = PoseObservation(cam, obs.rgb, np.zeros_like(obs.mask), obs.depth)
    held = BuiltinPoseGenerator().track(empty, mesh, prev)
    assert len(held) == 1 and np.allclose(held.poses[0], prev)
    assert len(BuiltinPoseGenerator().register(empty, mesh)) == 0


def test_cluster_poses_keeps_best_of_each_cluster():
    from cari4d.perception.object_pose import rotvec_to_matrix

    P = np.tile(np.eye(4), (4, 1, 1))
    P[1, :3, :3] = rotvec_to_matrix(np.array([0, 0, np.radians(5.0)]))  # 5 deg from 0: merged
    P[2, :3, :3] = rotvec_to_matrix(np.array([0, 0, np.radians(25.0)]))  # 20 deg from 1: kept
    P[3, :3, 3] = [0.2, 0, 0]  # same rotation, 0.2 m away: kept
    assert cluster_poses(P, np.array([1, 0, 2, 3]), 10.0, 0.1).tolist() == [1, 2, 3]


def test_filter_depth_erodes_by_distance_and_smooths():
    depth = np.full((40, 40), 2.0)
    mask = np.zeros((40, 40), bool)
    mask[10:30, 10:30] = True
    noisy = depth + np.random.default_rng(0).normal(0, 0.004, depth.shape)
    out = filter_depth(noisy, mask, radius=2, erode_px_at_1m=2.0)
    # At 2 m the erosion radius is 1 px: 20x20 -> 18x18 valid pixels.
    assert (out > 0).sum() == 18 * 18
    assert np.std(out[out > 0] - 2.0) < 0.6 * 0.004
    assert not out[~mask].any()


def test_roi_sampling_matches_camera_crop():
    cam = Camera.from_fov(64, 48, 60)
    mask = np.zeros((48, 64), bool)
    mask[10:20, 30:40] = True
    roi = mask_roi(mask, 1.0)
    assert roi == (30.0, 10.0, 40.0, 20.0)
    crop = sample_into_roi(mask, roi, 10)
    assert crop.all()
    c = cam.crop(roi, (10, 10))
    # The crop camera's principal point moves with the ROI.
    assert np.isclose(c.cx, cam.cx - 30.0) and np.isclose(c.cy, cam.cy - 10.0)


def test_hypotheses_container():
    h = PoseHypotheses(np.tile(np.eye(4), (3, 1, 1)), [0.1, 0.9, 0.5]).ranked()
    assert h.scores.tolist() == [0.9, 0.5, 0.1]
    assert len(list(h)) == 3 and len(h.top(2)) == 2
    assert len(PoseHypotheses.concat([h, PoseHypotheses.empty(), h])) == 6


def test_masked_median_and_batched_solver_by_hand():
    from cari4d.perception.builtin_pose import _masked_median, _solve_spd

    v = np.array([[[5.0, 1.0], [3.0, 9.0]], [[2.0, 8.0], [4.0, 6.0]], [[1.0, 1.0], [1.0, 1.0]]])
    m = np.array([[[1, 1], [1, 0]], [[1, 1], [1, 1]], [[0, 0], [0, 0]]], bool)
    med = _masked_median(v, m)
    assert med[0] == 3.0 and med[1] == 5.0 and np.isnan(med[2])  # {1,3,5}; {2,4,6,8}; nothing
    A = np.array([[[4.0, 2.0], [2.0, 3.0]]])
    b = np.array([[2.0, 5.0]])  # 4x + 2y = 2, 2x + 3y = 5 -> x = -0.5, y = 2
    assert np.allclose(_solve_spd(A, b), [[-0.5, 2.0]])
    rng = np.random.default_rng(0)
    M = rng.normal(size=(5, 6, 6))
    S = M @ M.transpose(0, 2, 1) + np.eye(6)
    r = rng.normal(size=(5, 6))
    assert np.allclose(_solve_spd(S, r), np.linalg.solve(S, r[..., None])[..., 0])
