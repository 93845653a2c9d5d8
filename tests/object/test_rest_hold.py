"""When the rest hold keeps a pose, when a tracked pose takes over, and when a rest may not start;
and the rotation gate's escape for a start that lags a fast turn."""

import numpy as np

from cari4d.core.types import Camera, Frame
from cari4d.geometry.render import render_object_poses
from cari4d.object.selection import SelectionConfig, select_object_track
from cari4d.perception.object_pose import PoseHypotheses, rotvec_to_matrix

from tests.object.test_selection import WanderingTracker, box_mesh, rot_err


class ExactTracker(WanderingTracker):
    """Registration and tracking both give the true pose."""

    def track(self, obs, mesh, previous):
        return self.register(obs, mesh)


class LaggingTracker(WanderingTracker):
    """Like a texture flow that lags a fast turn: the previous pose first, the true pose second."""

    def track(self, obs, mesh, previous):
        return PoseHypotheses(np.stack([previous, self.gt[self.frame_of[id(obs.rgb)]]]), np.ones(2))


def frames_of(cam, masks, depth=None):
    frames, frame_of = [], {}
    for t, m in enumerate(masks):
        rgb = np.where(m[..., None], 180, 40).astype(np.uint8)
        frame_of[id(rgb)] = t
        d = None if depth is None else np.where(m, depth[t], 0).astype(np.float32)
        frames.append(Frame(t, rgb, d, m, np.zeros(m.shape, bool)))
    return frames, frame_of


def poses_turning(n, deg_per_frame, axis, depth=1.0):
    P = np.tile(np.eye(4), (n, 1, 1))
    for t in range(n):
        P[t, :3, :3] = rotvec_to_matrix(np.asarray(axis, float) * np.radians(deg_per_frame * t))
        P[t, :3, 3] = [0.0, 0.0, depth]
    return P


def test_an_unchanged_image_keeps_the_held_pose_when_its_iou_dips_below_the_anchors():
    """The box rests; in frame 12 a 3 % blob of the mask is lost (the image test still passes),
    so the held pose explains that frame worse than it explained the anchor. No tracked pose
    explains it better, so the hold goes on: the pose is frame 0's on every frame (comparing the
    two frames' IoUs had ended the rest there, and the tracker's 3 deg noise came in)."""
    n = 30
    cam = Camera.from_fov(320, 240, 60)
    gt = poses_turning(n, 0.0, [0, 0, 1], 0.8)
    gt[:, :3, :3] = rotvec_to_matrix(np.array([0.4, -0.3, 0.2]))
    mesh = box_mesh()
    masks = render_object_poses(cam, mesh.vertices, mesh.faces, gt).instance >= 0
    ys, xs = np.nonzero(masks[12])
    cy, cx = ys.mean(), xs.mean()
    blob = (np.arange(240)[:, None] - cy) ** 2 + (np.arange(320)[None] - cx) ** 2 < (0.1 * np.sqrt(masks[12].sum())) ** 2
    masks[12] &= ~blob
    assert 0.02 < blob.sum() / masks[0].sum() < 0.05
    frames, frame_of = frames_of(cam, masks)
    res = select_object_track(frames, cam, mesh, WanderingTracker(gt, frame_of), SelectionConfig(register_interval=0))
    assert set(res.source[1:]) == {"rest"}
    assert np.abs(res.poses - res.poses[0]).max() == 0.0


def test_a_rest_does_not_start_on_a_frame_that_turned():
    """The box turns 2.5 deg a frame about the line of sight: one frame's step leaves its mask within
    the image test (IoU >= 0.95), two do not. Frame 1 is held at frame 0's pose (nothing says it
    turned yet); from frame 2 on every frame has just turned, so no rest starts and the exact
    tracker's pose stands (without the guard frame 3 held frame 2's pose and frame 2 took frame 3's)."""
    n = 8
    cam = Camera.from_fov(320, 240, 60)
    gt = poses_turning(n, 2.5, [0, 0, 1], 0.8)
    mesh = box_mesh()
    masks = render_object_poses(cam, mesh.vertices, mesh.faces, gt).instance >= 0
    step_iou = (masks[0] & masks[1]).sum() / (masks[0] | masks[1]).sum()
    assert step_iou >= 0.95 > (masks[0] & masks[2]).sum() / (masks[0] | masks[2]).sum()
    frames, frame_of = frames_of(cam, masks)
    cfg = SelectionConfig(register_interval=0)
    res = select_object_track(frames, cam, mesh, ExactTracker(gt, frame_of), cfg)
    assert "rest" not in set(res.source[2:])
    assert rot_err(res.poses[2:], gt[2:]).max() < 1e-6
    cfg.rest_start_deg = 1e3
    unguarded = select_object_track(frames, cam, mesh, ExactTracker(gt, frame_of), cfg)
    assert rot_err(unguarded.poses[2:], gt[2:]).max() > 2.0


def test_a_candidate_outside_the_gate_passes_when_it_explains_the_mask_far_better():
    """The box turns 20 deg a frame about the line of sight, beyond the one-frame rotation gate
    (15.5 deg), and the tracker offers the previous pose before the true one. The true pose
    explains the mask more than 0.1 IoU better than the stuck one, so it passes: every frame
    exact. Without the escape the stuck pose is kept while its IoU passes the tracking threshold.
    Without depth, where a silhouette alone is too weak a cue to leave the gate for, the track
    counts as lost instead and the paper's procedure takes over (registration, jumps)."""
    n = 6
    cam = Camera.from_fov(320, 240, 60)
    gt = poses_turning(n, 20.0, [0, 0, 1], 1.0)
    mesh = box_mesh()
    out = render_object_poses(cam, mesh.vertices, mesh.faces, gt, maps=("instance", "depth"))
    masks = out.instance >= 0
    frames, frame_of = frames_of(cam, masks, out.depth)
    cfg = SelectionConfig(register_interval=0, rest_mask_iou=0)
    res = select_object_track(frames, cam, mesh, LaggingTracker(gt, frame_of), cfg)
    assert rot_err(res.poses, gt).max() < 1e-6
    assert set(res.source[1:]) == {"track"}
    no_depth, frame_of_rgb = frames_of(cam, masks)
    rgb_alone = select_object_track(no_depth, cam, mesh, LaggingTracker(gt, frame_of_rgb), cfg)
    assert "track" not in set(rgb_alone.source[1:])
    cfg.gate_escape_iou = 0.0
    stuck = select_object_track(frames, cam, mesh, LaggingTracker(gt, frame_of), cfg)
    assert rot_err(stuck.poses, gt).max() > 15.0
