"""The synthetic people's bodies: phenotypes across the body model's adult range, drawn by stature
and build rather than by raw parameters (whose height depends on gender and age together)."""

from __future__ import annotations

import numpy as np

STATURE_M = (1.5, 1.95)


def stature(body, shape: np.ndarray) -> float:
    """Standing height (metres) of the rest-pose body with phenotype ``shape`` (1, S)."""
    import torch

    from cari4d.body.base import BodyParams

    P = len(body.pose_joint_names)
    f = lambda a: torch.as_tensor(np.asarray(a, float), dtype=body.dtype)  # noqa: E731
    z = np.zeros((1, 3))
    with torch.no_grad():
        v = body.forward(BodyParams(f(z), f(np.zeros((1, P, 3))), f(shape), f(z)), vertices=True).vertices[0]
    # Canonical frame: y points down.
    return float(v[:, 1].max() - v[:, 1].min())


def draw_shape(body, rng, stature_m: tuple[float, float] = STATURE_M) -> tuple[np.ndarray, float]:
    """(shape (1, S), stature in metres): gender, adult age, muscle, weight and proportions
    uniform over their ranges, and the height parameter solved (bisection) for a stature drawn
    uniformly from ``stature_m``."""
    names = list(body.shape_names)
    values = {"gender": rng.uniform(0, 1), "age": rng.uniform(0.5, 0.9), "muscle": rng.uniform(0.15, 0.85),
              "weight": rng.uniform(0.15, 0.85), "height": 0.5, "proportions": rng.uniform(0.3, 0.7)}
    shape = np.array([[values[n] for n in names]])
    k = names.index("height")
    target = rng.uniform(*stature_m)
    lo, hi = 0.0, 1.0
    for _ in range(14):  # the stature rises monotonically with the height parameter
        shape[0, k] = 0.5 * (lo + hi)
        if stature(body, shape) < target:
            lo = shape[0, k]
        else:
            hi = shape[0, k]
    shape[0, k] = 0.5 * (lo + hi)
    return shape, stature(body, shape)
