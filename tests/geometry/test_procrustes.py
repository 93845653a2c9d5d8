import numpy as np
import pytest

from cari4d.geometry.procrustes import apply_similarity, similarity_matrix, similarity_procrustes
from cari4d.geometry.rotations import random_rotation


def test_recovers_known_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    R_true = random_rotation(rng, 1)[0]
    s_true, t_true = 1.7, np.array([0.3, -2.0, 5.0])
    dst = apply_similarity(src, s_true, R_true, t_true)
    s, R, t = similarity_procrustes(src, dst)
    assert abs(s - s_true) < 1e-5
    np.testing.assert_allclose(R, R_true, atol=1e-5)
    np.testing.assert_allclose(t, t_true, atol=1e-5)
    np.testing.assert_allclose(similarity_matrix(s, R, t)[:3] @ np.r_[src[0], 1.0], dst[0], atol=1e-5)


def test_rigid_without_scale_and_with_weights():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(30, 3))
    R_true = random_rotation(rng, 1)[0]
    dst = src @ R_true.T + [1.0, 2.0, 3.0]
    s, R, t = similarity_procrustes(src, 2.0 * dst, with_scale=False)
    assert s == 1.0 and abs(np.linalg.det(R) - 1.0) < 1e-12
    # Outliers with zero weight do not change the answer.
    bad = dst.copy()
    bad[:5] += 10.0
    w = np.ones(30)
    w[:5] = 0.0
    s, R, t = similarity_procrustes(src, bad, with_scale=False, weights=w)
    np.testing.assert_allclose(R, R_true, atol=1e-6)
    np.testing.assert_allclose(t, [1.0, 2.0, 3.0], atol=1e-6)


def test_reflection_is_not_returned():
    src = np.random.default_rng(2).normal(size=(20, 3))
    dst = src * [-1.0, 1.0, 1.0]  # a mirror image: the best proper rotation is not the identity
    _, R, _ = similarity_procrustes(src, dst)
    assert abs(np.linalg.det(R) - 1.0) < 1e-9


def test_torch_gradients_flow():
    import torch

    src = torch.randn(10, 3, dtype=torch.float64, requires_grad=True)
    s, R, t = similarity_procrustes(src, src.detach() * 2.0 + 1.0)
    assert abs(float(s.detach()) - 2.0) < 1e-9
    (s + R.sum() + t.sum()).backward()
    assert torch.isfinite(src.grad).all()


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        similarity_procrustes(np.zeros((4, 3)), np.zeros((5, 3)))
