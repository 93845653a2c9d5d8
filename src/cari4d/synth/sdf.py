"""Signed distance primitives and a vectorised surface-nets mesher for procedural objects.

Used to build watertight meshes of CSG shapes (unions of parts, hollow shells, holes) without a
boolean-mesh engine. Negative inside. Points are ``(N, 3)`` float arrays; the object frame is
z-up (the floor is z = 0 of the object frame after ``objects.py`` re-centres the mesh).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

SDF = Callable[[np.ndarray], np.ndarray]


def box(center, half) -> SDF:
    c, h = np.asarray(center, float), np.asarray(half, float)

    def f(p):
        q = np.abs(p - c) - h
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(-1), 0.0)

    return f


def round_box(center, half, radius: float) -> SDF:
    inner = box(center, np.asarray(half, float) - radius)
    return lambda p: inner(p) - radius


def cylinder_z(center, radius: float, half_height: float) -> SDF:
    c = np.asarray(center, float)

    def f(p):
        d = p - c
        q = np.stack([np.linalg.norm(d[:, :2], axis=-1) - radius, np.abs(d[:, 2]) - half_height], -1)
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(-1), 0.0)

    return f


def cone_z(z0: float, z1: float, r0: float, r1: float) -> SDF:
    """Frustum between heights z0 < z1 with radii r0, r1 (exact enough for meshing: the slanted
    side uses the distance to the generating line, capped by the planes)."""

    def f(p):
        r = np.linalg.norm(p[:, :2], axis=-1)
        t = np.clip((p[:, 2] - z0) / (z1 - z0), 0.0, 1.0)
        rz = r0 + t * (r1 - r0)
        slope = np.hypot(1.0, (r1 - r0) / (z1 - z0))
        side = (r - rz) / slope
        caps = np.maximum(z0 - p[:, 2], p[:, 2] - z1)
        return np.maximum(side, caps)

    return f


def sphere(center, radius: float) -> SDF:
    c = np.asarray(center, float)
    return lambda p: np.linalg.norm(p - c, axis=-1) - radius


def ellipsoid(center, radii) -> SDF:
    c, r = np.asarray(center, float), np.asarray(radii, float)

    def f(p):
        # First-order approximation of the ellipsoid distance (good away from extreme ratios).
        q = (p - c) / r
        k0 = np.linalg.norm(q, axis=-1)
        k1 = np.linalg.norm(q / r, axis=-1)
        return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)

    return f


def capsule(a, b, radius: float) -> SDF:
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a

    def f(p):
        t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
        return np.linalg.norm(p - (a + t[:, None] * ab), axis=-1) - radius

    return f


def torus(center, axis: int, major: float, minor: float) -> SDF:
    """Torus around the coordinate ``axis`` (0, 1, 2) through ``center``."""
    c = np.asarray(center, float)
    others = [i for i in range(3) if i != axis]

    def f(p):
        d = p - c
        q = np.stack([np.linalg.norm(d[:, others], axis=-1) - major, d[:, axis]], -1)
        return np.linalg.norm(q, axis=-1) - minor

    return f


def union(*fs: SDF) -> SDF:
    return lambda p: np.min(np.stack([f(p) for f in fs], 0), 0)


def smooth_union(k: float, *fs: SDF) -> SDF:
    """Polynomial smooth minimum (blend radius ``k``): blobby unions without pinched seams."""

    def f(p):
        d = fs[0](p)
        for g in fs[1:]:
            e = g(p)
            h = np.clip(0.5 + 0.5 * (e - d) / k, 0.0, 1.0)
            d = e * (1 - h) + d * h - k * h * (1 - h)
        return d

    return f


def smooth_difference(k: float, a: SDF, b: SDF) -> SDF:
    """``a`` minus ``b`` with a rounded rim of radius ``k`` (no knife edges to pinch)."""

    def f(p):
        da, db = a(p), b(p)
        h = np.clip(0.5 - 0.5 * (da + db) / k, 0.0, 1.0)
        return da * (1 - h) - db * h + k * h * (1 - h)

    return f


def intersection(*fs: SDF) -> SDF:
    return lambda p: np.max(np.stack([f(p) for f in fs], 0), 0)


def difference(a: SDF, *bs: SDF) -> SDF:
    return lambda p: np.max(np.stack([a(p)] + [-b(p) for b in bs], 0), 0)


def surface_nets(f: SDF, lo, hi, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Mesh the zero level set of ``f`` inside the box ``[lo, hi]`` with grid spacing ``cell``.

    Returns ``vertices (V, 3)`` and outward-oriented ``faces (F, 3)``. The grid is padded by two
    cells so the surface never touches its border, which makes the result closed (watertight)
    whenever features are thicker than about two cells.
    """
    # The odd offset keeps grid points off the exact surfaces of axis-aligned parts, where two
    # cells would otherwise produce coincident vertices.
    lo = np.asarray(lo, float) - 2.0 * cell - 0.1234 * cell
    hi = np.asarray(hi, float) + 2 * cell
    n = np.ceil((hi - lo) / cell).astype(int) + 1
    axes = [lo[i] + cell * np.arange(n[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    val = f(grid.reshape(-1, 3)).reshape(tuple(n))
    inside = val < 0.0

    # One vertex per cell with a sign change: the mean of its edge crossings.
    acc = np.zeros(tuple(n - 1) + (3,))
    cnt = np.zeros(tuple(n - 1))
    for a in range(3):
        s0 = [slice(None)] * 3
        s1 = [slice(None)] * 3
        s0[a], s1[a] = slice(0, -1), slice(1, None)
        v0, v1 = val[tuple(s0)], val[tuple(s1)]
        cross = (v0 < 0) != (v1 < 0)
        t = np.where(cross, v0 / np.where(cross, v0 - v1, 1.0), 0.0)
        pt = grid[tuple(s0)].copy()
        pt[..., a] += t * cell
        pt *= cross[..., None]
        # An edge along axis a touches the 4 cells offset by 0/-1 in the two other axes.
        b, c = [i for i in range(3) if i != a]
        for db in (0, 1):
            for dc in (0, 1):
                src = [slice(None)] * 3
                src[b] = slice(0, n[b] - 1) if db == 0 else slice(1, n[b])
                src[c] = slice(0, n[c] - 1) if dc == 0 else slice(1, n[c])
                acc += pt[tuple(src)]
                cnt += cross[tuple(src)]
    has = cnt > 0
    vid = -np.ones(tuple(n - 1), dtype=np.int64)
    vid[has] = np.arange(int(has.sum()))
    verts = acc[has] / cnt[has][:, None]

    quads = []
    for a in range(3):
        b, c = [(1, 2), (2, 0), (0, 1)][a]  # cyclic so that b x c = a
        s0 = [slice(None)] * 3
        s1 = [slice(None)] * 3
        s0[a], s1[a] = slice(0, -1), slice(1, None)
        i0, i1 = inside[tuple(s0)], inside[tuple(s1)]
        idx = np.argwhere(i0 != i1)
        # Padding guarantees these edges are interior in b and c.
        out_pos = i0[tuple(idx.T)]  # inside -> outside along +a: normal along +a
        cells = []
        for db, dc in ((-1, -1), (0, -1), (0, 0), (-1, 0)):
            ci = idx.copy()
            ci[:, b] += db
            ci[:, c] += dc
            cells.append(vid[tuple(ci.T)])
        q = np.stack(cells, -1)
        q[~out_pos] = q[~out_pos][:, ::-1]
        quads.append(q)
    q = np.concatenate(quads, 0)
    # Split each quad along its shorter diagonal for better-shaped triangles.
    d02 = np.linalg.norm(verts[q[:, 0]] - verts[q[:, 2]], axis=-1)
    d13 = np.linalg.norm(verts[q[:, 1]] - verts[q[:, 3]], axis=-1)
    use02 = d02 <= d13
    t02 = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], 0)
    t13 = np.concatenate([q[:, [0, 1, 3]], q[:, [1, 2, 3]]], 0)
    faces = np.where(np.concatenate([use02, use02])[:, None], t02, t13)
    return verts, faces
