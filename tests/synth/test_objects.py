"""Procedural objects: metric sizes, closed meshes, declared symmetry, grasp annotations."""

import re

import numpy as np
import pytest

from cari4d.synth import sdf
from cari4d.synth.objects import FAMILIES, make_object

SYM = re.compile(r"^(none|discrete:\d+:[xyz]|continuous:[xyz])$")


@pytest.mark.parametrize("family", FAMILIES)
def test_family_is_metric_closed_and_annotated(family):
    from cari4d.geometry.mesh_query import closest_points

    obj = make_object(family, seed=2)
    ext = obj.extents
    assert 0.05 <= ext.max() <= 1.2, ext
    assert SYM.match(obj.symmetry), obj.symmetry
    m = obj.trimesh()
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    # Object frame: bounding-box centre at the origin.
    np.testing.assert_allclose(obj.vertices.min(0) + obj.vertices.max(0), 0.0, atol=1e-9)
    assert obj.vertex_colors.shape == (len(obj.vertices), 3) and obj.vertex_colors.dtype == np.uint8
    # Grasp targets lie on the surface (rays / handle definitions), normals are unit vectors.
    pts = np.vstack([obj.two_hand, obj.one_hand[None]])
    _, _, d = closest_points(pts, obj.vertices, obj.faces)
    assert d.max() < 0.012, d
    np.testing.assert_allclose(np.linalg.norm(np.vstack([obj.normals_two, obj.normal_one[None]]), axis=1), 1.0, atol=1e-6)


def test_objects_are_deterministic_per_seed():
    a, b, c = make_object("crate", 5), make_object("crate", 5), make_object("crate", 6)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.vertex_colors, b.vertex_colors)
    assert a.vertices.shape != c.vertices.shape or not np.allclose(a.vertices, c.vertices)


def test_symmetry_declarations_match_geometry():
    # A bottle is a surface of revolution: rotating it about z leaves the surface in place.
    from cari4d.geometry.mesh_query import closest_points

    obj = make_object("bottle", 1)
    assert obj.symmetry == "continuous:z"
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    _, _, d = closest_points(obj.vertices @ R.T, obj.vertices, obj.faces)
    assert d.max() < 2e-3 * obj.extents.max() + 1e-3
    box = make_object("box", 0)
    assert box.symmetry.startswith("discrete:")
    Rz = np.diag([-1.0, -1.0, 1.0])  # 180 deg about z maps a box onto itself
    _, _, d = closest_points(box.vertices @ Rz.T, box.vertices, box.faces)
    assert d.max() < 1e-6


def test_surface_nets_sphere_volume_and_box_size():
    import trimesh

    v, f = sdf.surface_nets(sdf.sphere([0, 0, 0], 0.1), [-0.1] * 3, [0.1] * 3, 0.006)
    m = trimesh.Trimesh(v, f, process=False)
    assert m.is_watertight
    assert abs(m.volume - 4 / 3 * np.pi * 0.1 ** 3) / (4 / 3 * np.pi * 0.1 ** 3) < 0.02
    assert np.abs(np.linalg.norm(v, axis=1) - 0.1).max() < 0.006 * 0.2
    v, f = sdf.surface_nets(sdf.box([0, 0, 0], [0.2, 0.1, 0.05]), [-0.2, -0.1, -0.05], [0.2, 0.1, 0.05], 0.005)
    # Face centres of a box are reproduced to within a fraction of a cell.
    np.testing.assert_allclose(v.max(0), [0.2, 0.1, 0.05], atol=0.005 * 0.3)
