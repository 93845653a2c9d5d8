"""CPU renderer: instance masks, depth, xyz, normals and shaded RGB by embree ray casting.

One ray per pixel centre (``Camera.pixel_rays``), so what is drawn in pixel (u, v) is exactly what
``Camera.project`` sends there: a surface point projecting to (u, v) is drawn in pixel
(round(u), round(v)). Depth is the z of the hit point (not the ray length). Several meshes in one
frame are concatenated into one BVH (mutual occlusion for free) and ``instance`` maps each pixel
back to its mesh. Pose hypotheses of one object share one BVH in the object frame: the rays are
moved by each inverse pose and all K*H*W rays are cast at once. Only pixels inside the projected
bounding box of the geometry are cast (exact: a mesh in front of the camera projects inside the
projection of its bounding box). ROI rendering: pass ``camera.crop(roi, out_size)``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from cari4d.types import Camera

GREY = (180, 180, 180)


@dataclass
class MeshInstance:
    """A mesh to render. vertices (V, 3) in the camera frame (metres), faces (F, 3),
    vertex_colors (V, 3) uint8 or None (grey)."""

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None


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


def _empty(B: int, H: int, W: int) -> RenderOutput:
    return RenderOutput(
        np.full((B, H, W), -1, np.int16), np.zeros((B, H, W), np.float32), np.zeros((B, H, W, 3), np.float32),
        np.zeros((B, H, W, 3), np.float32), np.zeros((B, H, W, 3), np.uint8), np.full((B, H, W), -1, np.int32),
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


def _window_mask(camera: Camera, win: np.ndarray) -> np.ndarray:
    """(K, 4) pixel windows -> (K, H*W) bool."""
    u = np.arange(camera.width)
    v = np.arange(camera.height)
    mu = (u >= win[:, 0:1]) & (u < win[:, 2:3])  # (K, W)
    mv = (v >= win[:, 1:2]) & (v < win[:, 3:4])  # (K, H)
    return (mv[:, :, None] & mu[:, None, :]).reshape(len(win), -1)


def _face_normals(tri: np.ndarray) -> np.ndarray:
    """(..., 3, 3) triangles -> (..., 3) unit normals, right-handed in the vertex order."""
    n = np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-20)


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3), (F, 3) -> (V, 3) area-weighted unit vertex normals."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area: area weighting
    vn = np.stack([np.bincount(faces.ravel(), np.repeat(fn[:, c], 3), minlength=len(vertices)) for c in range(3)], -1)
    return vn / np.maximum(np.linalg.norm(vn, axis=-1, keepdims=True), 1e-20)


def _shade(colors: np.ndarray, normal: np.ndarray, view_dir: np.ndarray, ambient: float) -> np.ndarray:
    """Lambert with a light at the camera. colors (N, 3) float, normal (N, 3), view_dir (N, 3) camera->point."""
    cos = np.abs((normal * view_dir).sum(-1)) / np.maximum(np.linalg.norm(view_dir, axis=-1), 1e-20)
    return np.clip(colors * (ambient + (1.0 - ambient) * cos)[:, None], 0, 255).round().astype(np.uint8)


@dataclass
class _Geometry:
    """Concatenated meshes in the frame the rays are cast in."""

    vertices: np.ndarray  # (V, 3) float32
    faces: np.ndarray  # (F, 3) int64
    colors: np.ndarray  # (V, 3) float32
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
            c = np.broadcast_to(np.asarray(GREY, np.float32), v.shape) if m.vertex_colors is None \
                else np.asarray(m.vertex_colors, np.float32).reshape(-1, 3)
            if len(c) != len(v):
                raise ValueError(f"mesh {i}: {len(c)} vertex colours for {len(v)} vertices")
            vs.append(v), fs.append(f + nv), cs.append(c), ids.append(np.full(len(f), i, np.int16)), offs.append(nf)
            nv, nf = nv + len(v), nf + len(f)
        return cls(np.concatenate(vs), np.concatenate(fs), np.concatenate(cs), np.concatenate(ids),
                   np.asarray(offs, np.int64))


def _fill(out: RenderOutput, flat_idx: np.ndarray, geo: _Geometry, face: np.ndarray, t: np.ndarray,
          u: np.ndarray, v: np.ndarray, dirs_cam: np.ndarray, rot: np.ndarray | None,
          smooth: bool, ambient: float) -> None:
    """Write hits into ``out`` (flattened over B*H*W at ``flat_idx``).

    face/t/u/v from the ray cast; dirs_cam (N, 3) camera-frame directions (z = 1); rot (N, 3, 3)
    object->camera rotations for the hit rays or None when the geometry is in the camera frame.
    """
    hit = face >= 0
    idx, face, t, u, v, dirs_cam = flat_idx[hit], face[hit].astype(np.int64), t[hit], u[hit], v[hit], dirs_cam[hit]
    corners = geo.faces[face]  # (N, 3)
    w = np.stack([1.0 - u - v, u, v], -1).astype(np.float32)  # embree's barycentrics
    if smooth:
        vn = _vertex_normals(geo.vertices, geo.faces)
        n = (vn[corners] * w[..., None]).sum(1)
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-20)
    else:
        n = _face_normals(geo.vertices[corners])
    if rot is not None:
        n = np.einsum("nij,nj->ni", rot[hit], n)
    col = (geo.colors[corners] * w[..., None]).sum(1)
    mesh = geo.face_mesh[face]
    out.instance.reshape(-1)[idx] = mesh
    out.face.reshape(-1)[idx] = face - geo.face_offset[mesh]
    out.depth.reshape(-1)[idx] = t  # direction z = 1, so the ray parameter is the hit's z
    out.xyz.reshape(-1, 3)[idx] = dirs_cam * t[:, None]
    out.normal.reshape(-1, 3)[idx] = n
    out.rgb.reshape(-1, 3)[idx] = _shade(col, n, dirs_cam, ambient)


def render(camera: Camera, meshes: list[MeshInstance], smooth: bool = False, ambient: float = 0.3) -> RenderOutput:
    """Render camera-frame meshes into one frame with mutual occlusion -> RenderOutput with B = 1.

    ``smooth`` interpolates area-weighted vertex normals (normals and shading) instead of face
    normals; ``ambient`` is the shading floor (fraction of the vertex colour on grazing surfaces).
    """
    from cari4d.geometry._embree import RayScene

    geo = _Geometry.from_meshes(meshes)
    out = _empty(1, camera.height, camera.width)
    if len(geo.faces) == 0:
        return out
    box = _box_corners(geo.vertices.min(0), geo.vertices.max(0))[None].astype(np.float64)
    sel = np.flatnonzero(_window_mask(camera, _pixel_window(camera, box))[0])
    dirs = _rays(camera)[sel]
    face, t, u, v = RayScene(geo.vertices, geo.faces).first_hit(np.zeros_like(dirs), dirs)
    _fill(out, sel, geo, face, t, u, v, dirs, None, smooth, ambient)
    return out


def render_frames(camera: Camera, frames: list[list[MeshInstance]], smooth: bool = False,
                  ambient: float = 0.3) -> RenderOutput:
    """Render a batch of frames (each a list of camera-frame meshes) -> RenderOutput with B = len(frames)."""
    if not frames:
        return _empty(0, camera.height, camera.width)
    return RenderOutput.concatenate([render(camera, f, smooth, ambient) for f in frames])


def render_object_poses(camera: Camera, vertices: np.ndarray, faces: np.ndarray, poses: np.ndarray,
                        vertex_colors: np.ndarray | None = None, smooth: bool = False,
                        ambient: float = 0.3) -> RenderOutput:
    """Render one object (vertices (V, 3) in the object frame, faces (F, 3)) under K pose hypotheses
    ``poses`` (K, 4, 4) object->camera -> RenderOutput with B = K (instance 0 = the object).

    One BVH in the object frame; each pose's pixel rays are moved into the object frame by the
    inverse pose and all K*H*W rays are cast at once.
    """
    from cari4d.geometry._embree import RayScene

    poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    K, H, W = len(poses), camera.height, camera.width
    geo = _Geometry.from_meshes([MeshInstance(vertices, faces, vertex_colors)])
    out = _empty(K, H, W)
    if K == 0 or len(geo.faces) == 0:
        return out
    R, tr = poses[:, :3, :3], poses[:, :3, 3]
    box = _box_corners(geo.vertices.min(0).astype(np.float64), geo.vertices.max(0).astype(np.float64))
    box_cam = np.einsum("kij,cj->kci", R, box) + tr[:, None]
    k_idx, pix = np.nonzero(_window_mask(camera, _pixel_window(camera, box_cam)))
    dirs_cam = _rays(camera)[pix]
    Rk = R[k_idx].astype(np.float32)
    # Object frame: origin -R^T t, direction R^T d (a rigid map keeps the ray parameter t).
    origins = -np.einsum("nji,nj->ni", Rk, tr[k_idx].astype(np.float32))
    dirs = np.einsum("nji,nj->ni", Rk, dirs_cam)
    face, t, u, v = RayScene(geo.vertices, geo.faces).first_hit(origins, dirs)
    _fill(out, k_idx * (H * W) + pix, geo, face, t, u, v, dirs_cam, Rk, smooth, ambient)
    return out
