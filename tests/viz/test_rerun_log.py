import sys

import numpy as np
import pytest

from cari4d.core.errors import BackendUnavailable
from cari4d.io.results import save_result
from cari4d.viz import rerun_log

from viz.viz_scene import make_reader, make_track


def test_missing_rerun_says_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "rerun", None)  # makes `import rerun` raise ImportError(name="rerun")
    with pytest.raises(BackendUnavailable, match=r"pip install 'cari4d\[viz\]'"):
        rerun_log.write_rerun_recording(make_track(), make_reader(), tmp_path / "r.rrd")


def _rerun():
    try:
        import rerun
    except ImportError as exc:  # not installed, or installed against an incompatible pyarrow
        pytest.skip(f"rerun-sdk not importable ({exc}); pip install 'cari4d[viz]'")
    return rerun


def _table(path):
    rr = _rerun()
    rec = rr.dataframe.load_recording(str(path))
    return rec.view(index="frame", contents="/**").select().read_all()


def test_recording_holds_inputs_meshes_and_contacts(tmp_path):
    _rerun()
    track, reader = make_track(T=4), make_reader(T=4)
    path = rerun_log.write_rerun_recording(track, reader, tmp_path / "recording.rrd", depth=True)
    assert path.stat().st_size > 10_000
    assert [p.name for p in tmp_path.iterdir()] == ["recording.rrd"]  # no temporary file left
    tab = _table(path)
    assert tab["frame"].to_pylist() == [0, 1, 2, 3]
    for entity in ("/world/camera/image:Blob", "/world/camera/depth:ImageBuffer", "/world/camera/masks:ImageBuffer",
                   "/world/human:Position3D", "/world/object:Translation3D", "/world/hands/left:Position3D"):
        assert entity in tab.column_names, entity
    left = [v[0] for v in tab["/contacts/left:Scalar"].to_pylist()]
    np.testing.assert_allclose(left, track.contacts[:, 0])
    verts = np.asarray(tab["/world/human:Position3D"].to_pylist()[2], np.float32)
    np.testing.assert_allclose(verts, track.human.vertices[2], atol=1e-6)
    tr = np.asarray(tab["/world/object:Translation3D"].to_pylist()[3]).reshape(3)
    np.testing.assert_allclose(tr, track.object.pose[3, :3, 3], atol=1e-6)
    masks = np.asarray(tab["/world/camera/masks:ImageBuffer"].to_pylist()[0][0], np.uint8).reshape(48, 64)
    np.testing.assert_array_equal(masks == 1, reader[0].object_mask)
    np.testing.assert_array_equal(masks == 2, ~reader[0].object_mask)
    depth = np.asarray(tab["/world/camera/depth:ImageBuffer"].to_pylist()[1][0], np.uint8).view(np.uint16)
    assert (depth == 2500).all() and tab["/world/camera/depth:DepthMeter"].to_pylist()[1] == [1000.0]  # mm
    faces = np.asarray(tab["/world/human:TriangleIndices"].to_pylist()[3])
    np.testing.assert_array_equal(faces, track.human.faces)  # logged once (static), valid in every frame


def test_depth_maps_only_when_asked(tmp_path):
    _rerun()
    track, reader = make_track(T=3), make_reader(T=3)
    plain = rerun_log.write_rerun_recording(track, reader, tmp_path / "plain.rrd")
    names = _table(plain).column_names
    assert "/world/camera/depth:ImageBuffer" not in names
    assert "/world/camera/image:Blob" in names and "/world/camera/masks:ImageBuffer" in names
    with_depth = rerun_log.write_rerun_recording(track, reader, tmp_path / "depth.rrd", depth=True)
    assert "/world/camera/depth:ImageBuffer" in _table(with_depth).column_names


def test_under_a_moving_camera_the_recording_is_in_the_world_and_the_camera_moves(tmp_path):
    """With the camera's motion in the result, the reconstruction is carried from each frame's camera
    frame to frame 0's: an object that moves in the camera frame only because the camera moves
    sideways stands still in the recording, and the camera's transform holds the camera's path."""
    _rerun()
    track = make_track(T=4)
    E = np.tile(np.eye(4), (4, 1, 1))
    E[:, 0, 3] = -0.1 * np.arange(4)  # the camera moves 10 cm a frame to the right (+x)
    pose0 = track.object.pose[0].copy()
    track.object.pose[:] = E @ pose0  # a still object seen from the moving camera
    track.extras["camera_extrinsics_world"] = E
    tab = _table(rerun_log.write_rerun_recording(track, make_reader(T=4), tmp_path / "world.rrd"))
    tr = np.asarray(tab["/world/object:Translation3D"].to_pylist()).reshape(4, 3)
    np.testing.assert_allclose(tr, np.tile(pose0[:3, 3], (4, 1)), atol=1e-6)
    cam = np.asarray(tab["/world/camera:Translation3D"].to_pylist()).reshape(4, 3)
    np.testing.assert_allclose(cam[:, 0], 0.1 * np.arange(4), atol=1e-6)
    verts = np.asarray(tab["/world/human:Position3D"].to_pylist()[3], np.float32)
    np.testing.assert_allclose(verts, track.human.vertices[3] + [0.3, 0.0, 0.0], atol=1e-5)


def test_view_without_display_writes_recording_from_result_and_explains(tmp_path, monkeypatch, capsys):
    _rerun()
    save_result(tmp_path / "result.npz", make_track(T=3))
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(rerun_log.sys, "platform", "linux")
    monkeypatch.setattr(rerun_log.subprocess, "Popen", lambda *a, **k: pytest.fail("spawned a viewer"))
    rrd = rerun_log.view_cli(tmp_path)
    assert rrd == tmp_path / "recording.rrd" and rrd.stat().st_size > 1000
    assert "rerun --web-viewer" in capsys.readouterr().out
    assert _table(rrd)["frame"].to_pylist() == [0, 1, 2]
    spawned = []
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(rerun_log.subprocess, "Popen", lambda cmd, **k: spawned.append(cmd))
    rerun_log.view_cli(tmp_path / "result.npz")
    assert spawned == [[sys.executable, "-m", "rerun", str(rrd)]]
