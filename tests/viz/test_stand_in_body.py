"""The arm-only stand-in body (no frame with a detected person) is kept in result.npz but not
drawn: not over the video, not in scene.glb, not in the rerun recording."""

from dataclasses import replace

import numpy as np
import pytest

from cari4d.geometry.render import MeshInstance, render
from cari4d.io.video import VideoReader
from cari4d.viz._common import body_is_stand_in
from cari4d.viz.glb import read_glb, write_animated_glb
from cari4d.viz.overlay import write_overlay_video
from tests.viz.viz_scene import make_reader, make_track


def _stand_in(track, detected=False):
    return replace(track, human=replace(track.human, detected=np.full(track.num_frames, detected)))


def test_the_stand_in_is_a_body_no_frame_detected():
    track = make_track(T=3)
    assert not body_is_stand_in(track)  # no record: a fitted body
    assert body_is_stand_in(_stand_in(track))
    assert not body_is_stand_in(_stand_in(track, detected=True))
    some = replace(track, human=replace(track.human, detected=np.array([True, False, False])))
    assert not body_is_stand_in(some)  # missed frames of a seen person are interpolated and drawn


def test_overlay_leaves_the_stand_in_out_but_keeps_the_object(tmp_path):
    track, reader = _stand_in(make_track(T=2)), make_reader(T=2, w=63, h=47)
    cam = reader.camera
    img = VideoReader(write_overlay_video(track, reader, tmp_path / "overlay.mp4"))[0]
    obj = render(cam, [MeshInstance(track.object.posed_vertices(0), track.object.faces)]).mask(0)[0]
    body = render(cam, [MeshInstance(track.human.vertices[0], track.human.faces)]).mask(0)[0] & ~obj
    assert body.sum() > 50 and img[:47, :63][body].mean() < 30  # the black input where the body would be
    ys, xs = np.nonzero(obj)
    r, g, b = img[int(np.median(ys)), int(np.median(xs))].astype(int)
    assert r > 110 and r > b + 60  # the object is still drawn (orange at 60 % over black)


def test_glb_has_no_body_node_for_the_stand_in(tmp_path):
    gltf, _ = read_glb(write_animated_glb(_stand_in(make_track(T=4)), tmp_path / "scene.glb", fps=30.0))
    assert [n["name"] for n in gltf["nodes"]] == ["cari4d", "object"]
    assert [m["name"] for m in gltf["meshes"]] == ["object"]
    assert [m["name"] for m in gltf["materials"]] == ["object"]  # no unused body material
    paths = {c["target"]["path"] for c in gltf["animations"][0]["channels"]}
    assert paths == {"translation", "rotation"}
    full, _ = read_glb(write_animated_glb(make_track(T=4), tmp_path / "full.glb", fps=30.0))
    assert "body" in [n["name"] for n in full["nodes"]]


def test_recording_has_no_body_for_the_stand_in(tmp_path):
    pytest.importorskip("rerun")
    from cari4d.viz import rerun_log
    from tests.viz.test_rerun_log import _table

    track, reader = _stand_in(make_track(T=3)), make_reader(T=3)
    names = _table(rerun_log.write_rerun_recording(track, reader, tmp_path / "r.rrd")).column_names
    assert not any(n.startswith("/world/human") for n in names)
    assert "/world/object:Translation3D" in names and "/world/hands/left:Position3D" in names
