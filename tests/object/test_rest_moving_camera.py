"""A resting object under a moving camera is held still in the world, not in the camera."""

import numpy as np

from cari4d.core.types import Camera, Frame
from cari4d.geometry.render import render_object_poses
from cari4d.geometry.rotations import geodesic_angle
from cari4d.object.selection import SelectionConfig, select_object_track
from cari4d.perception.camera_motion import CameraMotion
from cari4d.perception.object_pose import rotvec_to_matrix

from tests.object.test_selection import WanderingTracker, box_mesh


def camera_path(n):
    """World (frame 0's camera) -> camera per frame: 6 mm sideways and 0.15 deg of pan a frame."""
    E = np.tile(np.eye(4), (n, 1, 1))
    for t in range(n):
        E[t, :3, :3] = rotvec_to_matrix(np.array([0.0, np.radians(-0.15 * t), 0.0]))
        E[t, :3, 3] = -E[t, :3, :3] @ np.array([0.006 * t, 0.0, 0.0])
    return E


def world_err(poses, E, world):
    """(deg, m) of each frame's pose taken back to the world, against the object's world pose."""
    W = np.linalg.inv(E) @ poses
    return (np.degrees([geodesic_angle(w[:3, :3], world[:3, :3]) for w in W]),
            np.linalg.norm(W[:, :3, 3] - world[:3, 3], axis=1))


def test_a_resting_box_stays_still_in_the_world_while_the_camera_dollies():
    """40 frames, the camera moves 0.23 m and pans 6 deg: the box's image slides ~90 px. Given the
    camera's motion the hold keeps the box exactly where frame 0 put it; without it every frame is
    tracked again and the pose wanders."""
    n = 40
    cam = Camera.from_fov(320, 240, 60)
    mesh = box_mesh()
    world = np.eye(4)
    world[:3, :3] = rotvec_to_matrix(np.array([0.4, -0.3, 0.2]))
    world[:3, 3] = [0.05, 0.0, 1.5]
    E = camera_path(n)
    gt = E @ world
    out = render_object_poses(cam, mesh.vertices, mesh.faces, gt, maps=("instance", "depth"))
    masks = out.instance >= 0
    frames, frame_of = [], {}
    for t in range(n):
        rgb = np.where(masks[t][..., None], 180, 40).astype(np.uint8)
        frame_of[id(rgb)] = t
        frames.append(Frame(t, rgb, np.where(masks[t], out.depth[t], 0).astype(np.float32), masks[t],
                            np.zeros((240, 320), bool)))
    motion = CameraMotion(E, np.ones(n, bool), "background")
    res = select_object_track(frames, cam, mesh, WanderingTracker(gt, frame_of), SelectionConfig(register_interval=30),
                              motion=motion)
    assert set(res.source[1:]) == {"rest"}
    deg, m = world_err(res.poses, E, world)
    assert deg.max() < 1e-6 and m.max() < 1e-9  # frame 0's registration is exact; nothing moves it
    still = select_object_track(frames, cam, mesh, WanderingTracker(gt, frame_of), SelectionConfig(register_interval=30))
    deg, m = world_err(still.poses, E, world)
    assert "track" in set(still.source) and deg.mean() > 1.0  # the tracker's 3 deg noise, frame after frame
