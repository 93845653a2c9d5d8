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

_NPM_DIR = Path(os.environ.get("CARI4D_GLTF_VALIDATOR_DIR", "/tmp/gltfval"))


_THREE = _NPM_DIR / "node_modules" / "three"  # npm install --prefix /tmp/gltfval three
_VIEWER = """<!DOCTYPE html><html><head><meta charset="utf-8"><script type="importmap">
{"imports": {"three": "THREE/build/three.module.js", "three/addons/": "THREE/examples/jsm/"}}</script></head>
<body><pre id="out">loading</pre><script type="module">
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
const bytes = Uint8Array.from(atob("GLB"), (c) => c.charCodeAt(0));
new GLTFLoader().parse(bytes.buffer, '', (gltf) => {
  const mixer = new THREE.AnimationMixer(gltf.scene);
  gltf.animations.forEach((a) => mixer.clipAction(a).play());
  mixer.setTime(TIME); gltf.scene.updateMatrixWorld(true);
  const visible = new Set();  // a one-primitive node loads as a Mesh named after the node
  gltf.scene.traverse((o) => { if (o.name.startsWith('body_')) {
    const s = new THREE.Vector3(); o.getWorldScale(s); if (s.x > 0.5) visible.add(o.name); } });
  const p = new THREE.Vector3(); gltf.scene.getObjectByName('object').getWorldPosition(p);
  document.getElementById('out').textContent = JSON.stringify({visible: [...visible], object: [p.x, p.y, p.z],
    duration: gltf.animations[0].duration, cameras: gltf.cameras.length});
}, (e) => { document.getElementById('out').textContent = 'ERROR ' + e; });
</script></body></html>"""


@pytest.mark.skipif(shutil.which("chromium") is None or not _THREE.is_dir(),
                    reason="chromium or three.js not installed (apt-get install chromium; npm install --prefix /tmp/gltfval three)")
def test_glb_plays_in_threejs_in_headless_chromium(tmp_path):
    """three.js's GLTFLoader (what browser glTF viewers use) loads the file and plays the animation:
    at t = 2.5 frames exactly body_000002 is shown and the object sits at its pose (glTF y-up axes)."""
    import base64
    import re
    import tempfile

    track = make_track(T=4)
    path = write_animated_glb(track, tmp_path / "scene.glb", fps=10.0, camera=make_reader().camera)
    page = _VIEWER.replace("THREE/", _THREE.as_uri() + "/").replace("GLB", base64.b64encode(path.read_bytes()).decode())
    html = tmp_path / "viewer.html"
    html.write_text(page.replace("TIME", "0.25"))
    with tempfile.TemporaryDirectory() as profile:
        out = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files",
                              "--disable-background-networking", "--disable-component-update", "--disable-sync",
                              "--no-first-run", f"--user-data-dir={profile}", "--virtual-time-budget=15000",
                              "--dump-dom", html.as_uri()], capture_output=True, text=True, timeout=90)
    info = json.loads(re.search(r'<pre id="out">([^<]*)</pre>', out.stdout).group(1))
    assert info["visible"] == ["body_000002"]
    np.testing.assert_allclose(info["object"], track.object.pose[2, :3, 3] * [1, -1, -1], atol=1e-5)
    assert info["duration"] == pytest.approx(0.3) and info["cameras"] == 1


_BLENDER_SCRIPT = """
import json, sys
import numpy
if "bool" not in numpy.__dict__:
    numpy.bool = bool  # Blender 3.4's glTF importer (Debian 12) still uses np.bool, gone in numpy 1.24
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=sys.argv[sys.argv.index("--") + 1])
scene = bpy.context.scene
def visible(f):
    scene.frame_set(f)
    return [o.name for o in bpy.data.objects if o.name.startswith("body_") and o.matrix_world.to_scale().x > 0.5]
scene.frame_set(1)
print("RESULT " + json.dumps({"fps": scene.render.fps, "cameras": sum(o.type == "CAMERA" for o in bpy.data.objects),
      "visible": {f: visible(f) for f in (1, 3, 11)}, "object": list(bpy.data.objects["object"].matrix_world.translation)}))
"""


@pytest.mark.skipif(shutil.which("blender") is None, reason="blender not installed (apt-get install blender python3-numpy)")
def test_glb_imports_and_plays_in_blender(tmp_path):
    track = make_track(T=4)
    path = write_animated_glb(track, tmp_path / "scene.glb", fps=10.0, camera=make_reader().camera)
    script = tmp_path / "check.py"
    script.write_text(_BLENDER_SCRIPT)
    out = subprocess.run(["blender", "-b", "--factory-startup", "--python", str(script), "--", str(path)],
                         capture_output=True, text=True, timeout=120)
    line = next((ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")), None)
    assert line, out.stdout[-2000:] + out.stderr[-2000:]
    info = json.loads(line[len("RESULT "):])
    # Blender's importer puts glTF time t at scene frame t * fps_scene (24 by default): frames
    # 1, 3, 11 are t = 1/24, 3/24, 11/24 s, i.e. track frames 0, 1 and 4 -> the last one, 3, at 10 fps.
    fps = info["fps"]
    expect = {str(f): [f"body_{min(3, int(f / fps * 10)):06d}"] for f in (1, 3, 11)}
    assert info["visible"] == expect
    assert info["cameras"] == 1
    # Blender is z-up: glTF (x, y, z) -> (x, -z, y); glTF is OpenCV with y, z flipped -> (x, z_cv, -y_cv)
    x, y, z = track.object.pose[0, :3, 3]
    np.testing.assert_allclose(info["object"], [x, z, -y], atol=1e-5)
