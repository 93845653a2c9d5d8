"""Procedural object families with random metric proportions.

Object frame: metres, z up, origin at the centre of the axis-aligned bounding box, so an object
with identity rotation rests on a floor at ``z = -extents[2] / 2``. Grasp points are given for a
person standing on the object's -y side facing +y (their left hand on -x).

Symmetry strings follow ``ObjectTrack.symmetry``: ``"none"``, ``"discrete:N:axis"`` (N-fold about
the axis; a generic box is declared ``discrete:2:z`` because the format names one axis),
``"continuous:axis"``.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import numpy as np

from cari4d.synth import sdf

FAMILIES = ("box", "crate", "bottle", "bag", "stool", "chair", "table", "board", "ball", "bucket",
            "irregular")


@dataclass
class SynthObject:
    """A metric, textured mesh plus the annotations the motion scripts need."""

    family: str
    vertices: np.ndarray  # (M, 3) float64, object frame
    faces: np.ndarray  # (F, 3) int64
    vertex_colors: np.ndarray  # (M, 3) uint8
    symmetry: str
    two_hand: np.ndarray  # (2, 3) left and right palm targets on the surface
    one_hand: np.ndarray  # (3,) right palm target
    normals_two: np.ndarray  # (2, 3) outward surface normals at the two-hand targets
    normal_one: np.ndarray  # (3,) outward surface normal at the one-hand target
    seat_height: float | None = None  # top of a seat / table top above the base, metres
    params: dict = field(default_factory=dict)

    @property
    def extents(self) -> np.ndarray:
        return self.vertices.max(0) - self.vertices.min(0)

    def trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, vertex_colors=self.vertex_colors, process=False)


# --------------------------------------------------------------------------------------------
# Shapes: each returns (vertices, faces, symmetry, params, handles) in a z-up frame
# where handles is a dict that may carry explicit grasp points.


def _mesh_sdf(f, lo, hi, thin: float, longest: float):
    import trimesh

    cell = float(np.clip(min(longest / 64.0, thin / 2.6), 0.004, 0.02))
    # Surface nets can pinch where two sheets pass through one cell; a slightly different grid
    # almost always resolves it, so retry a few spacings and keep the first closed mesh.
    for k in range(4):
        v, f_ = sdf.surface_nets(f, lo, hi, cell * (1.0 - 0.07 * k))
        if trimesh.Trimesh(v, f_, process=False).is_watertight:
            break
    return v, f_


def _box(rng):
    import trimesh

    ext = np.array([rng.uniform(0.15, 0.6), rng.uniform(0.12, 0.45), rng.uniform(0.08, 0.5)])
    m = trimesh.creation.box(ext)
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=max(ext.min() / 6, 0.012))
    sym = "discrete:4:z" if abs(ext[0] - ext[1]) < 1e-3 else "discrete:2:z"
    return v, f, sym, {"extents": ext.tolist()}, {}


def _crate(rng):
    ext = np.array([rng.uniform(0.35, 0.6), rng.uniform(0.25, 0.42), rng.uniform(0.2, 0.35)])
    wall = rng.uniform(0.016, 0.022)
    h = ext / 2
    slot_w, slot_h = rng.uniform(0.08, 0.12), rng.uniform(0.025, 0.035)
    slot_z = h[2] - rng.uniform(0.035, 0.05)
    shell = sdf.difference(
        sdf.box([0, 0, 0], h),
        sdf.box([0, 0, wall + 0.05], [h[0] - wall, h[1] - wall, h[2]]),  # open top
        sdf.round_box([0, 0, slot_z], [h[0] + 0.05, slot_w / 2, slot_h / 2], slot_h / 2 - 1e-3),
    )
    v, f = _mesh_sdf(shell, -h, h, wall, ext.max())
    # Palms on the solid bar above each handle hole, on the outside of the short walls.
    top = 0.5 * (slot_z + slot_h / 2 + h[2])
    handles = {"two_hand": np.array([[-h[0], 0, top], [h[0], 0, top]]),
               "normals_two": np.array([[-1.0, 0, 0], [1.0, 0, 0]])}
    return v, f, "discrete:2:z", {"extents": ext.tolist(), "wall": wall}, handles


def _bottle(rng):
    import trimesh

    r = rng.uniform(0.025, 0.06)
    height = rng.uniform(0.12, 0.38)
    if rng.random() < 0.35:  # plain cylinder (can, tube)
        prof = [[0, 0], [r, 0], [r, height], [0, height]]
    else:
        neck_r = r * rng.uniform(0.3, 0.45)
        body_h = height * rng.uniform(0.55, 0.7)
        shoulder = height * rng.uniform(0.12, 0.2)
        prof = [[0, 0], [r * 0.92, 0], [r, 0.01], [r, body_h], [neck_r, body_h + shoulder],
                [neck_r, height - 0.002], [neck_r * 0.9, height], [0, height]]
    m = trimesh.creation.revolve(np.array(prof), sections=40)
    v = m.vertices - [0, 0, height / 2]
    v, f = trimesh.remesh.subdivide_to_size(v, m.faces, max_edge=max(r / 2, 0.01))
    return v, f, "continuous:z", {"radius": r, "height": height}, {}


def _bag(rng):
    ext = np.array([rng.uniform(0.28, 0.5), rng.uniform(0.1, 0.2), rng.uniform(0.22, 0.4)])
    h = ext / 2
    round_r = min(h[1] * 0.6, 0.04)
    body = sdf.round_box([0, 0, 0], h, round_r)
    major = rng.uniform(0.06, 0.1)
    minor = rng.uniform(0.008, 0.012)
    handle = sdf.intersection(
        sdf.torus([0, 0, h[2] - 0.01], 1, major, minor),
        sdf.box([0, 0, h[2] + major], [major + minor + 0.01, minor + 0.01, major]),
    )
    f_ = sdf.union(body, handle)
    lo, hi = -h, h + [0, 0, major + minor]
    v, f = _mesh_sdf(f_, lo - [major, 0, 0], hi + [major, 0, 0], minor * 2, (hi - lo).max())
    handles = {"one_hand": np.array([0.0, 0.0, h[2] - 0.01 + major]),
               "normal_one": np.array([0.0, 0.0, 1.0])}
    return v, f, "discrete:2:z", {"extents": ext.tolist()}, handles


def _stool(rng):
    height = rng.uniform(0.4, 0.62)
    seat_r = rng.uniform(0.15, 0.22)
    seat_t = rng.uniform(0.03, 0.05)
    n_legs = int(rng.choice([3, 4]))
    leg_r = rng.uniform(0.015, 0.022)
    splay = rng.uniform(0.0, 0.05)
    parts = [sdf.cylinder_z([0, 0, height - seat_t / 2], seat_r, seat_t / 2)]
    for k in range(n_legs):
        a = 2 * np.pi * k / n_legs
        d = np.array([np.cos(a), np.sin(a), 0.0])
        top = d * (seat_r * 0.7) + [0, 0, height - seat_t / 2]
        bot = d * (seat_r * 0.7 + splay) + [0, 0, leg_r]
        parts.append(sdf.capsule(top, bot, leg_r))
    R = seat_r + splay + leg_r
    f_ = sdf.union(*parts)
    v, f = _mesh_sdf(f_, [-R, -R, 0], [R, R, height], min(2 * leg_r, seat_t), max(height, 2 * R))
    v = v - [0, 0, height / 2]
    return v, f, f"discrete:{n_legs}:z", {"height": height, "legs": n_legs}, {"seat": height}


def _legs(hx, hy, inset, leg, z_top):
    return [sdf.box([sx * (hx - inset), sy * (hy - inset), z_top / 2], [leg / 2, leg / 2, z_top / 2])
            for sx in (-1, 1) for sy in (-1, 1)]


def _chair(rng):
    sw, sd = rng.uniform(0.38, 0.48), rng.uniform(0.36, 0.46)
    seat_h = rng.uniform(0.42, 0.48)
    seat_t = rng.uniform(0.03, 0.05)
    back_h = rng.uniform(0.35, 0.5)
    leg = rng.uniform(0.03, 0.045)
    hx, hy = sw / 2, sd / 2
    parts = _legs(hx, hy, leg / 2, leg, seat_h - seat_t)
    parts.append(sdf.box([0, 0, seat_h - seat_t / 2], [hx, hy, seat_t / 2]))
    # Backrest on +y so a person facing +y (standing at -y) faces the front of the chair.
    parts.append(sdf.box([0, hy - leg / 2, seat_h + back_h / 2], [hx, leg / 2, back_h / 2]))
    f_ = sdf.union(*parts)
    top = seat_h + back_h
    v, f = _mesh_sdf(f_, [-hx, -hy, 0], [hx, hy, top], min(leg, seat_t), top)
    v = v - [0, 0, top / 2]
    return v, f, "none", {"seat_height": seat_h}, {"seat": seat_h}


def _table(rng):
    L, W = rng.uniform(0.6, 1.2), rng.uniform(0.45, 0.75)
    H = rng.uniform(0.45, 0.75)
    top_t = rng.uniform(0.03, 0.045)
    leg = rng.uniform(0.035, 0.055)
    hx, hy = L / 2, W / 2
    parts = _legs(hx, hy, leg, leg, H - top_t)
    parts.append(sdf.box([0, 0, H - top_t / 2], [hx, hy, top_t / 2]))
    v, f = _mesh_sdf(sdf.union(*parts), [-hx, -hy, 0], [hx, hy, H], min(leg, top_t), L)
    v = v - [0, 0, H / 2]
    return v, f, "discrete:2:z", {"size": [L, W, H]}, {"seat": H}


def _board(rng):
    import trimesh

    if rng.random() < 0.5:
        ext = np.array([rng.uniform(0.3, 0.8), rng.uniform(0.2, 0.5), rng.uniform(0.015, 0.035)])
        m = trimesh.creation.box(ext)
        v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=0.04)
        return v, f, "discrete:2:z", {"kind": "board", "extents": ext.tolist()}, {}
    r = rng.uniform(0.1, 0.17)
    depth = rng.uniform(0.02, 0.04)
    t = 0.006
    prof = [[0, 0], [r * 0.6, 0], [r, depth], [r, depth + t], [r - t, depth + t],
            [r * 0.6 - t, t], [0, t]]
    m = trimesh.creation.revolve(np.array(prof), sections=48)
    v = m.vertices - [0, 0, (depth + t) / 2]
    v, f = trimesh.remesh.subdivide_to_size(v, m.faces, max_edge=0.02)
    return v, f, "continuous:z", {"kind": "plate", "radius": r}, {}


def _ball(rng):
    import trimesh

    r = rng.uniform(0.05, 0.15)
    m = trimesh.creation.icosphere(subdivisions=3, radius=r)
    return m.vertices, m.faces, "continuous:z", {"radius": r}, {}


def _bucket(rng):
    height = rng.uniform(0.2, 0.38)
    r_bot = rng.uniform(0.09, 0.14)
    r_top = r_bot * rng.uniform(1.1, 1.3)
    wall = rng.uniform(0.012, 0.018)
    outer = sdf.cone_z(0.0, height, r_bot, r_top)
    inner = sdf.cone_z(wall, height + 0.05, r_bot - wall, r_top - wall + wall * 0.05 / height * 0)
    # Handle: a half torus over the opening, spanning the x axis.
    minor = 0.008
    handle = sdf.intersection(sdf.torus([0, 0, height * 0.92], 1, r_top, minor),
                              sdf.box([0, 0, height * 0.92 + r_top], [r_top + 0.02, 0.02, r_top]))
    f_ = sdf.union(sdf.difference(outer, inner), handle)
    R = r_top + minor
    v, f = _mesh_sdf(f_, [-R, -R, 0], [R, R, height * 0.92 + R], min(wall, 1.5 * minor), height + R)
    top = height * 0.92 + r_top
    v = v - [0, 0, (top + minor) / 2]
    handles = {"one_hand": np.array([0.0, 0.0, top - (top + minor) / 2]),
               "normal_one": np.array([0.0, 0.0, 1.0])}
    return v, f, "discrete:2:z", {"height": height, "radius": r_top}, handles


def _irregular(rng):
    # Redraw the (rare) shapes whose thin bridges the mesher cannot close; deterministic per rng.
    for _ in range(4):
        out = _irregular_once(rng)
        import trimesh

        if trimesh.Trimesh(out[0], out[1], process=False).is_watertight:
            break
    return out


def _irregular_once(rng):
    size = rng.uniform(0.15, 0.45)
    parts = []
    for _ in range(int(rng.integers(3, 6))):
        c = rng.normal(0, size * 0.18, 3)
        parts.append(sdf.ellipsoid(c, size * rng.uniform(0.15, 0.3, 3)))
    if rng.random() < 0.5:
        a, b = rng.normal(0, size * 0.2, 3), rng.normal(0, size * 0.2, 3)
        parts.append(sdf.capsule(a, b, size * rng.uniform(0.06, 0.1)))
    body = sdf.smooth_union(size * 0.08, *parts)
    # A spherical dent makes the shape concave (pose estimation must handle self-occlusion).
    dent_c = rng.normal(0, size * 0.1, 3) + np.array([0, 0, size * 0.45])
    f_ = sdf.smooth_difference(size * 0.05, body, sdf.sphere(dent_c, size * 0.18))
    lo, hi = -np.full(3, size), np.full(3, size)
    v, f = _mesh_sdf(f_, lo, hi, size * 0.2, 1.5 * size)
    # Keep the largest connected piece so the object is one rigid body.
    import trimesh

    m = trimesh.Trimesh(v, f, process=False)
    parts_m = m.split(only_watertight=False)
    m = max(parts_m, key=lambda p: len(p.faces))
    return m.vertices, m.faces, "none", {"size": size}, {}


_BUILDERS = {"box": _box, "crate": _crate, "bottle": _bottle, "bag": _bag, "stool": _stool,
             "chair": _chair, "table": _table, "board": _board, "ball": _ball, "bucket": _bucket,
             "irregular": _irregular}


# --------------------------------------------------------------------------------------------
# Texture


def _random_color(rng, sat=(0.35, 0.9), val=(0.35, 0.95)) -> np.ndarray:
    h = rng.random()
    s, v = rng.uniform(*sat), rng.uniform(*val)
    return np.array(colorsys.hsv_to_rgb(h, s, v))


def procedural_colors(vertices: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(M, 3) vertices -> (M, 3) uint8 colours: solid, stripes, checker or blotches, chosen at random.

    Texture breaks the visual symmetry a little, as printed labels do on real objects; the declared
    symmetry stays the geometric one.
    """
    a, b = _random_color(rng), _random_color(rng)
    kind = rng.choice(["solid", "stripes", "checker", "blotch"], p=[0.25, 0.25, 0.25, 0.25])
    p = vertices
    if kind == "solid":
        w = np.zeros(len(p))
    elif kind == "stripes":
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        w = (np.sin(p @ d * 2 * np.pi / rng.uniform(0.04, 0.12)) > 0).astype(float)
    elif kind == "checker":
        period = rng.uniform(0.03, 0.1)
        w = (np.floor(p / period).sum(-1) % 2).astype(float)
    else:
        k = rng.normal(size=(3, 3)) * rng.uniform(10, 30)
        ph = rng.uniform(0, 2 * np.pi, 3)
        w = 0.5 + 0.5 * np.sin(p @ k + ph).mean(-1) * 1.5
    w = np.clip(w, 0, 1)[:, None]
    col = (1 - w) * a + w * b
    # Small per-vertex grain so large flat faces are not perfectly uniform.
    col = col * (1 + 0.04 * rng.standard_normal((len(p), 1)))
    return np.clip(col * 255, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# Grasp annotation by ray casting


def _cast(mesh, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First hits (N, 3) and face normals (N, 3) of rays; NaN where a ray misses."""
    locs, ray_idx, tri = mesh.ray.intersects_location(origins, dirs, multiple_hits=True)
    hits = np.full((len(origins), 3), np.nan)
    nrm = np.full((len(origins), 3), np.nan)
    if len(locs):
        d = np.einsum("ij,ij->i", locs - origins[ray_idx], dirs[ray_idx])
        order = np.lexsort((d, ray_idx))
        first = order[np.r_[True, ray_idx[order][1:] != ray_idx[order][:-1]]]
        hits[ray_idx[first]] = locs[first]
        nrm[ray_idx[first]] = mesh.face_normals[tri[first]]
    return hits, nrm


def _annotate_grasps(mesh, family: str, handles: dict):
    lo, hi = mesh.bounds
    ext = hi - lo
    far = ext.max() * 2 + 1.0
    # Two hands on the +-x sides at a comfortable height on the object (upper middle).
    z_g = lo[2] + ext[2] * (0.55 if family not in ("board",) else 0.5)
    if family in ("stool", "chair", "table"):
        # Grip the seat / table-top edge, which is at least 3 cm thick.
        z_g = hi[2] - 0.012 if family != "chair" else lo[2] + handles["seat"] - 0.015
    origins = np.array([[-far, 0.0, z_g], [far, 0.0, z_g]])
    dirs = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    two, n2 = _cast(mesh, origins, dirs)
    if np.isnan(two).any():  # concave shape with a hole at that height: try a few heights
        for z in np.linspace(lo[2] + 0.2 * ext[2], hi[2] - 0.1 * ext[2], 7):
            two, n2 = _cast(mesh, origins * [1, 1, 0] + [0, 0, z], dirs)
            if not np.isnan(two).any():
                break
    one, n1 = _cast(mesh, np.array([[0.0, -far, lo[2] + ext[2] * 0.6]]), np.array([[0.0, 1.0, 0]]))
    if np.isnan(one).any():
        one, n1 = _cast(mesh, np.array([[0.0, 0.0, far]]), np.array([[0.0, 0.0, -1.0]]))
    two = handles.get("two_hand", two)
    n2 = handles.get("normals_two", n2)
    one = handles.get("one_hand", one[0])
    n1 = handles.get("normal_one", n1[0])
    return np.asarray(two, float), np.asarray(n2, float), np.asarray(one, float), np.asarray(n1, float)


def make_object(family: str | None = None, seed: int | np.random.Generator = 0) -> SynthObject:
    """A random object of ``family`` (random family when None), deterministic per seed."""
    import trimesh

    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if family is None:
        family = str(rng.choice(FAMILIES))
    if family not in _BUILDERS:
        raise ValueError(f"unknown object family {family!r}; choose one of {', '.join(FAMILIES)}")
    v, f, sym, params, handles = _BUILDERS[family](rng)
    v = np.asarray(v, float)
    center = 0.5 * (v.min(0) + v.max(0))
    v = v - center
    for k in ("two_hand", "one_hand"):
        if k in handles:
            handles[k] = handles[k] - center
    seat = handles.get("seat")
    mesh = trimesh.Trimesh(v, np.asarray(f, np.int64), process=False)
    if mesh.volume < 0:
        mesh.invert()
    two, n2, one, n1 = _annotate_grasps(mesh, family, handles)
    if rng.random() < 0.4:  # printed with a photograph, as labels and packaging are
        from cari4d.synth.appearance import photo_vertex_colors

        cols = photo_vertex_colors(np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals), rng)
    else:
        cols = procedural_colors(mesh.vertices, rng)
    return SynthObject(family, np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64),
                       cols, sym, two, one, n2, n1, seat_height=seat, params=params)
