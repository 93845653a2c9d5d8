"""First-hit ray casting with embree (the embreex bindings that trimesh uses).

embreex's ``TriangleMesh`` copies vertices and indices element by element (~0.3 us each, ~15 ms
for a 14 k-vertex body), about four times the cost of embree's own BVH build. Where the embreex
build in use has the scene layout this module was written against (checked at run time), the
geometry buffers are filled with one ``memmove`` each through embree's C API (ctypes) instead;
otherwise the plain embreex path is used. Ray casting always goes through ``EmbreeScene.run``.
"""

from __future__ import annotations

import ctypes
import functools
import glob
import os

import numpy as np

_TRIANGLE, _INDEX, _VERTEX = 0, 0, 1
_FORMAT_UINT3, _FORMAT_FLOAT3 = 0x5003, 0x9003
_QUALITY = {"low": 0, "medium": 1, "high": 2}


@functools.cache
def _device():
    import embreex.rtcore as rtc

    return rtc.EmbreeDevice()


@functools.cache
def _fast_api():
    """(libembree, RTCDevice pointer) when the direct buffer path is safe, else None."""
    try:
        import embreex
        import embreex.rtcore_scene as rs

        libs = glob.glob(os.path.join(os.path.dirname(embreex.__file__), os.pardir, "embreex.libs", "libembree4*"))
        if not libs:
            return None
        lib = ctypes.CDLL(libs[0])
        vp = ctypes.c_void_p
        lib.rtcGetSceneDevice.restype, lib.rtcGetSceneDevice.argtypes = vp, [vp]
        lib.rtcReleaseDevice.argtypes = [vp]
        lib.rtcNewGeometry.restype, lib.rtcNewGeometry.argtypes = vp, [vp, ctypes.c_int]
        lib.rtcSetNewGeometryBuffer.restype = vp
        lib.rtcSetNewGeometryBuffer.argtypes = [vp, ctypes.c_int, ctypes.c_uint, ctypes.c_int, ctypes.c_size_t,
                                                ctypes.c_size_t]
        lib.rtcCommitGeometry.argtypes = [vp]
        lib.rtcAttachGeometry.restype, lib.rtcAttachGeometry.argtypes = ctypes.c_uint, [vp, vp]
        lib.rtcReleaseGeometry.argtypes = [vp]
        lib.rtcSetSceneBuildQuality.argtypes = [vp, ctypes.c_int]
        lib.rtcSetGeometryBuildQuality.argtypes = [vp, ctypes.c_int]
        dev = _device()
        probe = rs.EmbreeScene(dev)
        device_ptr = _check_layout(lib, probe, dev)
        return None if device_ptr is None else (lib, device_ptr)
    except (OSError, AttributeError, ImportError):
        return None


def _scene_words(scene):
    # cdef class EmbreeScene {PyObject_HEAD; RTCScene scene_i; int is_committed; EmbreeDevice device}
    return (ctypes.c_uint64 * 5).from_address(id(scene))


def _check_layout(lib, scene, dev):
    """RTCDevice pointer if ``scene`` has the expected struct layout, else None."""
    if type(scene).__basicsize__ != 40:
        return None
    w = _scene_words(scene)
    if w[4] != id(dev) or w[3] != 0 or w[2] == 0:
        return None
    device_ptr = lib.rtcGetSceneDevice(ctypes.c_void_p(w[2]))
    if not device_ptr:
        return None
    lib.rtcReleaseDevice(device_ptr)  # rtcGetSceneDevice retains; the EmbreeDevice object keeps it alive
    if (ctypes.c_uint64 * 3).from_address(id(dev))[2] != device_ptr:
        return None
    return device_ptr


class RayScene:
    """An embree scene over one triangle soup (vertices (V, 3), faces (F, 3)) for first-hit queries.

    ``quality``: embree's BVH build quality ("low" builds fastest; applies to the direct path).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, fast: bool = True, quality: str = "medium"):
        import embreex.rtcore_scene as rs

        if quality not in _QUALITY:
            raise ValueError(f"quality must be one of {sorted(_QUALITY)}, got {quality!r}")
        v = np.ascontiguousarray(vertices, np.float32).reshape(-1, 3)
        f = np.ascontiguousarray(faces, np.int32).reshape(-1, 3)
        self.num_faces = len(f)
        self._scene = rs.EmbreeScene(_device())
        api = _fast_api() if fast else None
        if api is None:
            import embreex.mesh_construction as mc

            mc.TriangleMesh(self._scene, v, f)
        else:
            self._attach(api, v, f, _QUALITY[quality])
            # "low" (Morton) builds several times faster and traces a little slower: better for
            # a BVH that serves one frame of rays.
            api[0].rtcSetSceneBuildQuality(ctypes.c_void_p(_scene_words(self._scene)[2]), _QUALITY[quality])

    def _attach(self, api, v, f, quality: int):
        lib, device_ptr = api
        geom = lib.rtcNewGeometry(device_ptr, _TRIANGLE)
        vbuf = lib.rtcSetNewGeometryBuffer(geom, _VERTEX, 0, _FORMAT_FLOAT3, 12, len(v))
        ibuf = lib.rtcSetNewGeometryBuffer(geom, _INDEX, 0, _FORMAT_UINT3, 12, len(f))
        ctypes.memmove(vbuf, v.ctypes.data, v.nbytes)
        ctypes.memmove(ibuf, f.ctypes.data, f.nbytes)
        # The geometry's own BVH follows its build quality, not the scene's: without this a "low"
        # scene still built its triangles at medium quality (7.5 against 2.4 ms for a 17 k-face
        # body and object; tracing the low-quality tree costs 10 % more).
        lib.rtcSetGeometryBuildQuality(geom, quality)
        lib.rtcCommitGeometry(geom)
        lib.rtcAttachGeometry(ctypes.c_void_p(_scene_words(self._scene)[2]), geom)
        lib.rtcReleaseGeometry(geom)  # the scene holds its own reference

    def first_hit(self, origins: np.ndarray, directions: np.ndarray):
        """(R, 3) origins and (R, 3) directions (not necessarily unit) ->
        ``(face (R,) int32, -1 = miss; t (R,) float32 in units of the direction; u, v (R,) float32)``
        with the hit at ``origin + t * direction = (1 - u - v) p0 + u p1 + v p2``."""
        o = np.ascontiguousarray(origins, np.float32).reshape(-1, 3)
        d = np.ascontiguousarray(directions, np.float32).reshape(-1, 3)
        if len(d) == 0:
            e = np.empty(0, np.float32)
            return np.empty(0, np.int32), e, e, e
        if self.num_faces == 0:
            z = np.zeros(len(d), np.float32)
            return np.full(len(d), -1, np.int32), z, z, z
        r = self._scene.run(o, d, output=1)
        face = np.where(r["geomID"] >= 0, r["primID"], -1).astype(np.int32)
        return face, r["tfar"], r["u"], r["v"]
