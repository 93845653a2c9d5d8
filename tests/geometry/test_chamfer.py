import numpy as np
import pytest

from cari4d.geometry.chamfer import chamfer, nearest_distances


def _grid(n, step):
    g = np.arange(n) * step
    return np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)


def test_offset_grids_hand_computed():
    # a: 10x10 grid of 1 cm spacing in z = 0. b: the same grid shifted by (0.5, 0.5) cm in x, y and
    # 1 cm in z, with one extra column. Interior a-points have 4 nearest b at distance
    # sqrt(0.5^2 + 0.5^2 + 1^2) cm; the same holds for every a-point since b covers a's cells.
    a2 = _grid(10, 0.01)
    a = np.c_[a2, np.zeros(len(a2))]
    b2 = _grid(11, 0.01) - 0.005  # 11x11 grid offset by half a cell: surrounds every a-point
    b = np.c_[b2, np.full(len(b2), 0.01)]
    d = np.sqrt(0.005**2 + 0.005**2 + 0.01**2)
    ab, ba = chamfer(a, b)
    assert ab == pytest.approx(d, abs=1e-12)
    # Every b-point's nearest a-point is also a diagonal neighbour at the same distance.
    assert ba == pytest.approx(d, abs=1e-12)


def test_asymmetric_case():
    a = np.array([[0.0, 0.0, 0.0]])
    b = np.array([[1.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    ab, ba = chamfer(a, b)
    assert ab == pytest.approx(1.0) and ba == pytest.approx(2.0)
    np.testing.assert_allclose(nearest_distances(b, a), [1.0, 3.0])


def test_large_sets_run_without_quadratic_memory():
    rng = np.random.default_rng(0)
    a = rng.random((100_000, 3))  # N*M floats would be 80 GB here
    ab, ba = chamfer(a, a + [1e-3, 0.0, 0.0])
    assert ab <= 1e-3 + 1e-12 and ba <= 1e-3 + 1e-12


def test_empty_raises():
    with pytest.raises(ValueError):
        chamfer(np.zeros((0, 3)), np.zeros((3, 3)))
