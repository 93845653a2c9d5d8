"""The GLB opened by the applications people use: three.js (browser glTF viewers) and Blender."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from cari4d.viz.glb import write_animated_glb

from viz.viz_scene import make_reader, make_track

_NPM_DIR = Path(os.environ.get("CARI4D_GLTF_VALIDATOR_DIR", Path(__file__).resolve().parents[2] / ".tools" / "npm"))


_THREE = _NPM_DIR / "node_modules" / "three"  # bash scripts/browser_tools.sh
_VIEWER = """<!DOCTYPE html><html><head><meta charset="utf-8"><script type="importmap">
{"imports": {"three": "THREE/build/three.module.js", "three/addons/": "THREE/examples/jsm/"}}</script></head>
<body><pre id="out">loading</pre><script type="module">
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
const bytes = Uint8Array.from(atob("GLB"), (c) => c.charCodeAt(0));
new GLTFLoader().parse(bytes.buffer, '', (gltf) => {
  const mixer = new THREE.AnimationMixer(gltf.scene);
  // played once and held at the end, so that a time past the last key shows the last frame
  gltf.animations.forEach((a) => { const c = mixer.clipAction(a); c.setLoop(THREE.LoopOnce); c.clampWhenFinished = true; c.play(); });
  const body = gltf.scene.getObjectByName('body');  // a one-primitive node loads as a Mesh named after the node
  const at = {};
  for (const t of TIMES) {
    mixer.setTime(t); gltf.scene.updateMatrixWorld(true);
    const v = [];  // world positions with the morph targets applied, as the renderer draws them
    for (let i = 0; i < body.geometry.attributes.position.count; i++) {
      const p = new THREE.Vector3(); body.getVertexPosition(i, p); p.applyMatrix4(body.matrixWorld); v.push([p.x, p.y, p.z]); }
    const p = new THREE.Vector3(); gltf.scene.getObjectByName('object').getWorldPosition(p);
    at[t] = {influences: Array.from(body.morphTargetInfluences), vertices: v, object: [p.x, p.y, p.z]};
  }
  document.getElementById('out').textContent = JSON.stringify({at: at, names: body.morphTargetDictionary,
    meshes: gltf.scene.getObjectsByProperty('isMesh', true).length,
    duration: gltf.animations[0].duration, cameras: gltf.cameras.length});
}, (e) => { document.getElementById('out').textContent = 'ERROR ' + e; });
</script></body></html>"""


def _wobbly_track(T):
    track = make_track(T=T)
    rng = np.random.default_rng(1)
    track.human.vertices = track.human.vertices + rng.normal(0, 0.05, track.human.vertices.shape).astype(np.float32)
    return track


@pytest.mark.skipif(shutil.which("chromium") is None or not _THREE.is_dir(),
                    reason="chromium or three.js not installed (bash scripts/browser_tools.sh)")
def test_glb_plays_in_threejs_in_headless_chromium(tmp_path):
    """three.js's GLTFLoader (what browser glTF viewers use) loads the file and plays the animation:
    at each time the body's morphed vertices are that frame's (glTF y-up axes) and the object sits
    at its pose."""
    import base64
    import re
    import tempfile

    track = _wobbly_track(4)
    path = write_animated_glb(track, tmp_path / "scene.glb", fps=10.0, camera=make_reader().camera)
    page = _VIEWER.replace("THREE/", _THREE.as_uri() + "/").replace("GLB", base64.b64encode(path.read_bytes()).decode())
    html = tmp_path / "viewer.html"
    html.write_text(page.replace("TIMES", "[0.05, 0.15, 0.25, 0.35]"))
    with tempfile.TemporaryDirectory() as profile:
        out = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files",
                              "--disable-background-networking", "--disable-component-update", "--disable-sync",
                              "--no-first-run", f"--user-data-dir={profile}", "--virtual-time-budget=15000",
                              "--dump-dom", html.as_uri()], capture_output=True, text=True, timeout=90)
    info = json.loads(re.search(r'<pre id="out">([^<]*)</pre>', out.stdout).group(1))
    assert info["names"] == {"frame_000001": 0, "frame_000002": 1, "frame_000003": 2}
    for t, frame in (("0.05", 0), ("0.15", 1), ("0.25", 2), ("0.35", 3)):  # STEP: frame k during [k/10, (k+1)/10)
        at = info["at"][t]
        assert at["influences"] == [1.0 if k + 1 == frame else 0.0 for k in range(3)], (t, at["influences"])
        np.testing.assert_allclose(at["vertices"], track.human.vertices[frame] * [1, -1, -1], atol=1e-5)
        np.testing.assert_allclose(at["object"], track.object.pose[frame, :3, 3] * [1, -1, -1], atol=1e-5)
    assert info["meshes"] == 2 and info["duration"] == pytest.approx(0.3) and info["cameras"] == 1


_BLENDER_SCRIPT = """
import json, sys
import numpy
if "bool" not in numpy.__dict__:
    numpy.bool = bool  # Blender 3.4's glTF importer (Debian 12) still uses np.bool, gone in numpy 1.24
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=sys.argv[sys.argv.index("--") + 1])
scene = bpy.context.scene
body = bpy.data.objects["body"]
def state(f):
    scene.frame_set(f)
    ev = body.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = ev.to_mesh()
    v = [list(ev.matrix_world @ p.co) for p in mesh.vertices]
    ev.to_mesh_clear()
    return {"keys": [k.name for k in body.data.shape_keys.key_blocks[1:] if k.value > 0.5], "vertices": v}
print("RESULT " + json.dumps({"fps": scene.render.fps, "cameras": sum(o.type == "CAMERA" for o in bpy.data.objects),
      "meshes": sum(o.type == "MESH" for o in bpy.data.objects),
      "shape_keys": [k.name for k in body.data.shape_keys.key_blocks],
      "at": {f: state(f) for f in (1, 3, 11)}, "object": (scene.frame_set(1), list(bpy.data.objects["object"].matrix_world.translation))[1]}))
"""


@pytest.mark.skipif(shutil.which("blender") is None, reason="blender not installed (apt-get install blender python3-numpy)")
def test_glb_imports_and_plays_in_blender(tmp_path):
    track = _wobbly_track(4)
    path = write_animated_glb(track, tmp_path / "scene.glb", fps=10.0, camera=make_reader().camera)
    script = tmp_path / "check.py"
    script.write_text(_BLENDER_SCRIPT)
    out = subprocess.run(["blender", "-b", "--factory-startup", "--python", str(script), "--", str(path)],
                         capture_output=True, text=True, timeout=120)
    line = next((ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")), None)
    assert line, out.stdout[-2000:] + out.stderr[-2000:]
    info = json.loads(line[len("RESULT "):])
    assert info["meshes"] == 2 and info["cameras"] == 1
    assert info["shape_keys"][1:] == ["frame_000001", "frame_000002", "frame_000003"]  # after Blender's basis key
    # Blender's importer puts glTF time t at scene frame t * fps_scene (24 by default): frames
    # 1, 3, 11 are t = 1/24, 3/24, 11/24 s, i.e. track frames 0, 1 and 4 -> the last one, 3, at 10 fps.
    # Blender is z-up: glTF (x, y, z) -> (x, -z, y); glTF is OpenCV with y, z flipped -> (x, z_cv, -y_cv)
    fps = info["fps"]
    for f, at in info["at"].items():
        frame = min(3, int(int(f) / fps * 10))
        assert at["keys"] == ([] if frame == 0 else [f"frame_{frame:06d}"]), (f, at["keys"])
        x, y, z = track.human.vertices[frame].T
        np.testing.assert_allclose(at["vertices"], np.stack([x, z, -y], -1), atol=1e-5)
    x, y, z = track.object.pose[0, :3, 3]
    np.testing.assert_allclose(info["object"], [x, z, -y], atol=1e-5)
