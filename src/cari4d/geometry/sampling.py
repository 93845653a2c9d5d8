"""Area-weighted surface sampling with barycentric coordinates, re-placeable on re-posed meshes."""

from __future__ import annotations

import numpy as np


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3), (F, 3) -> (F,) triangle areas."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0):
    """Sample ``n`` points uniformly by area on a triangle mesh, deterministically for a seed.

    vertices (V, 3), faces (F, 3) -> ``(points (n, 3) float64, face_idx (n,) int64, bary (n, 3) float64)``
    with ``points = sum_k bary[:, k] * vertices[faces[face_idx, k]]``.
    """
    faces = np.asarray(faces)
    areas = face_areas(vertices, faces)
    total = areas.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError("cannot sample a mesh with zero surface area")
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(areas)
    face_idx = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right").clip(0, len(faces) - 1)
    # Uniform on a triangle: sqrt trick (Osada et al. 2002).
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], -1)
    return points_from_barycentric(np.asarray(vertices, np.float64), faces, face_idx, bary), face_idx, bary


def points_from_barycentric(vertices, faces, face_idx, bary):
    """Place barycentric samples on a (possibly re-posed, batched) mesh.

    vertices (..., V, 3) numpy or torch; faces (F, 3); face_idx (n,); bary (n, 3) -> (..., n, 3).
    With torch vertices the result is differentiable with respect to them.
    """
    if isinstance(vertices, np.ndarray):
        corner = np.asarray(faces)[np.asarray(face_idx)]  # (n, 3)
        tri = vertices[..., corner, :]  # (..., n, 3, 3)
        return np.einsum("...nkc,nk->...nc", tri, np.asarray(bary, vertices.dtype))
    import torch

    def as_t(x, dtype):
        x = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
        return x.to(device=vertices.device, dtype=dtype)

    faces_t, idx, w = as_t(faces, torch.long), as_t(face_idx, torch.long), as_t(bary, vertices.dtype)
    corner = faces_t[idx]  # (n, 3)
    tri = vertices[..., corner.reshape(-1), :].reshape(*vertices.shape[:-2], len(idx), 3, 3)
    return (tri * w[..., None]).sum(-2)
