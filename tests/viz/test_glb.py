import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from cari4d.viz.glb import glb_stride, read_glb, write_animated_glb

from viz.viz_scene import make_reader, make_track

_COMPONENTS = {5126: np.float32, 5125: np.uint32, 5121: np.uint8}
_WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}


def _accessor(gltf, binary, i):
    a = gltf["accessors"][i]
    v = gltf["bufferViews"][a["bufferView"]]
    dt = np.dtype(_COMPONENTS[a["componentType"]])
    n = a["count"] * _WIDTH[a["type"]]
    arr = np.frombuffer(binary, dt, n, v["byteOffset"] + a.get("byteOffset", 0))
    return arr.reshape(a["count"], -1) if a["type"] != "SCALAR" else arr


def _step_value(times, values, t):
    """A STEP sampler's value at time t (the first value before the first key)."""
    return values[max(0, np.searchsorted(times, t, side="right") - 1)]


def _quat_to_matrix(q):
    x, y, z, w = np.asarray(q, np.float64).T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def _world_rotation(gltf, node):
    """The rotation from node ``node``'s frame to the glTF world (the file has no scale or translation
    above the animated nodes)."""
    parent = {c: i for i, n in enumerate(gltf["nodes"]) for c in n.get("children", [])}
    R = np.eye(3)
    while node is not None:
        n = gltf["nodes"][node]
        assert "scale" not in n and "matrix" not in n and ("translation" not in n or n["name"] == "object")
        R = _quat_to_matrix(n.get("rotation", [0, 0, 0, 1])) @ R
        node = parent.get(node)
    return R


def _wobbly_track(T):
    """The test scene with a body that changes shape (not only moves) from frame to frame."""
    track = make_track(T=T)
    rng = np.random.default_rng(1)
    track.human.vertices = track.human.vertices + rng.normal(0, 0.05, track.human.vertices.shape).astype(np.float32)
    return track


def _animation(gltf):
    anim = gltf["animations"][0]
    return {(gltf["nodes"][c["target"]["node"]]["name"], c["target"]["path"]): anim["samplers"][c["sampler"]]
            for c in anim["channels"]}


def test_glb_round_trip(tmp_path):
    track = _wobbly_track(5)
    cam = make_reader().camera
    path = write_animated_glb(track, tmp_path / "scene.glb", fps=10.0, stride=1, camera=cam)
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # as a normal file (mkstemp alone gives 0600)
    gltf, binary = read_glb(path)
    assert [n["name"] for n in gltf["nodes"]] == ["cari4d", "object", "body", "camera"]
    assert gltf["nodes"][0]["rotation"] == [1.0, 0.0, 0.0, 0.0]
    body = gltf["nodes"][2]
    mesh = gltf["meshes"][body["mesh"]]
    (prim,) = mesh["primitives"]
    # base = frame 0 and base + target k = frame k + 1, in the file's world (y and z flipped)
    R = _world_rotation(gltf, 2)
    np.testing.assert_allclose(R, np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    base = _accessor(gltf, binary, prim["attributes"]["POSITION"]).astype(np.float64)
    np.testing.assert_allclose(base @ R.T, track.human.vertices[0] * [1, -1, -1], atol=1e-7)
    assert len(prim["targets"]) == 4 and set(prim["targets"][0]) == {"POSITION"}
    for k, target in enumerate(prim["targets"]):
        acc = target["POSITION"]
        delta = _accessor(gltf, binary, acc)
        np.testing.assert_allclose(gltf["accessors"][acc]["min"], delta.min(0), atol=0)  # required for targets
        np.testing.assert_allclose(gltf["accessors"][acc]["max"], delta.max(0), atol=0)
        np.testing.assert_allclose((base + delta) @ R.T, track.human.vertices[k + 1] * [1, -1, -1], atol=1e-5)
        np.testing.assert_allclose(base + delta, track.human.vertices[k + 1], atol=1e-6)
    assert mesh["weights"] == [0.0] * 4  # at rest (no animation): the first frame
    assert mesh["extras"]["targetNames"] == [f"frame_{t:06d}" for t in range(1, 5)]
    faces = _accessor(gltf, binary, prim["indices"]).reshape(-1, 3)
    np.testing.assert_array_equal(faces, track.human.faces)
    np.testing.assert_allclose(_accessor(gltf, binary, gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"]),
                               track.object.vertices, atol=1e-7)
    by_path = _animation(gltf)
    assert set(by_path) == {("object", "translation"), ("object", "rotation"), ("body", "weights")}
    assert all(s["interpolation"] == "STEP" for s in by_path.values())
    # body: one keyframe per kept frame at frame / fps, one-hot weights (all zero at frame 0)
    s_w = by_path[("body", "weights")]
    np.testing.assert_allclose(_accessor(gltf, binary, s_w["input"]), np.arange(5) / 10.0, atol=1e-7)
    w = _accessor(gltf, binary, s_w["output"]).reshape(5, 4)
    np.testing.assert_array_equal(w, np.eye(5, 4, -1))
    for j in range(5):  # between keys the weights hold (STEP): frame j's shape during [t_j, t_j+1)
        np.testing.assert_array_equal(_step_value(np.arange(5) / 10.0, w, j / 10.0 + 0.05), np.eye(5, 4, -1)[j])
    # object animation (as before): translation and rotation reproduce the poses at the same times
    s_t, s_r = by_path[("object", "translation")], by_path[("object", "rotation")]
    assert s_t["input"] == s_r["input"] == s_w["input"]
    np.testing.assert_allclose(_accessor(gltf, binary, s_t["output"]), track.object.pose[:, :3, 3], atol=1e-6)
    R_obj = _quat_to_matrix(_accessor(gltf, binary, s_r["output"]))
    np.testing.assert_allclose(R_obj, track.object.pose[:, :3, :3], atol=1e-6)
    assert gltf["nodes"][1]["translation"] == pytest.approx(list(track.object.pose[0, :3, 3]))
    # camera field of view
    assert gltf["cameras"][0]["perspective"]["yfov"] == pytest.approx(2 * np.arctan(24 / cam.fy))
    # and a general-purpose reader agrees: trimesh loads both meshes, the body at its base shape
    import trimesh

    scene = trimesh.load(path)
    assert len(scene.geometry) == 2
    np.testing.assert_allclose(scene.geometry["body"].vertices, track.human.vertices[0], atol=1e-6)
    assert len(scene.geometry["object"].vertices) == 8


def test_glb_under_a_moving_camera_is_in_the_world_and_the_camera_moves(tmp_path):
    """With the camera's motion in the result, the scene is frame 0's camera frame: a still object
    seen from a camera moving 10 cm a frame to the right keeps one pose, the body's frames are
    carried the same way, and the camera node's animation is the camera's path."""
    track = _wobbly_track(4)
    E = np.tile(np.eye(4), (4, 1, 1))
    E[:, 0, 3] = -0.1 * np.arange(4)
    pose0 = track.object.pose[0].copy()
    track.object.pose[:] = E @ pose0
    track.extras["camera_extrinsics_world"] = E
    gltf, binary = read_glb(write_animated_glb(track, tmp_path / "scene.glb", fps=10.0, stride=1,
                                               camera=make_reader().camera))
    by_path = _animation(gltf)
    np.testing.assert_allclose(_accessor(gltf, binary, by_path[("object", "translation")]["output"]),
                               np.tile(pose0[:3, 3], (4, 1)), atol=1e-6)
    cam = _accessor(gltf, binary, by_path[("camera", "translation")]["output"])
    np.testing.assert_allclose(cam, np.stack([0.1 * np.arange(4), np.zeros(4), np.zeros(4)], 1), atol=1e-6)
    R_cam = _quat_to_matrix(_accessor(gltf, binary, by_path[("camera", "rotation")]["output"]))
    np.testing.assert_allclose(R_cam, np.tile(np.diag([1.0, -1.0, -1.0]), (4, 1, 1)), atol=1e-6)
    prim = gltf["meshes"][gltf["nodes"][2]["mesh"]]["primitives"][0]
    base = _accessor(gltf, binary, prim["attributes"]["POSITION"])
    last = base + _accessor(gltf, binary, prim["targets"][2]["POSITION"])
    np.testing.assert_allclose(last, track.human.vertices[3] + [0.3, 0.0, 0.0], atol=1e-5)


def test_glb_of_one_frame_has_no_targets(tmp_path):
    gltf, binary = read_glb(write_animated_glb(make_track(T=1), tmp_path / "one.glb"))
    (prim,) = gltf["meshes"][1]["primitives"]
    assert "targets" not in prim and "weights" not in gltf["meshes"][1]
    assert set(_animation(gltf)) == {("object", "translation"), ("object", "rotation")}
    np.testing.assert_allclose(_accessor(gltf, binary, prim["attributes"]["POSITION"]), make_track(T=1).human.vertices[0])


def test_glb_stride_keeps_file_small(tmp_path):
    # anny: 13 718 vertices x 12 bytes = 164.6 kB per frame (base or target), 303 frames fit in 50 MB
    assert glb_stride(300, 13718, 50.0) == 1
    assert glb_stride(304, 13718, 50.0) == 2
    assert glb_stride(1000, 13718, 50.0) == 4
    assert glb_stride(10, 100, 50.0) == 1
    track = _wobbly_track(9)
    path = write_animated_glb(track, tmp_path / "s.glb", fps=30.0, max_mb=8 * 12 * 3 / 1e6)
    gltf, binary = read_glb(path)  # 3 frames fit: stride 3, frames 0, 3, 6 -> base + 2 targets
    (prim,) = gltf["meshes"][1]["primitives"]
    assert gltf["meshes"][1]["extras"]["targetNames"] == ["frame_000003", "frame_000006"]
    base = _accessor(gltf, binary, prim["attributes"]["POSITION"])
    for k, t in enumerate((3, 6)):
        np.testing.assert_allclose(base + _accessor(gltf, binary, prim["targets"][k]["POSITION"]),
                                   track.human.vertices[t], atol=1e-6)
    s_w = _animation(gltf)[("body", "weights")]
    np.testing.assert_allclose(_accessor(gltf, binary, s_w["input"]), [0.0, 0.1, 0.2], atol=1e-7)
    np.testing.assert_array_equal(_accessor(gltf, binary, s_w["output"]).reshape(3, 2), np.eye(3, 2, -1))


_VALIDATOR_DIR = Path(os.environ.get("CARI4D_GLTF_VALIDATOR_DIR", Path(__file__).resolve().parents[2] / ".tools" / "npm"))
_VALIDATE_JS = """
const validator = require('gltf-validator');
const asset = new Uint8Array(require('fs').readFileSync(process.argv[2]));
validator.validateBytes(asset).then((r) => console.log(JSON.stringify({errors: r.issues.numErrors,
  warnings: r.issues.numWarnings, messages: r.issues.messages.map((m) => m.code + ' ' + m.pointer)})));
"""


@pytest.mark.skipif(shutil.which("node") is None or not (_VALIDATOR_DIR / "node_modules" / "gltf-validator").is_dir(),
                    reason="Khronos glTF validator not installed (bash scripts/browser_tools.sh)")
@pytest.mark.parametrize("T", [4, 1])
def test_glb_passes_khronos_validator(tmp_path, T):
    path = write_animated_glb(_wobbly_track(T), tmp_path / "scene.glb", fps=30.0, camera=make_reader().camera)
    script = tmp_path / "validate.js"
    script.write_text(_VALIDATE_JS)
    env = {**os.environ, "NODE_PATH": str(_VALIDATOR_DIR / "node_modules")}
    out = subprocess.run(["node", str(script), str(path)], capture_output=True, text=True, timeout=60, env=env)
    report = json.loads(out.stdout)
    assert report["errors"] == 0 and report["warnings"] == 0, report

