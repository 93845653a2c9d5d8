"""scene.glb: the body and the object moving over time, as one binary glTF 2.0 file.

Layout (glTF is y-up with the camera looking along -z; our camera frame is OpenCV, y down, z
forward): a root node ``cari4d`` rotated 180 degrees about x holds everything in camera-frame
coordinates, so the input camera sits at the origin looking along -z of the glTF world.

- ``object``: one mesh in the object frame; the node's translation/rotation are animated with the
  object pose (STEP interpolation, the same keyframes as the body's weights).
- ``body``: one node with one mesh whose shape changes over time through glTF morph targets. The
  base positions are the first kept frame's vertices; kept frame k (k >= 1) is morph target k - 1,
  holding POSITION deltas (frame k minus the base, float32). A ``weights`` channel (STEP, one
  keyframe per kept frame) sets exactly one weight to 1 from that frame's time on (all 0 at the
  first frame), so ``base + target`` is the frame's mesh. The mesh's default weights are 0 (viewers
  that do not play animations show the first frame); ``mesh.extras.targetNames`` names the
  targets ``frame_NNNNNN`` (three.js's morph target names, Blender's shape key names). No body
  node when the body is the arm-only stand-in (no frame with a detected person).
- ``camera``: the input camera (perspective, its vertical field of view).

When the result has the camera's motion (``camera_extrinsics_world``), the root holds frame 0's
camera frame instead: the object's and the body's frames are carried there, and the camera node's
translation and rotation are animated along the camera's path (a resting object stands still).

Body positions dominate the size (12 bytes per vertex per kept frame: 13 718 anny vertices make
165 kB per frame), so frames are subsampled with a stride that keeps them under ``max_mb``
(50 MB by default: about 300 anny frames at stride 1, i.e. at most about 300 morph targets). No
normals are stored: viewers compute flat normals (glTF 2.0 spec, meshes without NORMAL), which
keeps the file half the size. Deltas are stored dense and in float32: every vertex of a moving
person moves, so sparse accessors save nothing, and quantized deltas (KHR_mesh_quantization) would
cost accuracy and an extension (measurements in docs/outputs.md).
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np

from cari4d.core.files import atomic_write_bytes
from cari4d.core.types import HOITrack
from cari4d.viz._common import HUMAN_COLOR, body_is_stand_in, frame_times, object_colors

_FLOAT, _UINT, _UBYTE = 5126, 5125, 5121
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_GLB_MAGIC, _JSON_CHUNK, _BIN_CHUNK = 0x46546C67, 0x4E4F534A, 0x004E4942
_ROOT_ROTATION = [1.0, 0.0, 0.0, 0.0]  # quaternion (x, y, z, w): 180 degrees about x


class _Builder:
    """Accumulates buffer views and accessors into one binary buffer."""

    def __init__(self):
        self.chunks: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: np.ndarray, target: int | None = None) -> int:
        raw = np.ascontiguousarray(data).tobytes()
        entry = {"buffer": 0, "byteOffset": self.size, "byteLength": len(raw)}
        if target is not None:
            entry["target"] = target
        pad = (-len(raw)) % 4  # every view starts 4-byte aligned
        self.chunks.append(raw + b"\0" * pad)
        self.size += len(raw) + pad
        self.views.append(entry)
        return len(self.views) - 1

    def accessor(self, data: np.ndarray, type_: str, component: int, target: int | None = None,
                 normalized: bool = False, bounds: bool = True) -> int:
        data = np.asarray(data)
        n = data.shape[0]
        entry = {"bufferView": self.view(data, target), "componentType": component, "count": int(n), "type": type_}
        if normalized:
            entry["normalized"] = True
        if bounds:
            flat = data.reshape(n, -1)
            cast = float if component == _FLOAT else int
            entry["min"] = [cast(x) for x in flat.min(0)]
            entry["max"] = [cast(x) for x in flat.max(0)]
        self.accessors.append(entry)
        return len(self.accessors) - 1

    def binary(self) -> bytes:
        return b"".join(self.chunks)


def glb_stride(num_frames: int, num_body_vertices: int, max_mb: float = 50.0) -> int:
    """The smallest frame stride whose body positions fit in ``max_mb`` megabytes (at least 1)."""
    per_frame = 12.0 * num_body_vertices
    keep = max(1, int(max_mb * 1e6 // max(per_frame, 1.0)))
    return max(1, math.ceil(num_frames / keep))


def _quaternions(R: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotations -> (T, 4) unit quaternions (x, y, z, w), glTF's order and roma's."""
    import roma
    import torch

    q = roma.rotmat_to_unitquat(roma.special_procrustes(torch.as_tensor(R, dtype=torch.float64)))
    return q.numpy()


def _material(name: str, rgb) -> dict:
    r, g, b = (c / 255.0 for c in rgb)
    return {"name": name, "doubleSided": True,
            "pbrMetallicRoughness": {"baseColorFactor": [r, g, b, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.8}}


def _body_mesh(b: _Builder, track: HOITrack, picks: np.ndarray, to_world: np.ndarray | None) -> dict:
    """The body as one mesh: kept frame 0 as the base, one POSITION morph target per later kept
    frame; each kept frame's vertices carried by ``to_world`` (K, 4, 4) when given."""
    h = track.human
    idx = b.accessor(np.asarray(h.faces, np.uint32).reshape(-1), "SCALAR", _UINT, _ELEMENT_ARRAY_BUFFER, bounds=False)

    def vertices(k: int) -> np.ndarray:
        v = np.asarray(h.vertices[picks[k]], np.float64)
        return v if to_world is None else v @ to_world[k, :3, :3].T + to_world[k, :3, 3]

    base = np.asarray(vertices(0), np.float32)
    prim = {"attributes": {"POSITION": b.accessor(base, "VEC3", _FLOAT, _ARRAY_BUFFER)}, "indices": idx, "material": 1}
    mesh = {"name": "body", "primitives": [prim]}
    if len(picks) > 1:
        # Deltas in float32 (12 bytes per vertex, as absolute positions would be): base + delta
        # is within one float32 rounding (about 1e-7 m) of the frame's vertices.
        prim["targets"] = [{"POSITION": b.accessor(np.asarray(vertices(k), np.float32) - base, "VEC3", _FLOAT,
                                                   _ARRAY_BUFFER)} for k in range(1, len(picks))]
        mesh["weights"] = [0.0] * (len(picks) - 1)
        # Target names: three.js's morphTargetDictionary and Blender's shape key names.
        mesh["extras"] = {"targetNames": [f"frame_{int(track.frames[i]):06d}" for i in picks[1:]]}
    return mesh


def _one_hot_weights(num_keys: int) -> np.ndarray:
    """(num_keys * (num_keys - 1),) STEP weights: key 0 all zero (the base), key k target k - 1 at 1."""
    w = np.zeros((num_keys, num_keys - 1), np.float32)
    w[np.arange(1, num_keys), np.arange(num_keys - 1)] = 1.0
    return w.reshape(-1)


def build_gltf(track: HOITrack, fps: float, stride: int = 1, yfov: float | None = None,
               aspect: float | None = None) -> tuple[dict, bytes]:
    """The glTF JSON dict and binary buffer of the animated scene (frames 0, stride, ...)."""
    b = _Builder()
    picks = np.arange(0, track.num_frames, max(1, int(stride)))
    times = frame_times(track, fps)[picks].astype(np.float32)
    o = track.object
    to_world = track.camera_to_world()
    to_world = None if to_world is None else to_world[picks]

    # Object: one mesh, vertex colours when it has them (multiplied by a white base colour).
    o_pos = b.accessor(np.asarray(o.vertices, np.float32), "VEC3", _FLOAT, _ARRAY_BUFFER)
    o_idx = b.accessor(np.asarray(o.faces, np.uint32).reshape(-1), "SCALAR", _UINT, _ELEMENT_ARRAY_BUFFER, bounds=False)
    # RGBA: vertex attribute elements must be 4-byte aligned, which RGB bytes are not.
    rgba = np.concatenate([object_colors(track), np.full((len(o.vertices), 1), 255, np.uint8)], 1)
    o_col = b.accessor(rgba, "VEC4", _UBYTE, _ARRAY_BUFFER, normalized=True, bounds=False)
    materials = [_material("object", (255, 255, 255))]
    meshes = [{"name": "object", "primitives": [
        {"attributes": {"POSITION": o_pos, "COLOR_0": o_col}, "indices": o_idx, "material": 0}]}]
    body = not body_is_stand_in(track)  # the arm-only stand-in body is not drawn
    if body:  # mesh 1, material 1
        materials.append(_material("body", HUMAN_COLOR))
        meshes.append(_body_mesh(b, track, picks, to_world))

    nodes: list[dict] = [{"name": "cari4d", "rotation": _ROOT_ROTATION, "children": []}]
    pose = o.pose[picks] if to_world is None else to_world @ o.pose[picks]
    quat = _quaternions(pose[:, :3, :3]).astype(np.float32)
    trans = np.asarray(pose[:, :3, 3], np.float32)
    nodes.append({"name": "object", "mesh": 0, "translation": [float(x) for x in trans[0]],
                  "rotation": [float(x) for x in quat[0]]})
    if body:
        nodes.append({"name": "body", "mesh": 1})
    cameras = []
    if yfov is not None:
        cameras.append({"type": "perspective", "name": "input_camera",
                        "perspective": {"yfov": float(yfov), "aspectRatio": float(aspect), "znear": 0.05}})
        # glTF cameras look along their -z with +y up; in the OpenCV-coordinate root that is a
        # 180 degree turn about x.
        nodes.append({"name": "camera", "camera": 0, "rotation": _ROOT_ROTATION})
    nodes[0]["children"] = list(range(1, len(nodes)))

    t_all = b.accessor(times, "SCALAR", _FLOAT)
    outputs = [(1, "translation", b.accessor(trans, "VEC3", _FLOAT, bounds=False)),
               (1, "rotation", b.accessor(quat, "VEC4", _FLOAT, bounds=False))]
    if body and len(picks) > 1:  # one keyframe per kept frame, one-hot weights (all zero at the base frame)
        outputs.append((2, "weights", b.accessor(_one_hot_weights(len(picks)), "SCALAR", _FLOAT, bounds=False)))
    if cameras and to_world is not None:  # the camera's path; its glTF axes turned as above
        cam_R = to_world[:, :3, :3] @ np.diag([1.0, -1.0, -1.0])
        cam_node = len(nodes) - 1
        nodes[cam_node].update(translation=[float(x) for x in to_world[0, :3, 3]],
                               rotation=[float(x) for x in _quaternions(cam_R[:1])[0]])
        outputs += [(cam_node, "translation", b.accessor(np.asarray(to_world[:, :3, 3], np.float32), "VEC3", _FLOAT,
                                                         bounds=False)),
                    (cam_node, "rotation", b.accessor(_quaternions(cam_R).astype(np.float32), "VEC4", _FLOAT,
                                                      bounds=False))]
    samplers = [{"input": t_all, "output": out, "interpolation": "STEP"} for _, _, out in outputs]
    channels = [{"sampler": k, "target": {"node": node, "path": path}} for k, (node, path, _) in enumerate(outputs)]

    binary = b.binary()
    gltf = {
        "asset": {"version": "2.0", "generator": "cari4d"},
        "scene": 0, "scenes": [{"name": "cari4d", "nodes": [0]}],
        "nodes": nodes, "meshes": meshes, "materials": materials,
        "accessors": b.accessors, "bufferViews": b.views, "buffers": [{"byteLength": len(binary)}],
        "animations": [{"name": "track", "samplers": samplers, "channels": channels}],
    }
    if cameras:
        gltf["cameras"] = cameras
    return gltf, binary


def glb_bytes(gltf: dict, binary: bytes) -> bytes:
    """Pack a glTF dict and its buffer into the GLB container (12-byte header, JSON and BIN chunks)."""
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * ((-len(js)) % 4)  # the JSON chunk is padded with spaces, BIN with zeros
    binary = binary + b"\0" * ((-len(binary)) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return b"".join([struct.pack("<III", _GLB_MAGIC, 2, total), struct.pack("<II", len(js), _JSON_CHUNK), js,
                     struct.pack("<II", len(binary), _BIN_CHUNK), binary])


def read_glb(path: str | Path) -> tuple[dict, bytes]:
    """The JSON dict and the binary chunk of a GLB file."""
    data = Path(path).read_bytes()
    magic, version, total = struct.unpack_from("<III", data, 0)
    if magic != _GLB_MAGIC or version != 2 or total != len(data):
        raise ValueError(f"{path} is not a glTF 2.0 binary file")
    jlen, _ = struct.unpack_from("<II", data, 12)
    gltf = json.loads(data[20 : 20 + jlen])
    blen, _ = struct.unpack_from("<II", data, 20 + jlen)
    return gltf, data[28 + jlen : 28 + jlen + blen]


def write_animated_glb(track: HOITrack, path: str | Path, fps: float = 30.0, stride: int | None = None,
                       max_mb: float = 50.0, camera=None) -> Path:
    """Write scene.glb (layout in the module docstring) atomically and return its path.

    ``stride=None`` picks the smallest stride that keeps the body positions (base and morph
    target deltas) under ``max_mb`` MB (`glb_stride`); ``fps`` maps frame indices to animation seconds; ``camera`` (a Camera) adds the
    input camera to the scene.
    """
    if stride is None:
        stride = glb_stride(track.num_frames, track.human.vertices.shape[1], max_mb)
    yfov = aspect = None
    if camera is not None:
        yfov, aspect = 2.0 * math.atan(0.5 * camera.height / camera.fy), camera.width / camera.height
    gltf, binary = build_gltf(track, fps, stride, yfov, aspect)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, glb_bytes(gltf, binary))
    return path
