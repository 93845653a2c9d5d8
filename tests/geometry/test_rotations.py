import math

import numpy as np
import pytest

from cari4d.geometry.rotations import (
    geodesic_angle, look_at_rotations, random_rotation, sphere_directions, view_rotations,
)


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_geodesic_angle_known_values():
    R = random_rotation(0, 5)
    angles = np.array([0.0, 0.1, 1.0, 2.5, math.pi - 1e-3])
    R2 = R @ np.stack([_rz(a) for a in angles])
    np.testing.assert_allclose(geodesic_angle(R, R2), angles, atol=1e-7)
    assert geodesic_angle(np.eye(3), np.eye(3)).shape == ()


def test_geodesic_angle_torch_is_differentiable():
    import torch

    R1 = torch.tensor(random_rotation(1, 2), requires_grad=True)
    ang = geodesic_angle(R1, torch.tensor(random_rotation(2, 2)))
    ang.sum().backward()
    assert ang.shape == (2,) and torch.isfinite(R1.grad).all()


def test_random_rotation_is_proper_and_deterministic():
    R = random_rotation(np.random.default_rng(3), 200)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_array_equal(R, random_rotation(np.random.default_rng(3), 200))
    # Haar: E[trace R] = 0 (trace std is 1 here, so the mean of 200 is within ~0.25 of 0).
    assert abs(np.trace(R, axis1=1, axis2=2).mean()) < 0.3


@pytest.mark.parametrize("n", [42, 40, 100])
def test_sphere_directions_unit_and_spread(n):
    d = sphere_directions(n)
    assert d.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(d.mean(0), 0.0, atol=0.05)
    cos = d @ d.T - 2 * np.eye(n)
    # Nearest neighbour at most ~35 deg away for >= 40 evenly spread points.
    assert np.degrees(np.arccos(cos.max(1))).max() < 40


def test_view_rotations_look_at_origin_with_inplane_spins():
    R = view_rotations(42, 6)
    assert R.shape == (252, 3, 3)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    d = sphere_directions(42)
    # Camera centre c = d (object frame, unit distance); the object origin lies on the optical axis
    # in front of the camera: camera-frame origin = R (0 - c) = (0, 0, 1).
    for k in (0, 6 * 17 + 3, 251):
        origin_cam = R[k] @ (-d[k // 6])
        np.testing.assert_allclose(origin_cam, [0.0, 0.0, 1.0], atol=1e-12)
    # Consecutive spins of one view differ by 60 degrees about the optical axis.
    np.testing.assert_allclose(geodesic_angle(R[0], R[1]), math.radians(60), atol=1e-9)
    np.testing.assert_allclose(R[1] @ R[0].T, _rz(math.radians(60)), atol=1e-12)


def test_look_at_handles_poles():
    R = look_at_rotations(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]))
    np.testing.assert_allclose(R[:, 2], [[0, 0, -1], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
