import numpy as np
import pytest

from cari4d.geometry.sampling import face_areas, points_from_barycentric, sample_surface


def _two_triangles():
    # Triangle 0 has area 0.5, triangle 1 (far away) area 4.5: 1/10 of the samples land on 0.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [10, 0, 0], [13, 0, 0], [10, 3, 0]], float)
    return v, np.array([[0, 1, 2], [3, 4, 5]])


def test_area_weighting_and_on_surface():
    v, f = _two_triangles()
    np.testing.assert_allclose(face_areas(v, f), [0.5, 4.5])
    p, fi, bary = sample_surface(v, f, 20000, seed=0)
    assert p.shape == (20000, 3) and fi.shape == (20000,) and bary.shape == (20000, 3)
    assert abs((fi == 0).mean() - 0.1) < 0.01  # binomial std 0.002
    assert (bary >= 0).all() and np.allclose(bary.sum(1), 1.0)
    on0 = p[fi == 0]
    assert (on0[:, :2].sum(1) <= 1 + 1e-12).all() and (on0 >= -1e-12).all()
    # Uniform within the triangle: the centroid of the samples is the triangle's centroid.
    np.testing.assert_allclose(p[fi == 1].mean(0), [11.0, 1.0, 0.0], atol=0.03)


def test_deterministic_per_seed():
    v, f = _two_triangles()
    a = sample_surface(v, f, 100, seed=5)
    b = sample_surface(v, f, 100, seed=5)
    c = sample_surface(v, f, 100, seed=6)
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])


def test_reposed_batched_numpy_and_torch():
    import torch

    v, f = _two_triangles()
    _, fi, bary = sample_surface(v, f, 50, seed=1)
    shifted = np.stack([v, v + [0.0, 0.0, 2.0]])  # (2, V, 3)
    p = points_from_barycentric(shifted, f, fi, bary)
    assert p.shape == (2, 50, 3)
    np.testing.assert_allclose(p[1] - p[0], np.broadcast_to([0.0, 0.0, 2.0], (50, 3)), atol=1e-12)
    vt = torch.tensor(shifted, requires_grad=True)
    pt = points_from_barycentric(vt, f, fi, bary)
    np.testing.assert_allclose(pt.detach().numpy(), p, atol=1e-12)
    pt[..., 2].sum().backward()
    # d(sum of z)/d(vertex z) = total barycentric weight the vertex receives.
    expect = np.zeros(6)
    np.add.at(expect, f[fi].ravel(), bary.ravel())
    np.testing.assert_allclose(vt.grad[0, :, 2].numpy(), expect, atol=1e-12)


def test_zero_area_raises():
    with pytest.raises(ValueError):
        sample_surface(np.zeros((3, 3)), np.array([[0, 1, 2]]), 10)
