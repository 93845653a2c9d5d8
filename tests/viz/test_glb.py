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


def test_glb_round_trip(tmp_path):
    track = make_track(T=5)
    cam = make_reader().camera
    path = write_animated_glb(track, tmp_path / "scene.glb", fps=10.0, stride=1, camera=cam)
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # as a normal file (mkstemp alone gives 0600)
    gltf, binary = read_glb(path)
    names = [n["name"] for n in gltf["nodes"]]
    assert names == ["cari4d", "object"] + [f"body_{t:06d}" for t in range(5)] + ["camera"]
    assert gltf["nodes"][0]["rotation"] == [1.0, 0.0, 0.0, 0.0]
    # every POSITION accessor holds the track's vertices and its min/max are theirs
    for k in range(5):
        acc = gltf["meshes"][1 + k]["primitives"][0]["attributes"]["POSITION"]
        pos = _accessor(gltf, binary, acc)
        np.testing.assert_allclose(pos, track.human.vertices[k], atol=1e-7)
        np.testing.assert_allclose(gltf["accessors"][acc]["min"], pos.min(0), atol=0)
        np.testing.assert_allclose(gltf["accessors"][acc]["max"], pos.max(0), atol=0)
    faces = _accessor(gltf, binary, gltf["meshes"][1]["primitives"][0]["indices"]).reshape(-1, 3)
    np.testing.assert_array_equal(faces, track.human.faces)
    np.testing.assert_allclose(_accessor(gltf, binary, gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"]),
                               track.object.vertices, atol=1e-7)
    # object animation: translation and rotation reproduce the poses; times are frames / fps
    anim = gltf["animations"][0]
    by_path = {(c["target"]["node"], c["target"]["path"]): anim["samplers"][c["sampler"]] for c in anim["channels"]}
    s_t, s_r = by_path[(1, "translation")], by_path[(1, "rotation")]
    np.testing.assert_allclose(_accessor(gltf, binary, s_t["input"]), np.arange(5) / 10.0, atol=1e-7)
    np.testing.assert_allclose(_accessor(gltf, binary, s_t["output"]), track.object.pose[:, :3, 3], atol=1e-6)
    q = _accessor(gltf, binary, s_r["output"]).astype(np.float64)  # (x, y, z, w)
    x, y, z, w = q.T
    R = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                  np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                  np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)
    np.testing.assert_allclose(R, track.object.pose[:, :3, :3], atol=1e-6)
    # body visibility: node of frame k has scale 1 exactly on [t_k, t_{k+1})
    for k in range(5):
        s = by_path[(2 + k, "scale")]
        assert s["interpolation"] == "STEP"
        t_in = _accessor(gltf, binary, s["input"])
        sc = _accessor(gltf, binary, s["output"])[:, 0]
        visible = [_step_value(t_in, sc, j / 10.0 + 1e-4) for j in range(5)]
        assert visible == [1.0 if j == k else 0.0 for j in range(5)], (k, visible)
    # camera field of view
    assert gltf["cameras"][0]["perspective"]["yfov"] == pytest.approx(2 * np.arctan(24 / cam.fy))
    # and a general-purpose reader agrees: trimesh loads every mesh
    import trimesh

    scene = trimesh.load(path)
    assert len(scene.geometry) == 6
    assert sum(len(g.vertices) for g in scene.geometry.values()) == 8 + 5 * 8


def test_glb_stride_keeps_file_small(tmp_path):
    # anny: 13 718 vertices x 12 bytes = 164.6 kB per frame, 303 frames fit in 50 MB
    assert glb_stride(300, 13718, 50.0) == 1
    assert glb_stride(304, 13718, 50.0) == 2
    assert glb_stride(1000, 13718, 50.0) == 4
    assert glb_stride(10, 100, 50.0) == 1
    track = make_track(T=9)
    path = write_animated_glb(track, tmp_path / "s.glb", fps=30.0, max_mb=8 * 12 * 3 / 1e6)
    gltf, _ = read_glb(path)
    assert sum(n["name"].startswith("body_") for n in gltf["nodes"]) == 3  # 3 frames fit: stride 3
    assert [n["name"] for n in gltf["nodes"] if n["name"].startswith("body_")] == ["body_000000", "body_000003", "body_000006"]


_VALIDATOR_DIR = Path(os.environ.get("CARI4D_GLTF_VALIDATOR_DIR", "/tmp/gltfval"))  # npm install --prefix DIR gltf-validator
_VALIDATE_JS = """
const validator = require('gltf-validator');
const asset = new Uint8Array(require('fs').readFileSync(process.argv[2]));
validator.validateBytes(asset).then((r) => console.log(JSON.stringify({errors: r.issues.numErrors,
  warnings: r.issues.numWarnings, messages: r.issues.messages.map((m) => m.code + ' ' + m.pointer)})));
"""


@pytest.mark.skipif(shutil.which("node") is None or not (_VALIDATOR_DIR / "node_modules" / "gltf-validator").is_dir(),
                    reason="Khronos glTF validator not installed (npm install --prefix /tmp/gltfval gltf-validator)")
def test_glb_passes_khronos_validator(tmp_path):
    path = write_animated_glb(make_track(T=4), tmp_path / "scene.glb", fps=30.0, camera=make_reader().camera)
    script = tmp_path / "validate.js"
    script.write_text(_VALIDATE_JS)
    env = {**os.environ, "NODE_PATH": str(_VALIDATOR_DIR / "node_modules")}
    out = subprocess.run(["node", str(script), str(path)], capture_output=True, text=True, timeout=60, env=env)
    report = json.loads(out.stdout)
    assert report["errors"] == 0 and report["warnings"] == 0, report

