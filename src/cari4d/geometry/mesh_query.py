"""Closest points and signed distances from points to triangle meshes (warp BVH queries).

The BVH query (which face is closest, and where on it) runs in warp without gradients; the closest
point is then recomputed from the mesh vertices with torch, so gradients reach both the query
points and the mesh vertices (the face choice is piecewise constant, as for any mesh distance).
Signs come from the closest face's pseudo-normal (``sign="normal"``, needs a consistently wound
watertight mesh) or the generalised winding number (``sign="winding"``, robust to holes, slower).
"""

from __future__ import annotations

import functools

import numpy as np

from cari4d.core.console import quiet_native_stderr

_SIGNS = ("normal", "winding")


@functools.cache
def _warp():
    """warp, initialised once without its start-up banner."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    if hasattr(wp.config, "quiet"):  # older warp releases
        wp.config.quiet = True
    # The native layer prints a CUDA-driver notice on CPU-only machines straight to fd 2.
    with quiet_native_stderr():
        wp.init()
    return wp


@functools.cache
def _kernels():
    wp = _warp()

    @wp.kernel
    def closest_normal(mesh: wp.uint64, pts: wp.array(dtype=wp.vec3), max_dist: float,
                       face: wp.array(dtype=wp.int32), uv: wp.array(dtype=wp.vec2),
                       sign: wp.array(dtype=wp.float32)):
        i = wp.tid()
        q = wp.mesh_query_point_sign_normal(mesh, pts[i], max_dist)
        if q.result:
            face[i] = q.face
            uv[i] = wp.vec2(q.u, q.v)
            sign[i] = q.sign
        else:
            face[i] = -1

    @wp.kernel
    def closest_winding(mesh: wp.uint64, pts: wp.array(dtype=wp.vec3), max_dist: float,
                        face: wp.array(dtype=wp.int32), uv: wp.array(dtype=wp.vec2),
                        sign: wp.array(dtype=wp.float32)):
        i = wp.tid()
        q = wp.mesh_query_point_sign_winding_number(mesh, pts[i], max_dist, 2.0, 0.5)
        if q.result:
            face[i] = q.face
            uv[i] = wp.vec2(q.u, q.v)
            sign[i] = q.sign
        else:
            face[i] = -1

    return {"normal": closest_normal, "winding": closest_winding}


class MeshIndex:
    """A warp BVH over one triangle topology whose vertex positions can be updated (refit).

    vertices (V, 3), faces (F, 3). ``query(points (N, 3)) -> (face_idx (N,), bary (N, 3), sign (N,))``
    with ``closest = sum_k bary[:, k] * vertices[faces[face_idx, k]]`` and sign -1 inside, +1 outside.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, sign: str = "normal",
                 device: str = "cpu"):
        if sign not in _SIGNS:
            raise ValueError(f"sign must be one of {_SIGNS}, got {sign!r}")
        wp = _warp()
        self.faces = np.ascontiguousarray(faces, np.int32).reshape(-1, 3)
        self.sign_method, self.device = sign, device
        self._points = wp.array(np.ascontiguousarray(vertices, np.float32), dtype=wp.vec3, device=device)
        self._mesh = wp.Mesh(points=self._points, indices=wp.array(self.faces.ravel(), dtype=wp.int32, device=device),
                             support_winding_number=(sign == "winding"))

    def update(self, vertices: np.ndarray) -> None:
        """Move the vertices (same topology) and refit the BVH, cheaper than a rebuild."""
        self._points.assign(np.ascontiguousarray(vertices, np.float32))
        self._mesh.refit()

    def query(self, points: np.ndarray, max_dist: float = 1.0e6):
        wp = _warp()
        pts = np.ascontiguousarray(points, np.float32).reshape(-1, 3)
        n = len(pts)
        face = wp.empty(n, dtype=wp.int32, device=self.device)
        uv = wp.empty(n, dtype=wp.vec2, device=self.device)
        sign = wp.empty(n, dtype=wp.float32, device=self.device)
        wp.launch(_kernels()[self.sign_method], dim=n,
                  inputs=[self._mesh.id, wp.array(pts, dtype=wp.vec3, device=self.device), float(max_dist)],
                  outputs=[face, uv, sign], device=self.device)
        face, uv, sign = face.numpy().astype(np.int64), uv.numpy().astype(np.float64), sign.numpy()
        if (face < 0).any():
            raise ValueError(f"{int((face < 0).sum())} points are farther than max_dist={max_dist} from the mesh")
        # warp's (u, v) weight vertices 0 and 1 of the face; 1 - u - v weights vertex 2.
        bary = np.stack([uv[:, 0], uv[:, 1], 1.0 - uv[:, 0] - uv[:, 1]], -1)
        return face, bary, np.where(sign < 0, -1.0, 1.0)


def closest_points(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    """(N, 3) points, mesh (V, 3), (F, 3) -> ``(closest (N, 3), face_idx (N,), dist (N,))`` (numpy).

    ``dist`` is the unsigned Euclidean distance to the closest surface point.
    """
    from cari4d.geometry.sampling import points_from_barycentric

    points = np.asarray(points, np.float64).reshape(-1, 3)
    face, bary, _ = MeshIndex(vertices, faces).query(points)
    closest = points_from_barycentric(np.asarray(vertices, np.float64), faces, face, bary)
    return closest, face, np.linalg.norm(points - closest, axis=-1)


def signed_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                    sign: str = "normal") -> np.ndarray:
    """(N, 3) points -> (N,) signed distance to the mesh (V, 3), (F, 3): negative inside.

    The sign needs a watertight mesh; ``sign="winding"`` tolerates small holes.
    """
    from cari4d.geometry.sampling import points_from_barycentric

    points = np.asarray(points, np.float64).reshape(-1, 3)
    face, bary, s = MeshIndex(vertices, faces, sign=sign).query(points)
    closest = points_from_barycentric(np.asarray(vertices, np.float64), faces, face, bary)
    return s * np.linalg.norm(points - closest, axis=-1)


def _closest_torch(points, vertices, faces, sign: str, index: "MeshIndex | None" = None):
    """Shared core of the torch queries: (B, N, 3), (B, V, 3) -> (closest (B, N, 3), sign (B, N))."""
    import torch

    B, N = points.shape[0], points.shape[1]
    p_np, v_np = points.detach().cpu().numpy(), vertices.detach().cpu().numpy()
    fresh = index is None
    if fresh:
        index = MeshIndex(v_np[0], faces, sign=sign)
    face = np.empty((B, N), np.int64)
    bary = np.empty((B, N, 3))
    sgn = np.empty((B, N))
    for b in range(B):  # one refit per frame: the topology is shared
        if b or not fresh:
            index.update(v_np[b])
        face[b], bary[b], sgn[b] = index.query(p_np[b])
    dev = vertices.device
    corner = torch.as_tensor(index.faces, dtype=torch.long, device=dev)[torch.as_tensor(face, device=dev)]
    tri = vertices[torch.arange(B, device=dev)[:, None, None], corner]  # (B, N, 3 corners, 3)
    w = torch.as_tensor(bary, dtype=vertices.dtype, device=dev)
    closest = (tri * w[..., None]).sum(-2)
    return closest, torch.as_tensor(sgn, dtype=points.dtype, device=points.device)


def _safe_norm(x, eps: float = 1e-12):
    # sqrt'(0) is infinite; on-surface points would otherwise give NaN gradients.
    return (x * x).sum(-1).clamp(min=eps * eps).sqrt()


def closest_points_torch(points, vertices, faces, index: MeshIndex | None = None):
    """(B, N, 3), (B, V, 3), faces (F, 3) -> ``(closest (B, N, 3), dist (B, N))`` differentiable in
    ``points`` and ``vertices``. ``index``: a MeshIndex of this topology to reuse across calls."""
    closest, _ = _closest_torch(points, vertices, faces, "normal", index)
    return closest, _safe_norm(points - closest)


def signed_distance_torch(points, vertices, faces, sign: str = "normal", index: MeshIndex | None = None):
    """(B, N, 3) points, (B, V, 3) vertices per frame, faces (F, 3) -> (B, N) signed distance,
    negative inside, differentiable with respect to ``points`` and ``vertices``.

    Unbatched (N, 3) / (V, 3) inputs give (N,). ``index``: a MeshIndex built once for this topology
    (and sign method) and reused across optimisation steps, saving the BVH build per call.
    """
    squeeze = points.ndim == 2
    if squeeze:
        points, vertices = points[None], vertices[None]
    if vertices.shape[0] != points.shape[0]:
        vertices = vertices.expand(points.shape[0], -1, -1)
    closest, s = _closest_torch(points, vertices, faces, sign if index is None else index.sign_method, index)
    d = s * _safe_norm(points - closest.to(points.dtype))
    return d[0] if squeeze else d
