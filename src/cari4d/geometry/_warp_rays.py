"""First-hit ray casting with warp (``mesh_query_ray``), the renderer's path on CUDA devices.

Same interface as ``_embree.RayScene``; on the CPU it is correct but much slower than embree, so the
renderer uses it only for ``device="cuda..."`` (tests run it on the CPU at small sizes).
"""

from __future__ import annotations

import functools

import numpy as np


@functools.cache
def _kernel():
    from cari4d.geometry.mesh_query import _warp

    wp = _warp()

    @wp.kernel
    def first_hit(mesh: wp.uint64, origins: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3),
                  face: wp.array(dtype=wp.int32), t: wp.array(dtype=wp.float32),
                  uv: wp.array(dtype=wp.vec2)):
        i = wp.tid()
        q = wp.mesh_query_ray(mesh, origins[i], dirs[i], 1.0e30)
        if q.result and q.t > 0.0:
            face[i] = q.face
            t[i] = q.t
            uv[i] = wp.vec2(q.u, q.v)
        else:
            face[i] = -1
            t[i] = 0.0
            uv[i] = wp.vec2(0.0, 0.0)

    return first_hit


class WarpRayScene:
    """A warp BVH over one triangle soup (vertices (V, 3), faces (F, 3)) on ``device``."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, device: str = "cuda"):
        from cari4d.geometry.mesh_query import _warp

        wp = _warp()
        self.device = device
        f = np.ascontiguousarray(faces, np.int32).reshape(-1, 3)
        self.num_faces = len(f)
        if self.num_faces:
            self._mesh = wp.Mesh(points=wp.array(np.ascontiguousarray(vertices, np.float32).reshape(-1, 3),
                                                 dtype=wp.vec3, device=device),
                                 indices=wp.array(f.ravel(), dtype=wp.int32, device=device))

    def first_hit(self, origins: np.ndarray, directions: np.ndarray):
        """As ``_embree.RayScene.first_hit``: (face, t, u, v) with hit = (1-u-v) p0 + u p1 + v p2."""
        from cari4d.geometry.mesh_query import _warp

        wp = _warp()
        o = np.ascontiguousarray(origins, np.float32).reshape(-1, 3)
        d = np.ascontiguousarray(directions, np.float32).reshape(-1, 3)
        n = len(d)
        if n == 0 or self.num_faces == 0:
            z = np.zeros(n, np.float32)
            return np.full(n, -1, np.int32), z, z, z
        face = wp.empty(n, dtype=wp.int32, device=self.device)
        t = wp.empty(n, dtype=wp.float32, device=self.device)
        uv = wp.empty(n, dtype=wp.vec2, device=self.device)
        wp.launch(_kernel(), dim=n, device=self.device,
                  inputs=[self._mesh.id, wp.array(o, dtype=wp.vec3, device=self.device),
                          wp.array(d, dtype=wp.vec3, device=self.device)], outputs=[face, t, uv])
        uv = uv.numpy()
        # warp: hit = u p0 + v p1 + (1 - u - v) p2; embree's convention weights p1 by u and p2 by v.
        return face.numpy(), t.numpy(), uv[:, 1].copy(), (1.0 - uv[:, 0] - uv[:, 1]).astype(np.float32)
