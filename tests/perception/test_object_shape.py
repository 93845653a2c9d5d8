"""Object shape backends: template loading / normalised detection and the rgbd watertight mesh."""

import numpy as np
import pytest

from cari4d.core.errors import InputError
from cari4d.geometry.render import render_object_poses
from cari4d.perception.object_shape import ObjectShapeConfig, build_object_mesh, load_template
from cari4d.core.types import Camera, Frame


@pytest.mark.parametrize("ext", ["obj", "ply", "glb"])
def test_template_formats_and_normalised_detection(tmp_path, ext):
    import trimesh

    box = trimesh.creation.box((2.0, 1.0, 0.5))
    box.visual.vertex_colors = np.tile([200, 30, 30, 255], (len(box.vertices), 1)).astype(np.uint8)
    path = tmp_path / f"m.{ext}"
    box.export(path)
    mesh = build_object_mesh(None, None, template=path)
    assert mesh.normalized  # longest axis spans [-1, 1]
    assert np.isclose(mesh.half_extent, 1.0, atol=1e-6)
    assert mesh.vertex_colors is not None and tuple(mesh.vertex_colors[0]) == (200, 30, 30)
    # The user may declare such a mesh metric (a 2 m object), and a metric 0.8 m box is metric.
    assert not build_object_mesh(None, None, template=path, cfg=ObjectShapeConfig(metric=True)).normalized
    assert not build_object_mesh(None, None, template=trimesh.creation.box((1.6, 1.0, 0.5))).normalized


def test_metric_template_and_errors(tmp_path):
    import trimesh

    big = trimesh.creation.box((2.4, 1.0, 1.0))  # half-extent 1.2 > 1: metric
    mesh = build_object_mesh(None, None, template=big)
    assert not mesh.normalized
    assert np.isclose(mesh.scaled(0.5).half_extent, 0.6) and not mesh.scaled(0.5).normalized
    with pytest.raises(InputError, match="does not exist"):
        load_template(tmp_path / "missing.obj")
    (tmp_path / "bad.ply").write_text("not a mesh")
    with pytest.raises(InputError):
        load_template(tmp_path / "bad.ply")


def test_rgbd_backend_builds_watertight_coloured_mesh():
    """A sphere seen in depth: the mirrored back closes it; volume and colour are close to the truth."""
    import trimesh

    cam = Camera.from_fov(120, 90, 60)
    r, c = 0.1, np.array([0.0, 0.0, 0.8])
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=r)
    pose = np.eye(4)
    pose[:3, 3] = c
    out = render_object_poses(cam, np.asarray(sphere.vertices), np.asarray(sphere.faces), pose[None],
                              vertex_colors=np.tile([30, 160, 220], (len(sphere.vertices), 1)).astype(np.uint8))
    mask = out.instance[0] >= 0
    rgb = np.full((90, 120, 3), 20, np.uint8)
    rgb[mask] = [30, 160, 220]
    f0 = Frame(0, rgb, out.depth[0], mask, None)
    mesh = build_object_mesh(f0, cam, cfg=ObjectShapeConfig(backend="rgbd"))
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    true_vol = 4 / 3 * np.pi * r**3
    assert 0.6 * true_vol < tm.volume < 1.3 * true_vol  # silhouette erosion + grid make it a bit smaller
    # Frame-0 pose places the mesh where the sphere is (bbox centre within 1.5 cm of the centre).
    assert np.linalg.norm(mesh.frame0_pose[:3, 3] - c) < 0.015
    assert not mesh.normalized
    assert np.abs(mesh.vertex_colors.astype(int) - [30, 160, 220]).max() < 5
    # Re-rendered at the frame-0 pose the silhouette matches the observed mask.
    back = render_object_poses(cam, mesh.vertices, mesh.faces, mesh.frame0_pose[None]).instance[0] >= 0
    assert (back & mask).sum() / (back | mask).sum() > 0.85


def test_rgbd_box_seen_face_on_keeps_thickness():
    """A flat front face: the mirror about the silhouette gives no depth, the thickness prior does."""
    import trimesh

    cam = Camera.from_fov(100, 80, 60)
    box = trimesh.creation.box((0.3, 0.2, 0.1))
    pose = np.eye(4)
    pose[:3, 3] = [0, 0, 1.0]
    out = render_object_poses(cam, np.asarray(box.vertices), np.asarray(box.faces), pose[None])
    mask = out.instance[0] >= 0
    f0 = Frame(0, np.zeros((80, 100, 3), np.uint8), out.depth[0], mask, None)
    mesh = build_object_mesh(f0, cam, cfg=ObjectShapeConfig(backend="rgbd"))
    depth_extent = np.ptp(mesh.vertices[:, 2])
    lateral = np.ptp(mesh.vertices[:, :2], axis=0)
    assert np.isclose(depth_extent, 1.0 * lateral.min(), rtol=0.1)
    assert np.allclose(lateral, [0.3, 0.2], atol=0.03)


def test_rgbd_needs_depth():
    f0 = Frame(0, np.zeros((8, 8, 3), np.uint8), None, np.ones((8, 8), bool))
    with pytest.raises(InputError, match="depth"):
        build_object_mesh(f0, Camera.from_fov(8, 8), cfg=ObjectShapeConfig(backend="rgbd"))
