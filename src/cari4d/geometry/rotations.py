"""Rotation helpers on top of roma: geodesic angles, view-sphere rotations, random rotations.

numpy in, numpy out (float64); torch tensors are accepted where noted and keep their autograd graph.
"""

from __future__ import annotations

import math

import numpy as np


def _torch():
    import torch

    return torch


def geodesic_angle(R1, R2):
    """(..., 3, 3), (..., 3, 3) -> (...) geodesic angle in radians, in [0, pi].

    numpy arrays give a numpy array (float64); torch tensors give a differentiable tensor.
    """
    import roma

    torch = _torch()
    if isinstance(R1, torch.Tensor) or isinstance(R2, torch.Tensor):
        R1, R2 = torch.as_tensor(R1), torch.as_tensor(R2)
        R1, R2 = torch.broadcast_tensors(R1, R2.to(R1))
        return roma.rotmat_geodesic_distance(R1, R2)
    a, b = np.broadcast_arrays(np.asarray(R1, np.float64), np.asarray(R2, np.float64))
    return roma.rotmat_geodesic_distance(torch.from_numpy(np.ascontiguousarray(a)),
                                         torch.from_numpy(np.ascontiguousarray(b))).numpy()


def sphere_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere, deterministic.

    Uses the icosphere vertices when n is one of their counts (12, 42, 162, 642, ...), else a
    Fibonacci lattice (FoundationPose samples views from an icosphere; the lattice covers any n).
    """
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    sub, count = 0, 12
    while count < n:
        sub, count = sub + 1, 10 * 4 ** (sub + 1) + 2
    if count == n:
        import trimesh

        return np.asarray(trimesh.creation.icosphere(subdivisions=sub).vertices, np.float64)
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def look_at_rotations(directions: np.ndarray) -> np.ndarray:
    """(N, 3) unit directions from the object centre to the camera -> (N, 3, 3) object->camera rotations.

    The camera's optical axis (+z, OpenCV) points from the camera towards the object centre,
    i.e. along -direction; the camera's x axis is kept horizontal in the object frame's x-y plane
    where possible (y axis of the object as the fallback reference when looking along z).
    """
    d = np.asarray(directions, np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    z_cam = -d
    ref = np.broadcast_to(np.array([0.0, 0.0, 1.0]), d.shape).copy()
    near_pole = np.abs(z_cam[:, 2]) > 0.999
    ref[near_pole] = [0.0, 1.0, 0.0]
    x_cam = np.cross(ref, z_cam)
    x_cam /= np.linalg.norm(x_cam, axis=-1, keepdims=True)
    y_cam = np.cross(z_cam, x_cam)
    # Rows are the camera axes expressed in the object frame: R @ p_obj gives camera coordinates.
    return np.stack([x_cam, y_cam, z_cam], axis=1)


def inplane_rotations(n_inplane: int) -> np.ndarray:
    """(n_inplane, 3, 3) rotations about the camera's optical axis (z) by 2*pi*k/n_inplane."""
    import roma

    torch = _torch()
    ang = torch.arange(n_inplane, dtype=torch.float64) * (2.0 * math.pi / n_inplane)
    rotvec = torch.zeros(n_inplane, 3, dtype=torch.float64)
    rotvec[:, 2] = ang
    return roma.rotvec_to_rotmat(rotvec).numpy()


def view_rotations(n_views: int, n_inplane: int = 6) -> np.ndarray:
    """(n_views * n_inplane, 3, 3) object->camera rotations: the camera looks at the object centre
    from ``n_views`` directions of :func:`sphere_directions`, each with ``n_inplane`` spins about its
    optical axis (60 degree steps for 6). View-major order: index = view * n_inplane + spin.
    """
    base = look_at_rotations(sphere_directions(n_views))
    spins = inplane_rotations(n_inplane)
    return np.einsum("kij,vjl->vkil", spins, base).reshape(-1, 3, 3)


def random_rotation(rng: np.random.Generator | int | None, n: int) -> np.ndarray:
    """(n, 3, 3) rotations drawn uniformly (Haar measure) from ``rng`` (a Generator or a seed)."""
    import roma

    rng = np.random.default_rng(rng)
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return roma.unitquat_to_rotmat(_torch().from_numpy(q)).numpy()


def turn_about(R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(..., 4, 4) rigid transforms turning by ``R`` (..., 3, 3) about the point ``centre`` (..., 3):
    ``turn_about(R, c) @ pose`` turns a posed object about the camera-frame point ``c``, and
    ``pose @ turn_about(R, c)`` about its own point ``c``."""
    R = np.asarray(R, np.float64)
    centre = np.asarray(centre, np.float64)
    out = np.zeros(np.broadcast_shapes(R.shape[:-2], centre.shape[:-1]) + (4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = centre - (R @ centre[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out

