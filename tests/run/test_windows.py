"""Long videos in windows: the plan, the carried start, the cross-fade, the streamed result and
overlay, and a windowed run of a small synthetic sequence against its windows' own results."""

import json

import numpy as np
import pytest

from cari4d.core.errors import InputError
from cari4d.io.result_stream import ResultStream
from cari4d.io.results import load_result, save_result, track_to_arrays
from cari4d.perception.object_pose import rotvec_to_matrix
from cari4d.run.recipes import load_config
from cari4d.run.runner import run_sequence
from cari4d.core.types import WORLD_CAMERA_KEY
from cari4d.run.stitch import blend_key, world_cameras
from cari4d.run.windows import plan_windows

TINY = {"human_fit": {"steps": 20, "init_iters": 30}, "joint_opt": {"n_steps": 10}, "refine": {"enabled": False}}
WINDOWS = {"windows": {"frames": 12, "overlap": 4}}  # 28 frames: 0..11, 8..19, 16..27


def test_plan_windows():
    assert plan_windows(100, 40, 10) == [(0, 40), (30, 70), (60, 100)]
    assert plan_windows(95, 40, 10) == [(0, 40), (30, 70), (60, 95)]
    assert plan_windows(75, 40, 10) == [(0, 40), (30, 75)]  # a 15-frame tail joins the window before
    assert plan_windows(40, 40, 10) == [(0, 40)]
    assert plan_windows(1000, 0, 10) == [(0, 1000)]
    with pytest.raises(InputError, match="windows.overlap"):
        plan_windows(100, 40, 20)


def test_blend_key_interpolates_rotations_on_the_sphere_and_numbers_linearly():
    w = np.array([0.25, 0.5])
    a, b = np.tile(np.eye(4), (2, 1, 1)), np.tile(np.eye(4), (2, 1, 1))
    b[:, :3, :3] = rotvec_to_matrix(np.array([0.0, 0.0, np.radians(40.0)]))
    a[:, :3, 3], b[:, :3, 3] = [0.0, 0.0, 1.0], [0.4, 0.0, 2.0]
    out = blend_key("object_pose", a, b, w)
    angles = np.degrees(np.arccos(np.clip((np.trace(out[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    np.testing.assert_allclose(angles, [10.0, 20.0], atol=1e-9)
    np.testing.assert_allclose(out[:, :3, 3], [[0.1, 0.0, 1.25], [0.2, 0.0, 1.5]], atol=1e-12)
    # axis-angle joints: 0 -> 60 deg about x
    rv = blend_key("body_params_body_pose", np.zeros((2, 1, 3)), np.tile([np.radians(60.0), 0, 0], (2, 1, 1)), w)
    np.testing.assert_allclose(np.degrees(rv[:, 0, 0]), [15.0, 30.0], atol=1e-9)
    np.testing.assert_allclose(blend_key("contacts", np.zeros((2, 2)), np.ones((2, 2)), w), [[0.25] * 2, [0.5] * 2])
    np.testing.assert_array_equal(blend_key("object_reliable", np.array([True, True]), np.array([True, False]), w),
                                  [True, False])
    np.testing.assert_array_equal(blend_key("human_detected", np.array([True, True]), np.array([False, False]), w),
                                  [True, False])  # flags: the window that weighs more


def _camera_path(T):
    """World -> camera per frame: 1 cm sideways and 0.5 deg of pan a frame."""
    E = np.tile(np.eye(4), (T, 1, 1))
    for t in range(T):
        E[t, :3, :3] = rotvec_to_matrix(np.array([0.0, np.radians(0.5 * t), 0.0]))
        E[t, :3, 3] = -E[t, :3, :3] @ np.array([0.01 * t, 0.0, 0.0])
    return E


def test_world_cameras_chain_each_windows_motion_from_its_first_frame(tmp_path):
    """Three windows each see the camera move from their own first frame. Chained through the
    frame where each starts inside the one before, they give the whole path from frame 0; where
    the two windows disagree over an overlap (1 mm here), the path fades from one to the other."""
    spans = [(0, 12), (8, 20), (16, 28)]
    E = _camera_path(28)
    folders = []
    for k, (start, stop) in enumerate(spans):
        own = E[start:stop] @ np.linalg.inv(E[start])  # the window's first frame is its world
        folders.append(tmp_path / f"{k:03d}")
        folders[-1].mkdir()
        np.savez(folders[-1] / "result.npz", **{WORLD_CAMERA_KEY: own})
    np.testing.assert_allclose(world_cameras(folders, spans), E @ np.linalg.inv(E[0]), atol=1e-12)
    shifted = np.load(folders[1] / "result.npz")[WORLD_CAMERA_KEY].copy()
    shifted[:, 0, 3] += 0.001 * (np.arange(12) > 0)  # window 1 sees its frames 1 mm further along
    np.savez(folders[1] / "result.npz", **{WORLD_CAMERA_KEY: shifted})
    out = world_cameras(folders, spans)
    w = np.arange(1, 5) / 5.0
    np.testing.assert_allclose(out[8:12, 0, 3] - E[8:12, 0, 3], 0.001 * w * (np.arange(4) > 0), atol=1e-12)
    np.testing.assert_allclose(out[12:16, 0, 3] - E[12:16, 0, 3], 0.001, atol=1e-12)
    assert world_cameras(folders, [(0, 12), (12, 24), (24, 28)]) is None  # no overlap: nothing to chain by
    np.savez(folders[2] / "result.npz", other=np.zeros(1))
    assert world_cameras(folders, spans) is None  # a window without camera motion


def test_streamed_result_reads_back_like_a_saved_one(tmp_path):
    from cari4d.core.types import HOITrack, HumanTrack, ObjectTrack

    rng = np.random.default_rng(0)
    T = 7
    obj = ObjectTrack(rng.normal(size=(5, 3)), np.array([[0, 1, 2]]), np.tile(np.eye(4), (T, 1, 1)))
    track = HOITrack(np.arange(T), obj,
                     HumanTrack(rng.normal(size=(T, 4, 3)).astype(np.float32), np.array([[0, 1, 2]]),
                                rng.normal(size=(T, 2, 3)), ["a", "b"]), rng.random((T, 2)),
                     extras={"fps": np.asarray(30.0)})
    arrays = track_to_arrays(track)
    with ResultStream(tmp_path / "s.npz") as out:
        for key, value in arrays.items():
            if value.ndim and value.shape[0] == T and key != "joint_names":
                with out.member(key, value.shape, value.dtype) as put:
                    put(value[:3])
                    put(value[3:])
            else:
                out.write(key, value)
    save_result(tmp_path / "r.npz", track)
    a, b = load_result(tmp_path / "s.npz"), load_result(tmp_path / "r.npz")
    np.testing.assert_array_equal(a.human.vertices, b.human.vertices)
    np.testing.assert_array_equal(a.object.pose, b.object.pose)
    assert a.human.joint_names == ["a", "b"] and float(a.extras["fps"]) == 30.0
    with pytest.raises(ValueError, match="rows written"), ResultStream(tmp_path / "bad.npz") as out:
        with out.member("contacts", (T, 2), np.float64) as put:
            put(np.zeros((3, 2)))
    assert not (tmp_path / "bad.npz").exists()  # nothing half-written is left


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    from cari4d.synth import generate_sequence

    return generate_sequence(tmp_path_factory.mktemp("seq") / "long", frames=28, seed=4, width=320, height=240,
                             template="metric")


@pytest.fixture(scope="module")
def windowed(seq, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    run_sequence(seq, out, load_config(overrides={**TINY, **WINDOWS}), show_progress=False, outputs=True)
    return out


def test_windowed_run_is_each_windows_result_outside_the_overlaps(windowed):
    res = load_result(windowed / "result.npz")
    assert res.num_frames == 28 and res.human.vertices.shape == (28, 13718, 3)
    np.testing.assert_array_equal(res.frames, np.arange(28))
    parts = [load_result(windowed / "windows" / f"{k:03d}" / "result.npz") for k in range(3)]
    for part, (lo, hi), own in zip(parts, [(0, 12), (8, 20), (16, 28)], [(0, 8), (12, 16), (20, 28)]):
        assert part.num_frames == hi - lo
        np.testing.assert_array_equal(res.human.vertices[own[0]:own[1]], part.human.vertices[own[0] - lo:own[1] - lo])
        np.testing.assert_array_equal(res.object.pose[own[0]:own[1]], part.object.pose[own[0] - lo:own[1] - lo])
    # overlap 8..11: the translation fades from window 0's to window 1's
    w = np.arange(1, 5) / 5.0
    t0, t1 = parts[0].object.pose[8:12, :3, 3], parts[1].object.pose[0:4, :3, 3]
    np.testing.assert_allclose(res.object.pose[8:12, :3, 3], (1 - w)[:, None] * t0 + w[:, None] * t1, atol=1e-12)


def test_windowed_run_overlap_bodies_are_the_body_model_of_their_parameters(windowed):
    from cari4d.human.fit import make_track
    from cari4d.run.runner import cached_body_model

    res = load_result(windowed / "result.npz")
    body = cached_body_model("anny", "cpu")
    zone = np.r_[8:12, 16:20]
    params = {k: v[zone] if v.shape[0] == 28 else v for k, v in res.human.params.items()}
    again = make_track(body.params_from_numpy(params), body)
    np.testing.assert_allclose(again.vertices, res.human.vertices[zone], atol=1e-5)


def test_windowed_run_carries_the_object_and_records_the_windows(windowed):
    info = json.loads((windowed / "run.json").read_text())
    assert [(w["start"], w["stop"]) for w in info["windows"]] == [(0, 12), (8, 20), (16, 28)]
    assert info["frames"] == 28 and info["metrics"]["summary"]["cd_c"] > 0
    assert info["stages"]["object_shape"]["cpu_seconds"] >= 0 and "stitch" in info["stages"]
    later = json.loads((windowed / "windows" / "001" / "run.json").read_text())
    assert later["config"]["human_fit"]["fit_shape"] is False  # the first window's body shape is kept
    world = load_result(windowed / "result.npz").extras[WORLD_CAMERA_KEY]  # chained over the windows
    assert world.shape == (28, 4, 4) and np.array_equal(world[0], np.eye(4))
    first = load_result(windowed / "windows" / "000" / "result.npz")
    np.testing.assert_array_equal(load_result(windowed / "windows" / "002" / "result.npz").object.vertices,
                                  first.object.vertices)  # one metric mesh for the whole video
    import av

    with av.open(str(windowed / "overlay.mp4")) as c:
        assert sum(1 for _ in c.decode(video=0)) == 28  # one overlay for the whole video
    assert not (windowed / "windows" / "000" / "overlay.mp4").exists()
    assert not (windowed / "windows" / "000" / "recording.rrd").exists()
    try:
        import rerun as rr
    except ImportError:
        return
    rec = rr.dataframe.load_recording(str(windowed / "recording.rrd"))  # one recording for the whole video
    assert rec.view(index="frame", contents="/**").select().read_all()["frame"].to_pylist() == list(range(28))


def test_windowed_run_resumes_from_its_windows_caches(windowed, seq, tmp_path):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(windowed, out)
    run_sequence(seq, out, load_config(overrides={**TINY, **WINDOWS}), show_progress=False, outputs=False)
    info = json.loads((out / "run.json").read_text())
    assert all(rec["cached_windows"] == 3 for name, rec in info["stages"].items() if name not in ("stitch", "outputs"))
    np.testing.assert_array_equal(load_result(out / "result.npz").human.vertices,
                                  load_result(windowed / "result.npz").human.vertices)


def test_prompt_beyond_the_first_window_is_one_sentence(seq, tmp_path):
    cfg = load_config(overrides={**TINY, **WINDOWS, "input": {"object_frame": 9, "object_box": (1.0, 1.0, 50.0, 50.0)}})
    with pytest.raises(InputError, match="first window"):
        run_sequence(seq, tmp_path / "out", cfg, show_progress=False, outputs=False)
