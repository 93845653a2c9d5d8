"""The silhouette backend: a closed normalised mesh inflated from one mask, round sections."""

import numpy as np
import pytest

from cari4d.core.errors import InputError
from cari4d.core.types import Camera, Frame
from cari4d.geometry.render import render_object_poses
from cari4d.perception.silhouette_shape import mesh_from_silhouette


def _silhouette(cam, mesh, z=1.0):
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, z]
    out = render_object_poses(cam, np.asarray(mesh.vertices), np.asarray(mesh.faces), pose[None])
    mask = out.instance[0] >= 0
    rgb = np.zeros((*mask.shape, 3), np.uint8)
    rgb[mask] = [200, 40, 40]
    return Frame(0, rgb, None, mask, None)


def _normalised(mesh):
    v = np.asarray(mesh.vertices, np.float64)
    v = v - (v.max(0) + v.min(0)) / 2
    return v / np.abs(v).max()


def test_sphere_comes_out_a_sphere():
    import trimesh

    cam = Camera.from_fov(160, 160, 40)
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    mesh = mesh_from_silhouette(_silhouette(cam, sphere), cam)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert mesh.normalized and np.isclose(mesh.half_extent, 1.0)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    # unit sphere: volume 4.19; the grid's rim and the perspective cost a few per cent
    assert tm.volume == pytest.approx(4 / 3 * np.pi, rel=0.12)
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert np.percentile(np.abs(r - 1.0), 90) < 0.12
    assert mesh.vertex_colors is not None and tuple(mesh.vertex_colors[0]) == (200, 40, 40)


def test_cylinder_seen_side_on_keeps_its_proportions():
    """A 2:1 bar seen side-on: round cross-section as deep as it is wide, length twice that."""
    import trimesh

    cam = Camera.from_fov(200, 120, 40)
    cyl = trimesh.creation.cylinder(radius=0.05, height=0.2, sections=48)
    cyl.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))  # axis along x
    mesh = mesh_from_silhouette(_silhouette(cam, cyl, z=0.9), cam)
    ext = np.ptp(mesh.vertices, axis=0)
    assert ext[0] == pytest.approx(2.0, abs=1e-9)  # the long axis, normalised
    assert ext[1] == pytest.approx(1.0, rel=0.1)
    assert ext[2] == pytest.approx(1.0, rel=0.15)  # depth from the round prior
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    # the normalised cylinder's volume: pi * 0.5^2 * 2 = 1.57
    assert tm.is_watertight and tm.volume == pytest.approx(np.pi * 0.25 * 2, rel=0.15)


def test_too_small_or_missing_mask_is_one_sentence():
    cam = Camera.from_fov(64, 48, 60)
    rgb = np.zeros((48, 64, 3), np.uint8)
    with pytest.raises(InputError, match="--object-box"):
        mesh_from_silhouette(Frame(0, rgb, None, None, None), cam)
    tiny = np.zeros((48, 64), bool)
    tiny[10:13, 10:13] = True
    with pytest.raises(InputError, match="fewer than 16 pixels"):
        mesh_from_silhouette(Frame(0, rgb, None, tiny, None), cam)
