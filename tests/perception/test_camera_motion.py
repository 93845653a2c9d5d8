"""The camera's motion from the background, on a textured room rendered under a known camera path."""

import numpy as np

from cari4d.core.types import Camera, Frame
from cari4d.geometry.rotations import geodesic_angle
from cari4d.perception.camera_motion import CameraMotionConfig, estimate_camera_motion
from cari4d.perception.object_pose import rotvec_to_matrix

CAM = Camera.from_fov(320, 240, 60)


def texture(rng, n=128):
    import cv2

    return cv2.GaussianBlur(rng.random((n, n)).astype(np.float32), (0, 0), 1.2)


def room(E: np.ndarray, tex_wall, tex_floor):
    """(rgb, depth) of a textured wall (z = 6 m) and floor (y = 0.6 m) seen by a camera whose
    world -> camera transform is ``E``: each pixel's ray meets the nearer plane."""
    v, u = np.mgrid[0:CAM.height, 0:CAM.width]
    d_cam = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones(u.shape)], -1)
    R, t = E[:3, :3], E[:3, 3]
    o, d = -R.T @ t, d_cam @ R  # world origin and ray directions (row vectors: R^T d)
    s_wall = (6.0 - o[2]) / d[..., 2]
    with np.errstate(divide="ignore"):
        s_floor = np.where(d[..., 1] > 1e-6, (0.6 - o[1]) / d[..., 1], np.inf)
    floor = s_floor < s_wall
    s = np.where(floor, s_floor, s_wall)
    X = o + d * s[..., None]
    import cv2

    a = X[..., 0] * 40  # texels: 2.5 cm each, sampled bilinearly (no aliasing)
    b = np.where(floor, X[..., 2], X[..., 1]) * 40
    n = tex_wall.shape[0]
    look = [cv2.remap(tx, np.mod(a, n).astype(np.float32), np.mod(b, n).astype(np.float32), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_WRAP) for tx in (tex_wall, tex_floor)]
    g = np.where(floor, look[1], look[0])
    rgb = np.repeat((40 + 200 * g)[..., None], 3, -1).astype(np.uint8)
    depth = (s * (d_cam @ np.array([0, 0, 1.0]))).astype(np.float32)  # ray parameter -> z (d_cam has z = 1)
    return rgb, depth


def dolly(n: int) -> np.ndarray:
    """World -> camera per frame: 8 mm sideways and 0.1 deg of pan a frame (the image moves 26 px)."""
    E = np.tile(np.eye(4), (n, 1, 1))
    for t in range(n):
        E[t, :3, :3] = rotvec_to_matrix(np.array([0.0, np.radians(-0.1 * t), 0.0]))
        E[t, :3, 3] = -E[t, :3, :3] @ np.array([0.008 * t, 0.0, 0.0])
    return E


def frames_of(E, depth=True):
    rng = np.random.default_rng(0)
    wall, floor = texture(rng), texture(rng)
    out = []
    for t in range(len(E)):
        rgb, z = room(E[t], wall, floor)
        person = np.zeros(z.shape, bool)
        person[60:200, 130 + t: 170 + t] = True  # someone walking across: not background
        out.append(Frame(t, rgb, z if depth else None, None, person))
    return out


def test_a_dollying_panning_camera_is_recovered_against_the_background():
    n = 30
    E = dolly(n)
    cm = estimate_camera_motion(frames_of(E), CAM)
    assert cm.method == "background" and cm.valid.all()
    for t in range(n):
        truth = E[t] @ np.linalg.inv(E[0])
        assert np.degrees(geodesic_angle(cm.extrinsics[t, :3, :3], truth[:3, :3])) < 0.05  # of 2.9 deg
        assert np.linalg.norm(cm.extrinsics[t, :3, 3] - truth[:3, 3]) < 0.008  # of 0.23 m
    a, b = 7, 23
    assert np.allclose(cm.between(a, b), cm.extrinsics[b] @ np.linalg.inv(cm.extrinsics[a]))


def test_a_still_camera_is_exactly_still():
    E = np.tile(np.eye(4), (8, 1, 1))
    cm = estimate_camera_motion(frames_of(E), CAM)
    assert cm.method == "static" and not cm.moving
    assert np.array_equal(cm.extrinsics, np.tile(np.eye(4), (8, 1, 1)))


def test_without_depth_nothing_is_estimated():
    cm = estimate_camera_motion(frames_of(dolly(5), depth=False), CAM)
    assert cm.method == "none" and not cm.valid.any()
    off = estimate_camera_motion(frames_of(dolly(5)), CAM, CameraMotionConfig(enabled=False))
    assert off.method == "none" and off.info["reason"] == "off"
