"""CPU renderer: instance masks, depth, xyz, normals and shaded RGB by embree ray casting.

One ray per pixel centre (``Camera.pixel_rays``), so what is drawn in pixel (u, v) is exactly what
``Camera.project`` sends there: a surface point projecting to (u, v) is drawn in pixel
(round(u), round(v)). Depth is the z of the hit point (not the ray length). Several meshes in one
frame are concatenated into one BVH (mutual occlusion for free) and ``instance`` maps each pixel
back to its mesh. Pose hypotheses of one object share one BVH in the object frame: the rays are
moved by each inverse pose and all K*H*W rays are cast at once. Only pixels that can be covered are
cast (exact, not an approximation): for a frame, the union of the faces' projected bounding boxes;
for pose hypotheses, the projected bounding box of the object under each pose. ROI rendering: pass ``camera.crop(roi, out_size)``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np

from cari4d.core.types import Camera

GREY = (180, 180, 180)


@dataclass
class MeshInstance:
    """A mesh to render. vertices (V, 3) in the camera frame (metres), faces (F, 3),
    vertex_colors (V, 3) uint8 or None (grey), normals (V, 3) its `vertex_normals` when the caller
    has them already (smooth shading computes them otherwise)."""

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    normals: np.ndarray | None = None


@dataclass
class RenderOutput:
    """Rendered maps, leading batch dimension B (frames or pose hypotheses).

    instance (B, H, W) int16, -1 = background, else the index of the mesh in the input list;
    depth (B, H, W) float32 metres (z), 0 = background; xyz (B, H, W, 3) float32 camera frame;
    normal (B, H, W, 3) float32 unit, camera frame, as wound by the mesh (0 = background);
    rgb (B, H, W, 3) uint8 Lambert-shaded vertex colours (light at the camera), black background;
    face (B, H, W) int32 face index within its mesh, -1 = background.
    """

    instance: np.ndarray
    depth: np.ndarray
    xyz: np.ndarray
    normal: np.ndarray
    rgb: np.ndarray
    face: np.ndarray

    def mask(self, i: int = 0) -> np.ndarray:
        """(B, H, W) bool pixels where mesh ``i`` is the visible surface."""
        return self.instance == i

    @property
    def foreground(self) -> np.ndarray:
        """(B, H, W) bool pixels covered by any mesh."""
        return self.instance >= 0

    def __len__(self) -> int:
        return int(self.instance.shape[0])

    def __getitem__(self, b) -> "RenderOutput":
        """The outputs of batch element(s) ``b`` (an int keeps a batch dimension of 1)."""
        b = [b] if isinstance(b, (int, np.integer)) else b
        return RenderOutput(*(getattr(self, k)[b] for k in ("instance", "depth", "xyz", "normal", "rgb", "face")))

    @staticmethod
    def concatenate(outs: list["RenderOutput"]) -> "RenderOutput":
        keys = ("instance", "depth", "xyz", "normal", "rgb", "face")
        return RenderOutput(*(np.concatenate([getattr(o, k) for o in outs]) for k in keys))


@functools.lru_cache(maxsize=16)
def _rays(camera: Camera) -> np.ndarray:
    """(H*W, 3) float32 pixel-centre ray directions with z = 1 (cached: cameras are frozen)."""
    r = camera.pixel_rays().reshape(-1, 3).astype(np.float32)
    r.setflags(write=False)
    return r


def _empty(B: int, H: int, W: int, maps: frozenset | None = None) -> RenderOutput:
    """Background maps; the ``face`` map when ``maps`` leaves it out is a read-only view of -1 (filling
    it cost 1.7 ms per call for 240 hypothesis crops, more than some of the ray casts)."""
    face = np.full((B, H, W), -1, np.int32) if maps is None or "face" in maps else \
        np.broadcast_to(np.int32(-1), (B, H, W))
    return RenderOutput(
        np.full((B, H, W), -1, np.int16), np.zeros((B, H, W), np.float32), np.zeros((B, H, W, 3), np.float32),
        np.zeros((B, H, W, 3), np.float32), np.zeros((B, H, W, 3), np.uint8), face,
    )


def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(..., 3) bounds -> (..., 8, 3) corners of the axis-aligned boxes."""
    sel = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], bool)
    return np.where(sel, hi[..., None, :], lo[..., None, :])


def _pixel_window(camera: Camera, corners: np.ndarray) -> np.ndarray:
    """(K, 8, 3) camera-frame box corners -> (K, 4) int pixel window [u0, v0, u1, v1) to cast.

    The whole image where a box reaches behind the camera (z <= 0): its projection is unbounded.
    """
    z = corners[..., 2]
    uv = camera.project(corners)
    lo = np.floor(uv.min(1) - 1.0)
    hi = np.ceil(uv.max(1) + 1.0) + 1
    win = np.concatenate([lo, hi], -1)
    win = np.clip(win, 0, [camera.width, camera.height, camera.width, camera.height]).astype(np.int64)
    behind = (z <= 1e-6).any(1)
    win[behind] = [0, 0, camera.width, camera.height]
    return win


def _covered_pixels(camera: Camera, vertices: np.ndarray, faces: np.ndarray, tile: int = 8):
    """Which rays can hit and which faces can be hit -> ``(pixels, faces_kept)``.

    pixels: flat indices (into H*W) of the union of the faces' pixel bounding boxes, rounded out to
    ``tile`` x ``tile`` tiles (a summed difference grid). faces_kept: (F,) bool, False for faces whose
    bounding box holds no pixel centre of the image (sub-pixel or off-screen faces no ray can hit).
    Every pixel and every face when a vertex is at or behind the camera plane, where projections
    are unbounded.
    """
    H, W = camera.height, camera.width
    if (vertices[:, 2] <= 1e-6).any():
        return np.arange(H * W), np.ones(len(faces), bool)
    uv = camera.project(vertices.astype(np.float64)).astype(np.float32)
    # Pixel centres inside the box; 1e-3 px of slack so that embree's float32 edge tests can never
    # hit a pixel the boxes leave out. Axis by axis: 1-D gathers and reductions take 0.6 of the
    # time of the same over (F, 2) rows.
    lo, hi = [], []
    for axis, size in ((0, W), (1, H)):
        x = np.ascontiguousarray(uv[:, axis])
        p, q, r = x[faces[:, 0]], x[faces[:, 1]], x[faces[:, 2]]
        lo.append(np.ceil(np.minimum(np.minimum(p, q), r) - 1e-3).clip(0, None))
        hi.append(np.minimum(np.floor(np.maximum(np.maximum(p, q), r) + 1e-3), size - 1))
    keep = (hi[0] >= lo[0]) & (hi[1] >= lo[1])
    # Whole, non-negative pixels here: integer division by the tile is several times faster than
    # NumPy's float floor division, and two unweighted counts faster than one weighted.
    x0, y0, x1, y1 = (b[keep].astype(np.int32) // tile for b in (lo[0], lo[1], hi[0], hi[1]))
    x1 += 1
    y1 += 1
    th, tw = -(-H // tile), -(-W // tile)
    n, top, bottom = (th + 1) * (tw + 1), y0 * (tw + 1), y1 * (tw + 1)
    plus = np.bincount(np.concatenate([top + x0, bottom + x1]), minlength=n)
    minus = np.bincount(np.concatenate([top + x1, bottom + x0]), minlength=n)
    tiles = (plus - minus).reshape(th + 1, tw + 1).cumsum(0).cumsum(1)[:th, :tw] > 0
    pixels = np.repeat(np.repeat(tiles, tile, 0), tile, 1)[:H, :W]
    return np.flatnonzero(pixels), keep


def _window_rays(camera: Camera, win: np.ndarray, R32: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, 4) pixel windows and (K, 3, 3) float32 rotations -> (k, pix, dirs): per ray its window's
    index, its pixel (row-major within each window) and its direction R^T d in the object frame.

    One matmul per window block (5x faster than rotating every pixel of every crop and gathering)."""
    H, W = camera.height, camera.width
    grid, index = _rays(camera).reshape(H, W, 3), np.arange(H * W).reshape(H, W)
    pix, dirs = [], []
    for k, (u0, v0, u1, v1) in enumerate(win.tolist()):
        pix.append(index[v0:v1, u0:u1].reshape(-1))
        dirs.append(grid[v0:v1, u0:u1].reshape(-1, 3) @ R32[k])  # row d @ R = (R^T d)^T
    sizes = [len(p) for p in pix]
    return np.repeat(np.arange(len(win)), sizes), np.concatenate(pix), np.concatenate(dirs)


MAPS = ("instance", "depth", "xyz", "normal", "rgb", "face")


def _check_maps(maps) -> frozenset:
    maps = frozenset(MAPS if maps is None else maps)
    if not maps <= set(MAPS):
        raise ValueError(f"unknown maps {sorted(maps - set(MAPS))}; choose from {MAPS}")
    return maps


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3), (F, 3) -> (F, 3) float32 unit normals, right-handed in the vertex order."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return (n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-20)).astype(np.float32)


class _ObjectCache:
    """The BVH and face normals of an object-frame mesh, built once per mesh: the tracker and the
    scale search render one object thousands of times, and embree's BVH build (~15 ms on a 40k-face
    mesh) and the normals (~8 ms) cost more than casting a hypothesis batch's rays. Keyed by
    checksums of the vertices and faces; a few meshes at most."""

    def __init__(self, size: int = 4):
        self.size, self.entries = size, {}

    def get(self, geo: "_Geometry", device: str) -> dict:
        import zlib

        v = memoryview(np.ascontiguousarray(geo.vertices)).cast("B")
        f = memoryview(np.ascontiguousarray(geo.faces)).cast("B")
        # Two checksums of the vertices (64 bits) and one of the faces: ~0.6 ms, a cryptographic
        # digest took 2.5 ms per call, more than the rays of a small batch.
        key = (zlib.crc32(v), zlib.adler32(v), zlib.crc32(f), geo.vertices.shape, geo.faces.shape, str(device))
        if key not in self.entries:
            if len(self.entries) >= self.size:
                self.entries.pop(next(iter(self.entries)))
            self.entries[key] = {}
        return self.entries[key]

    def prepared(self, geo: "_Geometry", device: str, normals: bool):
        """(ray scene, face normals or None) of ``geo``."""
        entry = self.get(geo, device)
        if "scene" not in entry:
            entry["scene"] = _ray_scene(geo.vertices, geo.faces, device, "medium")
        if normals and "normals" not in entry:
            entry["normals"] = _face_normals(geo.vertices, geo.faces)
        return entry["scene"], entry.get("normals") if normals else None


_OBJECTS = _ObjectCache()


@functools.lru_cache(maxsize=8)
def _incidence(faces_key: bytes, n_faces: int, n_vertices: int):
    """(V, F) sparse matrix summing each face's value into its three corners."""
    import scipy.sparse

    faces = np.frombuffer(faces_key, np.int64).reshape(n_faces, 3)
    rows, cols = faces.ravel(), np.repeat(np.arange(n_faces), 3)
    return scipy.sparse.csr_matrix((np.ones(3 * n_faces, np.float32), (rows, cols)), shape=(n_vertices, n_faces))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3), (F, 3) -> (V, 3) float32 area-weighted unit vertex normals."""
    faces = np.ascontiguousarray(faces, np.int64)
    # A body's topology is the same every frame: its incidence matrix is built once, and the sum
    # over faces is one sparse product; coordinate by coordinate, the gathers and the cross product
    # cost a third of np.cross over (F, 3) rows (2.0 against 5.7 ms for a 14 k-vertex body).
    x, y, z = (np.ascontiguousarray(vertices[:, k]) for k in range(3))
    f0, f1, f2 = faces[:, 0], faces[:, 1], faces[:, 2]
    ax, ay, az = x[f0], y[f0], z[f0]
    ux, uy, uz = x[f1] - ax, y[f1] - ay, z[f1] - az
    wx, wy, wz = x[f2] - ax, y[f2] - ay, z[f2] - az
    fn = np.stack([uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx], -1)  # |fn| = 2 area: area weights
    vn = _incidence(faces.tobytes(), len(faces), len(vertices)) @ fn
    norm = np.sqrt(np.einsum("ij,ij->i", vn, vn))[:, None]
    return (vn / np.maximum(norm, 1e-20)).astype(np.float32)


@dataclass
class _Geometry:
    """Concatenated meshes in the frame the rays are cast in."""

    vertices: np.ndarray  # (V, 3) float32
    faces: np.ndarray  # (F, 3) int64
    colors: np.ndarray | None  # (V, 3) float32, None = all grey
    face_mesh: np.ndarray  # (F,) int16 mesh index per face
    face_offset: np.ndarray  # (M,) int64 first face of each mesh

    @classmethod
    def from_meshes(cls, meshes: list[MeshInstance]) -> "_Geometry":
        if not meshes:
            raise ValueError("render needs at least one mesh")
        vs, fs, cs, ids, offs = [], [], [], [], []
        nv = nf = 0
        for i, m in enumerate(meshes):
            v = np.asarray(m.vertices, np.float32).reshape(-1, 3)
            f = np.asarray(m.faces, np.int64).reshape(-1, 3)
            if len(f) and (f.min() < 0 or f.max() >= len(v)):
                raise ValueError(f"mesh {i}: face indices out of range for {len(v)} vertices")
            if m.vertex_colors is not None and len(m.vertex_colors) != len(v):
                raise ValueError(f"mesh {i}: {len(m.vertex_colors)} vertex colours for {len(v)} vertices")
            vs.append(v), fs.append(f + nv), ids.append(np.full(len(f), i, np.int16)), offs.append(nf)
            cs.append(m.vertex_colors)
            nv, nf = nv + len(v), nf + len(f)
        colors = None
        if any(c is not None for c in cs):
            colors = np.concatenate([np.broadcast_to(np.asarray(GREY, np.float32), v.shape) if c is None
                                     else np.asarray(c, np.float32).reshape(-1, 3) for c, v in zip(cs, vs)])
        return cls(np.concatenate(vs), np.concatenate(fs), colors, np.concatenate(ids), np.asarray(offs, np.int64))


def _interpolate(values: np.ndarray, corners: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(V, C) per-vertex values at hits on faces with corners (N, 3) and barycentrics (N, 3) -> (N, C)."""
    return np.einsum("nkc,nk->nc", values[corners], w)  # 3.6x faster than (values * w).sum(1)


def _fill(out: RenderOutput, flat_idx: np.ndarray, geo: _Geometry, face: np.ndarray, t: np.ndarray,
          u: np.ndarray, v: np.ndarray, dirs: np.ndarray, dirs_cam: np.ndarray, smooth: bool,
          ambient: float, maps: frozenset, light: tuple[np.ndarray, float] | None = None,
          face_normals: np.ndarray | None = None, vnormals: np.ndarray | None = None) -> None:
    """Write hits into ``out`` (flattened over B*H*W at ``flat_idx``).

    face/t/u/v from the ray cast; dirs (N, 3) ray directions in the geometry's frame, dirs_cam the
    same rays in the camera frame (z = 1; read only for the ``xyz`` map). Normals are written in
    the geometry's frame (the caller rotates them for object-frame geometry); shading uses
    |n . d|, which rotations keep.
    ``vnormals``: the (V, 3) vertex normals of ``geo`` when the caller has them.
    """
    hit = face >= 0
    idx, face = flat_idx[hit], face[hit].astype(np.int64)
    t = t[hit]
    mesh = geo.face_mesh[face]
    if "instance" in maps:
        out.instance.reshape(-1)[idx] = mesh
    if "face" in maps:
        out.face.reshape(-1)[idx] = face - geo.face_offset[mesh]
    if "depth" in maps:
        out.depth.reshape(-1)[idx] = t  # direction z = 1, so the ray parameter is the hit's z
    if "xyz" in maps:
        out.xyz.reshape(-1, 3)[idx] = dirs_cam[hit] * t[:, None]
    if not maps & {"normal", "rgb"}:
        return
    w = None
    if smooth or geo.colors is not None:
        w = np.stack([1.0 - u[hit] - v[hit], u[hit], v[hit]], -1)  # embree's barycentrics
        corners = geo.faces[face]
    if smooth:
        vn = vertex_normals(geo.vertices, geo.faces) if vnormals is None else vnormals
        n = _interpolate(vn, corners, w)
        n /= np.maximum(np.sqrt(np.einsum("ij,ij->i", n, n)), 1e-20)[:, None]
    else:
        n = (_face_normals(geo.vertices, geo.faces) if face_normals is None else face_normals)[face]
    if "normal" in maps:
        out.normal.reshape(-1, 3)[idx] = n
    if "rgb" in maps:
        d = dirs[hit]
        if light is None:
            # row-wise dot products by einsum: 4x faster than (n * d).sum(-1) and a norm
            cos = np.abs(np.einsum("ij,ij->i", n, d)) / np.maximum(np.sqrt(np.einsum("ij,ij->i", d, d)), 1e-20)
            gain = 1.0
        else:
            facing = np.where((n * d).sum(-1, keepdims=True) > 0, -n, n)  # the side the ray sees
            cos, gain = np.maximum((facing * np.asarray(light[0], n.dtype)).sum(-1), 0.0), float(light[1])
        shade = (ambient + (1.0 - ambient) * cos)[:, None] * gain
        col = np.float32(GREY) if geo.colors is None else _interpolate(geo.colors, corners, w)
        out.rgb.reshape(-1, 3)[idx] = np.clip(col * shade + 0.5, 0, 255).astype(np.uint8)


def _ray_scene(vertices: np.ndarray, faces: np.ndarray, device: str, quality: str):
    """embree on the CPU; warp's BVH on a CUDA device."""
    if device == "cpu":
        from cari4d.geometry._embree import RayScene

        return RayScene(vertices, faces, quality=quality)
    if not str(device).startswith("cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda[:N]', got {device!r}")
    from cari4d.geometry._warp_rays import WarpRayScene

    return WarpRayScene(vertices, faces, device=device)


def render(camera: Camera, meshes: list[MeshInstance], smooth: bool = False, ambient: float = 0.3,
           maps=None, device: str = "cpu", light: tuple[np.ndarray, float] | None = None) -> RenderOutput:
    """Render camera-frame meshes into one frame with mutual occlusion -> RenderOutput with B = 1.

    ``smooth`` interpolates area-weighted vertex normals (normals and shading) instead of face
    normals; ``ambient`` is the shading floor (fraction of the vertex colour on grazing surfaces);
    ``maps`` (a subset of ``MAPS``, None = all) skips the maps not asked for (left as background);
    ``device="cuda"`` casts the rays with warp on the GPU (embree on the CPU otherwise);
    ``light`` (camera-frame unit direction towards a directional light, intensity) replaces the
    default light at the camera.
    """
    return render_views([View(camera)], meshes, smooth, ambient, maps, device, light)[0]


@dataclass(frozen=True)
class View:
    """A camera looking at the meshes: ``R``, ``t`` map the meshes' frame into the camera's
    (X' = R X + t; None = the meshes are in its frame); ``colors`` (V, 3) replaces the vertex
    colours of the meshes concatenated in order (None = their own)."""

    camera: Camera
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    colors: np.ndarray | None = None

    def moved(self, vertices: np.ndarray) -> np.ndarray:
        return vertices if self.R is None else vertices @ np.asarray(self.R, np.float32).T + np.float32(self.t)


def render_views(views: list[View], meshes: list[MeshInstance], smooth: bool = False, ambient: float = 0.3,
                 maps=None, device: str = "cpu", light: tuple[np.ndarray, float] | None = None) -> list[RenderOutput]:
    """Render the same meshes from several cameras -> one RenderOutput (B = 1) per view.

    The views share one BVH and one set of vertex normals (each view's rays are moved into the
    meshes' frame): a second view of a 14 k-vertex body costs its rays, not another build.
    Arguments as in :func:`render`; ``light`` is in the meshes' frame.
    """
    maps = _check_maps(maps)
    geo = _Geometry.from_meshes(meshes)
    outs = [_empty(1, v.camera.height, v.camera.width) for v in views]
    if len(geo.faces) == 0:
        return outs
    covered = [_covered_pixels(v.camera, v.moved(geo.vertices), geo.faces) for v in views]
    # Faces that no view's pixel centre can hit are left out of the BVH (on a body at 640 x 480,
    # about half its faces, and the BVH build costs more than the rays).
    kept = np.flatnonzero(np.logical_or.reduce([faces_kept for _, faces_kept in covered]))
    # A per-frame BVH serves few rays: the fast (Morton) build wins over a better-traced tree.
    scene = _ray_scene(geo.vertices, geo.faces[kept], device, quality="low")
    vnormals = None
    if smooth and maps & {"normal", "rgb"}:  # per mesh: meshes share no vertex, so this is the same sum
        vnormals = np.concatenate([vertex_normals(m.vertices, m.faces) if m.normals is None else m.normals
                                   for m in meshes]).astype(np.float32)
    for view, out, (sel, _) in zip(views, outs, covered):
        dirs_cam = _rays(view.camera)[sel]
        origins, dirs = np.zeros_like(dirs_cam), dirs_cam
        if view.R is not None:
            # Meshes' frame: origin -R^T t, direction R^T d (a rigid map keeps the ray parameter t).
            R = np.asarray(view.R, np.float32)
            origins, dirs = np.broadcast_to(-(R.T @ np.float32(view.t)), dirs.shape), dirs_cam @ R
        face, t, u, v = scene.first_hit(origins, dirs)
        face = np.where(face >= 0, kept[face.clip(0)], -1)
        g = geo if view.colors is None else replace(geo, colors=np.asarray(view.colors, np.float32))
        _fill(out, sel, g, face, t, u, v, dirs, dirs_cam, smooth, ambient, maps, light, vnormals=vnormals)
        if view.R is not None and "normal" in maps:
            out.normal = out.normal @ np.asarray(view.R, np.float32).T
    return outs


def render_frames(camera: Camera, frames: list[list[MeshInstance]], smooth: bool = False,
                  ambient: float = 0.3, maps=None, device: str = "cpu") -> RenderOutput:
    """Render a batch of frames (each a list of camera-frame meshes) -> RenderOutput with B = len(frames)."""
    if not frames:
        return _empty(0, camera.height, camera.width)
    return RenderOutput.concatenate([render(camera, f, smooth, ambient, maps, device) for f in frames])


def render_object_poses(camera: Camera, vertices: np.ndarray, faces: np.ndarray, poses: np.ndarray,
                        vertex_colors: np.ndarray | None = None, smooth: bool = False,
                        ambient: float = 0.3, maps=None, device: str = "cpu",
                        max_rays: int = 4_000_000) -> RenderOutput:
    """Render one object (vertices (V, 3) in the object frame, faces (F, 3)) under K pose hypotheses
    ``poses`` (K, 4, 4) object->camera -> RenderOutput with B = K (instance 0 = the object).

    One BVH in the object frame; each pose's pixel rays are moved into the object frame by the
    inverse pose and all K*H*W rays are cast at once. ``maps``: as in :func:`render`; asking only
    for ``("instance",)`` or ``("instance", "depth")`` is the fast path for hypothesis scoring.
    ``max_rays`` caps the rays cast per call to embree (poses are processed in chunks).
    """
    maps = _check_maps(maps)
    poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    K, H, W = len(poses), camera.height, camera.width
    geo = _Geometry.from_meshes([MeshInstance(vertices, faces, vertex_colors)])
    out = _empty(K, H, W, maps)
    if K == 0 or len(geo.faces) == 0:
        return out
    R, tr = poses[:, :3, :3], poses[:, :3, 3]
    box = _box_corners(geo.vertices.min(0).astype(np.float64), geo.vertices.max(0).astype(np.float64))
    windows = _pixel_window(camera, np.einsum("kij,cj->kci", R, box) + tr[:, None])
    # Object frame: origin -R^T t, direction R^T d (a rigid map keeps the ray parameter t).
    R32 = R.astype(np.float32)
    origins_k = -np.einsum("kji,kj->ki", R, tr).astype(np.float32)
    scene, normals = _OBJECTS.prepared(geo, device, normals=not smooth and bool(maps & {"normal", "rgb"}))
    chunk = max(1, max_rays // (H * W))  # bounds the (chunk, H*W, 3) ray arrays
    for k0 in range(0, K, chunk):
        k_idx, pix, dirs = _window_rays(camera, windows[k0:k0 + chunk], R32[k0:k0 + chunk])
        k_idx += k0
        face, t, u, v = scene.first_hit(origins_k[k_idx], dirs)
        dirs_cam = _rays(camera)[pix] if "xyz" in maps else None  # a gather the other maps do not need
        _fill(out, k_idx * (H * W) + pix, geo, face, t, u, v, dirs, dirs_cam, smooth, ambient, maps,
              face_normals=normals)
    if "normal" in maps:
        out.normal = np.matmul(out.normal.reshape(K, H * W, 3), R32.transpose(0, 2, 1)).reshape(K, H, W, 3)
    return out
