"""Bidirectional chamfer distance with KD-trees (memory O(N + M), never O(N M))."""

from __future__ import annotations

import numpy as np


def nearest_distances(query: np.ndarray, ref: np.ndarray, workers: int = 1) -> np.ndarray:
    """(N, 3), (M, 3) -> (N,) unsquared L2 distance from each query point to its nearest ref point."""
    from scipy.spatial import cKDTree

    query = np.asarray(query, np.float64).reshape(-1, 3)
    ref = np.asarray(ref, np.float64).reshape(-1, 3)
    if len(ref) == 0 or len(query) == 0:
        raise ValueError("chamfer needs two non-empty point sets")
    d, _ = cKDTree(ref).query(query, k=1, workers=workers)
    return d


def chamfer(a: np.ndarray, b: np.ndarray, workers: int = 1) -> tuple[float, float]:
    """(N, 3), (M, 3) -> (mean_a_to_b, mean_b_to_a): mean unsquared L2 nearest-neighbour distances.

    The method's chamfer distance (docs/method.md §1 and §6) is the sum of the two.
    """
    return float(nearest_distances(a, b, workers).mean()), float(nearest_distances(b, a, workers).mean())
