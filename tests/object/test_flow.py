"""The texture flow (`cari4d.object.flow`): a textured object's motion between two frames is
recovered from its feature tracks, and it keeps the selection's rotation through a turn that the
silhouette and the depth cannot see (a cylinder spinning about its own axis)."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from cari4d.core.types import Camera, Frame
from cari4d.geometry.render import render_object_poses
from cari4d.geometry.rotations import geodesic_angle
from cari4d.object.flow import FlowConfig, flow_pose, surface_points
from cari4d.object.selection import SelectionConfig, select_object_track
from cari4d.perception.factory import make_pose_generator
from cari4d.perception.object_mesh import ObjectMesh
from cari4d.perception.object_pose import rotvec_to_matrix


def _speckled(mesh, seed=0, wavelength=0.03, grey=False) -> ObjectMesh:
    """``mesh`` subdivided until its vertices are dense, coloured by random plane waves of
    ``wavelength`` metres: a texture the camera resolves (blotches of several pixels); ``grey``:
    in brightness only, which the generator's colour (chromaticity) term cannot see."""
    while len(mesh.vertices) < 6000:
        mesh = mesh.subdivide()
    rng = np.random.default_rng(seed)
    v = np.asarray(mesh.vertices)
    waves = rng.normal(size=(3, 4, 3))
    waves *= 2 * np.pi / wavelength / np.linalg.norm(waves, axis=-1, keepdims=True)
    phase = np.einsum("vd,cwd->vcw", v, waves) + rng.uniform(0, 2 * np.pi, (3, 4))
    colours = 128 + 30 * np.sin(phase).sum(-1)
    if grey:
        colours[:] = colours.mean(1, keepdims=True)
    return ObjectMesh(v, np.asarray(mesh.faces), np.clip(colours, 0, 255).astype(np.uint8))


def _pose(rotvec, t) -> np.ndarray:
    P = np.eye(4)
    P[:3, :3] = rotvec_to_matrix(np.asarray(rotvec, np.float64))
    P[:3, 3] = t
    return P


def _image(cam, mesh, pose):
    out = render_object_poses(cam, mesh.vertices, mesh.faces, pose[None], vertex_colors=mesh.vertex_colors)
    return out.rgb[0], out.instance[0] >= 0, np.where(out.instance[0] >= 0, out.depth[0], 0.0).astype(np.float32)


def _angle(a, b) -> float:
    return float(np.degrees(geodesic_angle(a[:3, :3][None], b[:3, :3][None]))[0])


@pytest.fixture(scope="module")
def box():
    import trimesh

    return Camera.from_fov(320, 240, 60), _speckled(trimesh.creation.box((0.2, 0.15, 0.1)))


@pytest.mark.parametrize("axis", [(0, 1, 0), (1, 0, 0), (0.3, 0.4, 0.87)])
def test_a_textured_turn_is_recovered_from_the_feature_tracks(box, axis):
    cam, mesh = box
    before = _pose([0.35, 0.2, 0.1], [0.02, 0.01, 0.8])
    step = np.eye(4)
    step[:3, :3] = rotvec_to_matrix(np.radians(6.0) * np.asarray(axis) / np.linalg.norm(axis))
    after = before @ step  # 6 degrees about an object axis
    after[:3, 3] += [0.01, -0.005, 0.01]
    rgb0, mask0, _ = _image(cam, mesh, before)
    rgb1, _, _ = _image(cam, mesh, after)
    pred = flow_pose(cam, mesh, before, rgb0, rgb1, mask0)
    assert pred is not None
    assert _angle(pred, after) < 1.5 and np.linalg.norm(pred[:3, 3] - after[:3, 3]) < 0.004
    assert _angle(before, after) > 5.9  # the prediction is not the previous pose


def test_surface_points_are_the_object_points_seen_at_the_pixels(box):
    cam, mesh = box
    pose = _pose([0.35, 0.2, 0.1], [0.02, 0.01, 0.8])
    _, mask, depth = _image(cam, mesh, pose)
    ys, xs = np.nonzero(mask)
    uv = np.stack([xs, ys], -1)[::97].astype(np.float64)
    pts = surface_points(cam, pose, uv, depth)
    cam_pts = pts @ pose[:3, :3].T + pose[:3, 3]
    np.testing.assert_allclose(cam.project(cam_pts), uv, atol=1e-3)
    half = np.array([0.1, 0.075, 0.05])
    assert np.all(np.abs(pts) <= half + 1e-4)  # on the box
    assert np.all(np.min(half - np.abs(pts), axis=1) < 1e-3)  # on its surface


def test_a_plain_object_gives_no_prediction(box):
    cam, mesh = box
    plain = replace(mesh, vertex_colors=np.full_like(mesh.vertex_colors, 150))
    before, after = _pose([0.35, 0.2, 0.1], [0.02, 0.01, 0.8]), _pose([0.35, 0.3, 0.1], [0.02, 0.01, 0.8])
    rgb0, mask0, _ = _image(cam, plain, before)
    rgb1, _, _ = _image(cam, plain, after)
    assert flow_pose(cam, plain, before, rgb0, rgb1, mask0) is None
    assert flow_pose(cam, mesh, before, *_image(cam, mesh, before)[:1], _image(cam, mesh, after)[0],
                     np.zeros_like(mask0)) is None  # nothing of it observed: no texture to follow


def test_the_selection_follows_a_spin_that_silhouette_and_depth_cannot_see():
    """A textured cylinder spins 90 degrees about its own axis in 15 frames (RGB-D): every frame's
    silhouette and depth are the same, so the tracker without the flow stays where it started."""
    import trimesh

    cam = Camera.from_fov(160, 120, 60)
    mesh = _speckled(trimesh.creation.cylinder(radius=0.06, height=0.2, sections=48), seed=1, grey=True)
    tilt = rotvec_to_matrix(np.array([1.1, 0.0, 0.3]))
    T = 16
    gt = np.stack([_pose(np.zeros(3), [0.0, 0.0, 0.6]) for _ in range(T)])
    for t in range(T):
        gt[t, :3, :3] = tilt @ rotvec_to_matrix(np.array([0.0, 0.0, np.radians(6.0 * t)]))
    frames = []
    for t in range(T):
        rgb, mask, depth = _image(cam, mesh, gt[t])
        frames.append(Frame(t, rgb, depth, mask, None))
    gen = make_pose_generator("builtin")
    errors = {}
    for flow in (True, False):
        cfg = SelectionConfig(flow=FlowConfig(enabled=flow), register_interval=0)
        res = select_object_track(frames, cam, mesh, gen, cfg, start_pose=gt[0])
        errors[flow] = [_angle(res.poses[t], gt[t]) for t in range(T)]
        if flow:
            assert set(res.source[1:]) == {"flow"}, res.source
    assert max(errors[True]) < 6.0 and np.mean(errors[True]) < 2.0, errors[True]
    assert errors[False][-1] > 60.0, errors[False]  # the plain tracker lost the spin


def test_the_windowed_correlation_ignores_the_shading_of_each_face_and_sees_a_shift():
    from cari4d.object.flow import local_ncc

    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (64, 96)), (0, 0), 1.5)
    # three "faces" lit differently: gain and offset per face, as a directional light shades a box
    shade = np.ones_like(texture)
    offset = np.zeros_like(texture)
    shade[:, 32:64], offset[:, 32:64] = 0.45, 30.0
    shade[:, 64:], offset[:, 64:] = 0.8, -10.0
    image = texture * shade + offset
    weight = np.ones_like(texture)
    # 1 inside each face; only the windows across the two edges fall short of it
    same = local_ncc(texture, image, weight, 11, 2.0)
    assert same > 0.9
    glob = np.corrcoef(texture.ravel(), image.ravel())[0, 1]
    assert glob < 0.8  # one correlation over the whole object is dragged down by the shading
    shifted = local_ncc(np.roll(texture, 3, axis=1), image, weight, 11, 2.0)
    assert shifted < same - 0.3
    # a plain surface, or too little of it weighted, gives no judgement
    assert local_ncc(np.full_like(texture, 90.0), image, weight, 11, 2.0) == -1.0
    assert local_ncc(texture, image, np.zeros_like(weight), 11, 2.0) == -1.0
