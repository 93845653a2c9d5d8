import numpy as np
import pytest

from cari4d.geometry.mesh_query import (
    MeshIndex, closest_points, closest_points_torch, signed_distance, signed_distance_torch,
)


def _box(half=(1.0, 0.5, 0.25)):
    import trimesh

    m = trimesh.creation.box(extents=2 * np.asarray(half))
    return np.asarray(m.vertices), np.asarray(m.faces)


def _box_sdf(p, half):
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


# Hand-computed points: inside (centre, near faces), outside (face, edge, corner regions).
POINTS = np.array([
    [0.0, 0.0, 0.0],     # centre: nearest face z at 0.25 -> -0.25
    [0.9, 0.0, 0.0],     # 0.1 from the x face -> -0.1
    [0.0, 0.45, 0.1],    # 0.05 from the y face -> -0.05
    [1.5, 0.0, 0.0],     # outside the x face by 0.5
    [1.3, 0.9, 0.0],     # edge region: sqrt(0.3^2 + 0.4^2) = 0.5
    [2.0, 1.5, 1.25],    # corner region: sqrt(1 + 1 + 1) = sqrt(3)
])
EXPECTED = np.array([-0.25, -0.1, -0.05, 0.5, 0.5, np.sqrt(3.0)])


@pytest.mark.parametrize("sign", ["normal", "winding"])
def test_box_sdf_hand_computed(sign):
    v, f = _box()
    np.testing.assert_allclose(_box_sdf(POINTS, np.array([1.0, 0.5, 0.25])), EXPECTED, atol=1e-12)
    np.testing.assert_allclose(signed_distance(POINTS, v, f, sign=sign), EXPECTED, atol=1e-5)


def test_random_points_match_analytic_box_sdf():
    v, f = _box()
    p = np.random.default_rng(0).uniform(-2, 2, size=(2000, 3))
    np.testing.assert_allclose(signed_distance(p, v, f), _box_sdf(p, np.array([1.0, 0.5, 0.25])), atol=1e-5)


def test_closest_points_on_surface():
    v, f = _box()
    c, fi, d = closest_points(POINTS[3:], v, f)
    np.testing.assert_allclose(c, [[1.0, 0.0, 0.0], [1.0, 0.5, 0.0], [1.0, 0.5, 0.25]], atol=1e-6)
    np.testing.assert_allclose(d, EXPECTED[3:], atol=1e-5)
    assert fi.shape == (3,) and (fi >= 0).all() and (fi < len(f)).all()


def test_torch_gradients_to_points_and_vertices():
    import torch

    v, f = _box()
    p = torch.tensor(POINTS[[1, 3]], requires_grad=True)  # inside near +x face, outside +x face
    vt = torch.tensor(v, requires_grad=True)
    d = signed_distance_torch(p, vt, f)
    np.testing.assert_allclose(d.detach().numpy(), [-0.1, 0.5], atol=1e-5)
    d.sum().backward()
    # The SDF gradient is the outward normal of the nearest face, +x for both points.
    np.testing.assert_allclose(p.grad.numpy(), [[1, 0, 0], [1, 0, 0]], atol=1e-5)
    # Moving the +x face outwards by delta lowers both distances by delta: the x-gradients of the
    # vertices sum to -1 per point, and only vertices of the +x face (x = +1) receive gradient.
    g = vt.grad.numpy()
    assert g[:, 0].sum() == pytest.approx(-2.0, abs=1e-5)
    assert np.abs(g[v[:, 0] < 0]).max() < 1e-9


def test_batched_frames_refit_matches_per_frame():
    import torch

    v, f = _box()
    shifts = np.array([[0, 0, 0], [0.5, 0, 0], [0, 0, 3.0]])
    verts = torch.tensor(v[None] + shifts[:, None])  # (3, V, 3)
    pts = torch.tensor(np.broadcast_to(POINTS, (3,) + POINTS.shape).copy())
    d = signed_distance_torch(pts, verts, f).numpy()
    for b in range(3):
        np.testing.assert_allclose(d[b], signed_distance(POINTS, v + shifts[b], f), atol=1e-5)
    c, dist = closest_points_torch(pts, verts, f)
    np.testing.assert_allclose(dist.numpy(), np.abs(d), atol=1e-5)
    # A reused index (built on other vertices) gives the same answers.
    index = MeshIndex(v * 3.0, f)
    for _ in range(2):
        np.testing.assert_allclose(signed_distance_torch(pts, verts, f, index=index).numpy(), d, atol=1e-6)


def test_on_surface_points_have_finite_gradients():
    import torch

    v, f = _box()
    p = torch.tensor([[1.0, 0.1, 0.1]], requires_grad=True)
    signed_distance_torch(p, torch.tensor(v), f).sum().backward()
    assert torch.isfinite(p.grad).all()


def test_mesh_index_rejects_unknown_sign():
    v, f = _box()
    with pytest.raises(ValueError):
        MeshIndex(v, f, sign="parity")
