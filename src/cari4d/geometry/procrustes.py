"""Similarity Procrustes (Umeyama): dst ~= s R src + t, via roma's registration."""

from __future__ import annotations

import numpy as np


def similarity_procrustes(src, dst, with_scale: bool = True, weights=None):
    """Least-squares similarity (or rigid, ``with_scale=False``) transform from ``src`` to ``dst``.

    src, dst: (N, 3) corresponding points (numpy or torch); weights: (N,) non-negative or None.
    Returns ``(s, R (3, 3), t (3,))`` minimising sum_i w_i |s R src_i + t - dst_i|^2 with R a proper
    rotation (det +1). numpy inputs give ``(float, ndarray, ndarray)`` in float64; torch inputs give
    tensors that keep the autograd graph. ``s`` is 1 when ``with_scale`` is False.
    """
    import roma
    import torch

    is_torch = isinstance(src, torch.Tensor) or isinstance(dst, torch.Tensor)
    x = torch.as_tensor(src) if is_torch else torch.from_numpy(np.asarray(src, np.float64))
    y = torch.as_tensor(dst).to(x) if is_torch else torch.from_numpy(np.asarray(dst, np.float64))
    if x.shape != y.shape or x.ndim != 2 or x.shape[-1] != 3:
        raise ValueError(f"src and dst must both be (N, 3), got {tuple(x.shape)} and {tuple(y.shape)}")
    if x.shape[0] < 3:
        raise ValueError(f"need at least 3 point pairs, got {x.shape[0]}")
    w = None
    if weights is not None:
        w = torch.as_tensor(weights).to(x) if is_torch else torch.from_numpy(np.asarray(weights, np.float64))
    if with_scale:
        R, t, s = roma.rigid_points_registration(x, y, weights=w, compute_scaling=True)
    else:
        R, t = roma.rigid_points_registration(x, y, weights=w)
        s = torch.ones((), dtype=x.dtype, device=x.device)
    if is_torch:
        return s, R, t
    return float(s), R.numpy(), t.numpy()


def apply_similarity(points, s, R, t):
    """(..., 3) points -> (..., 3) ``s R p + t`` (numpy or torch, matching the input)."""
    return s * (points @ R.T) + t


def similarity_matrix(s, R, t) -> np.ndarray:
    """(4, 4) homogeneous matrix of ``p -> s R p + t`` (numpy)."""
    M = np.eye(4)
    M[:3, :3] = float(s) * np.asarray(R, np.float64)
    M[:3, 3] = np.asarray(t, np.float64)
    return M
