"""Flips (`cari4d.object.flips`): a box's half-turned twin has its silhouette; the texture tells
them apart and the flip is undone; without texture the frame is marked ambiguous."""

from dataclasses import replace

import numpy as np

from cari4d.core.types import Camera
from cari4d.geometry.render import render_object_poses
from cari4d.geometry.rotations import geodesic_angle
from cari4d.object.flips import FlipConfig, check_flips, half_turns
from cari4d.object.flow import texture_agreement
from cari4d.object.overlap import occlusion_aware_iou
from cari4d.perception.object_pose import rotvec_to_matrix

from object.test_flow import _speckled


def _scene(grey=False):
    import trimesh

    cam = Camera.from_fov(240, 180, 60)
    mesh = _speckled(trimesh.creation.box((0.24, 0.16, 0.1)), seed=3)
    if grey:
        mesh = replace(mesh, vertex_colors=np.full_like(mesh.vertex_colors, 160))
    pose = np.eye(4)
    pose[:3, :3] = rotvec_to_matrix(np.array([0.5, -0.3, 0.2]))
    pose[:3, 3] = [0.02, -0.01, 0.7]
    out = render_object_poses(cam, mesh.vertices, mesh.faces, pose[None], vertex_colors=mesh.vertex_colors)
    return cam, mesh, pose, out.rgb[0], out.instance[0] >= 0


def _scorers(cam, mesh, rgb, mask):
    def iou_of(t, poses):
        rend = render_object_poses(cam, mesh.vertices, mesh.faces, poses, maps=("instance",)).instance >= 0
        return occlusion_aware_iou(rend, mask, None)

    def agree_of(t, poses):
        return texture_agreement(cam, mesh, poses, rgb, mask)

    return iou_of, agree_of


def test_twins_are_half_turns_about_the_axes_through_the_centre():
    pose = np.eye(4)
    pose[:3, :3] = rotvec_to_matrix(np.array([0.3, 0.2, -0.1]))
    pose[:3, 3] = [0.1, 0.0, 1.0]
    centre = np.array([0.01, 0.02, -0.03])
    tw = pose[None] @ half_turns(centre)  # its twins
    np.testing.assert_allclose(np.degrees(geodesic_angle(tw[:, :3, :3], pose[None, :3, :3])), 180.0, atol=1e-6)
    for P in tw:  # the centre stays where it was
        np.testing.assert_allclose(P[:3, :3] @ centre + P[:3, 3], pose[:3, :3] @ centre + pose[:3, 3], atol=1e-12)


def test_a_flipped_textured_box_is_turned_back_by_its_texture():
    cam, mesh, true_pose, rgb, mask = _scene()
    iou_of, agree_of = _scorers(cam, mesh, rgb, mask)
    wrong = true_pose @ half_turns(np.zeros(3))[2]  # half a turn about its own z: the same silhouette
    assert iou_of(0, wrong[None])[0] > 0.97
    poses = np.repeat(wrong[None], 3, 0)  # three frames tracked flipped (the image is the same)
    flipped, ambiguous = check_flips(poses, np.full(3, iou_of(0, wrong[None])[0]), np.ones(3), np.ones(3, bool),
                                     iou_of, agree_of, np.zeros(3), FlipConfig())
    assert flipped.all() and not ambiguous.any()
    assert np.degrees(geodesic_angle(poses[:, :3, :3], true_pose[None, :3, :3])).max() < 1e-6
    # one flipped frame between right ones: a lone winner is not trusted, only marked
    poses = np.stack([true_pose, wrong, true_pose])
    flipped, ambiguous = check_flips(poses, iou_of(0, poses), np.ones(3), np.ones(3, bool), iou_of, agree_of,
                                     np.zeros(3), FlipConfig())
    assert not flipped.any() and ambiguous.tolist() == [False, True, False] and np.array_equal(poses[1], wrong)
    # the right pose is kept as it is
    poses = true_pose[None].copy()
    flipped, ambiguous = check_flips(poses, iou_of(0, poses), np.ones(1), np.ones(1, bool), iou_of, agree_of,
                                     np.zeros(3), FlipConfig())
    assert not flipped[0] and not ambiguous[0] and np.array_equal(poses[0], true_pose)


def test_without_texture_a_twin_as_good_marks_the_frame_ambiguous():
    cam, mesh, true_pose, rgb, mask = _scene(grey=True)
    iou_of, agree_of = _scorers(cam, mesh, rgb, mask)
    for agree in (agree_of, None):  # a plain mesh, or no colours at all
        poses = true_pose[None].copy()
        flipped, ambiguous = check_flips(poses, iou_of(0, poses), np.ones(1), np.ones(1, bool), iou_of, agree,
                                         np.zeros(3), FlipConfig())
        assert ambiguous[0] and not flipped[0] and np.array_equal(poses[0], true_pose)
    # a frame too little seen is not judged
    flipped, ambiguous = check_flips(true_pose[None].copy(), iou_of(0, true_pose[None]), np.array([0.1]),
                                     np.ones(1, bool), iou_of, None, np.zeros(3), FlipConfig())
    assert not ambiguous[0]


def test_a_segment_arriving_half_turned_at_a_gap_is_turned_back_as_one():
    from cari4d.object.flips import segment_flip

    before = np.eye(4)
    before[:3, :3] = rotvec_to_matrix(np.array([0.3, -0.2, 0.1]))
    before[:3, 3] = [0.0, 0.1, 1.0]
    centre = np.array([0.02, 0.0, -0.01])
    moved = before.copy()
    moved[:3, :3] = rotvec_to_matrix(np.array([0.0, np.radians(8.0), 0.0])) @ before[:3, :3]  # 8 deg later
    for k, M in enumerate(half_turns(centre)):
        arrived = moved @ M  # the segment took the twin about axis k
        fix = segment_flip(before, arrived, centre)
        assert fix is not None
        np.testing.assert_allclose((arrived @ fix)[:3, :3], moved[:3, :3], atol=1e-9)
    assert segment_flip(before, moved, centre) is None  # a consistent segment is left alone
    quarter = moved.copy()
    quarter[:3, :3] = rotvec_to_matrix(np.array([0.0, 0.0, np.pi / 2])) @ moved[:3, :3]
    assert segment_flip(before, quarter, centre) is None  # not a half turn: no twin gains 90 deg


def test_a_run_of_frames_without_a_half_turn_between_them_is_turned_together_or_not_at_all():
    from cari4d.object.flips import continuous_runs

    cam, mesh, true_pose, rgb, mask = _scene()
    iou_of, agree_of = _scorers(cam, mesh, rgb, mask)
    wrong = true_pose @ half_turns(np.zeros(3))[2]
    # run 1: three frames judged flipped and a fourth too little seen to judge; a half turn to run 2
    poses = np.stack([wrong] * 4 + [true_pose] * 2)
    assert continuous_runs(poses).tolist() == [0, 0, 0, 0, 1, 1]
    vis = np.array([1.0, 1.0, 1.0, 0.1, 1.0, 1.0])
    flipped, ambiguous = check_flips(poses, iou_of(0, poses), vis, np.ones(6, bool), iou_of, agree_of,
                                     np.zeros(3), FlipConfig())
    assert flipped.tolist() == [True] * 4 + [False] * 2 and not ambiguous.any()
    assert np.degrees(geodesic_angle(poses[:, :3, :3], true_pose[None, :3, :3])).max() < 1e-6
    # a run of six right poses whose texture prefers the twin on two frames (noise): kept, marked
    poses = np.stack([true_pose] * 6)

    def noisy(t, candidates):
        scores = np.full(len(candidates), 0.5)
        scores[0] = 0.3 if t in (1, 4) else 0.9
        return scores

    flipped, ambiguous = check_flips(poses, iou_of(0, poses), np.ones(6), np.ones(6, bool), iou_of, noisy,
                                     np.zeros(3), FlipConfig(min_run=1))
    assert not flipped.any() and ambiguous.tolist() == [False, True, False, False, True, False]
    assert np.array_equal(poses, np.stack([true_pose] * 6))


def test_a_twin_the_silhouette_rejects_is_tracked_to_the_frame_before_it_is_judged():
    """The tracked pose is the half-turned truth and 15 deg off (a round board after a lost turn):
    its twin is 15 deg from the truth, explains the mask worse (IoU 0.6 against the pose's 0.9), so
    it is no rival and the flip stays. Tracked to the frame first (the stand-in tracker converges
    within 30 deg) on every 4th frame, the twin becomes the truth, a rival with the better texture,
    and the run turns, each frame to its own tracked twin."""
    from cari4d.geometry.rotations import geodesic_angle as angle

    truth = np.eye(4)
    truth[:3, :3] = rotvec_to_matrix(np.array([0.4, 0.1, -0.2]))
    truth[:3, 3] = [0.0, 0.0, 1.0]
    M = half_turns(np.zeros(3))
    err = np.eye(4)
    err[:3, :3] = rotvec_to_matrix(np.radians([15.0, 0.0, 0.0]))
    pose = truth @ M[1] @ err

    def deg(P, Q):
        return np.degrees(angle(P[:, :3, :3], np.broadcast_to(Q[:3, :3], P[:, :3, :3].shape)))

    def iou_of(t, poses):
        return np.where(deg(poses, truth) < 1.0, 0.95, np.where(deg(poses, pose) < 1.0, 0.9, 0.6))

    def agree_of(t, poses):
        return np.where(deg(poses, truth) < 1.0, 0.5, 0.1)

    def refine_of(t, poses):
        out = np.where((deg(poses, truth) < 30.0)[:, None, None], truth[None], poses)
        return out, iou_of(t, out)

    n = 12  # every 4th frame's twins are tracked: 3 votes, the run's minimum
    poses = np.repeat(pose[None], n, 0)
    flipped, _ = check_flips(poses, iou_of(0, poses), np.ones(n), np.ones(n, bool), iou_of, agree_of,
                             np.zeros(3), FlipConfig())
    assert not flipped.any()  # no rival without the refinement
    flipped, ambiguous = check_flips(poses, iou_of(0, poses), np.ones(n), np.ones(n, bool), iou_of, agree_of,
                                     np.zeros(3), FlipConfig(), refine_of=refine_of)
    assert flipped.all() and not ambiguous.any()
    assert deg(poses, truth).max() < 1e-6  # the frames between the votes are tracked to the truth too
