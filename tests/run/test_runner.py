"""The runner on a tiny synthetic sequence: outputs, caching, resuming, --from, start-up errors."""

import json
import shutil

import numpy as np
import pytest

from cari4d.run.recipes import load_config
from cari4d.core.errors import InputError
from cari4d.io.results import load_result
from dataclasses import replace
from cari4d.run import registry
from cari4d.run.registry import NAMES as STAGES
from cari4d.run.runner import run_sequence

TINY = {
    "human_fit": {"steps": 20, "init_iters": 30},
    "joint_opt": {"n_steps": 10},
    "refine": {"enabled": False},
}


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    from cari4d.synth import generate_sequence

    return generate_sequence(tmp_path_factory.mktemp("seq") / "tiny", frames=6, seed=4, width=320, height=240,
                             template="metric")  # a metric template: no scale search in this test


@pytest.fixture(scope="module")
def first_run(seq, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    run_sequence(seq, out, load_config(overrides=TINY), show_progress=False, outputs=False)
    return out


def _stages(out):
    return json.loads((out / "run.json").read_text())["stages"]


def test_run_writes_a_valid_result_and_run_json(first_run, seq):
    track = load_result(first_run / "result.npz")
    assert track.num_frames == 6
    assert track.human.vertices.shape[1:] == (13718, 3)
    assert np.isfinite(track.object.pose).all() and np.isfinite(track.human.joints).all()
    info = json.loads((first_run / "run.json").read_text())
    assert set(STAGES) <= set(info["stages"])
    assert all(info["stages"][s]["seconds"] >= 0 and not info["stages"][s]["cached"] for s in STAGES)
    assert all(info["stages"][s]["cpu_seconds"] >= 0 for s in STAGES)
    assert sum(info["stages"][s]["cpu_seconds"] for s in STAGES) > 0
    assert info["metrics"]["summary"]["cd_c"] > 0  # ground truth exists, so metrics are computed
    camera = info["metrics"]["camera_frame"]  # the same metrics without the first-frame alignment
    assert camera["cd_c"] > 0 and camera["cd_h"] != info["metrics"]["summary"]["cd_h"]
    assert info["config"]["joint_opt"]["n_steps"] == 10
    assert info["camera_motion"]["method"] in ("static", "background")  # the sequence has depth: estimated
    world = track.extras["camera_extrinsics_world"]  # frame 0's camera is the world
    assert world.shape == (6, 4, 4) and np.array_equal(world[0], np.eye(4))
    # the object is where the ground truth is, to within the tiny run's accuracy
    gt = load_result(seq / "gt" / "gt.npz")
    err = np.linalg.norm(track.object.pose[:, :3, 3] - gt.object.pose[:, :3, 3], axis=-1)
    assert np.median(err) < 0.5


def test_rerun_is_served_from_the_cache(first_run, seq, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(first_run, out)
    before = load_result(out / "result.npz")
    run_sequence(seq, out, load_config(overrides=TINY), show_progress=False, outputs=False)
    st = _stages(out)
    assert all(st[s]["cached"] for s in STAGES)
    assert all("computed_seconds" in st[s] for s in STAGES)
    np.testing.assert_array_equal(load_result(out / "result.npz").human.vertices, before.human.vertices)


def test_changed_setting_recomputes_only_dependent_stages(first_run, seq, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(first_run, out)
    run_sequence(seq, out, load_config(overrides={**TINY, "joint_opt": {"n_steps": 5}}), show_progress=False,
                 outputs=False)
    st = _stages(out)
    assert [s for s in STAGES if not st[s]["cached"]] == ["joint_opt"]


def test_the_temporal_model_runs_in_both_human_stages_and_is_part_of_their_keys(first_run, seq, tmp_path):
    from cari4d.run.cache import StageCache

    cache = StageCache(first_run / "cache")
    assert cache.read("human_fit").info["temporal"] is True
    assert cache.read("human_align").info["temporal"] is True
    out = tmp_path / "out"
    shutil.copytree(first_run, out)
    run_sequence(seq, out, load_config(overrides={**TINY, "temporal": {"enabled": False}}), show_progress=False,
                 outputs=False)
    st = _stages(out)
    assert [s for s in STAGES if not st[s]["cached"]] == ["human_fit", "human_align", "refine", "contacts", "joint_opt"]
    assert StageCache(out / "cache").read("human_fit").info["temporal"] is False


def test_from_stage_recomputes_that_stage_and_later(first_run, seq, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(first_run, out)
    run_sequence(seq, out, load_config(overrides=TINY), from_stage="refine", show_progress=False, outputs=False)
    st = _stages(out)
    assert [s for s in STAGES if not st[s]["cached"]] == ["refine", "contacts", "joint_opt"]
    with pytest.raises(InputError, match="not a stage"):
        run_sequence(seq, out, load_config(overrides=TINY), from_stage="nope", show_progress=False)


def test_interrupted_run_resumes_without_redoing_finished_stages(first_run, seq, tmp_path, monkeypatch):
    out = tmp_path / "out"
    shutil.copytree(first_run, out)
    (out / "result.npz").unlink()

    def crash(ctx):
        raise KeyboardInterrupt

    monkeypatch.setattr(registry, "STAGES", tuple(replace(s, run=crash) if s.name == "contacts" else s
                                                  for s in registry.STAGES))
    with pytest.raises(KeyboardInterrupt):
        run_sequence(seq, out, load_config(overrides={**TINY, "refine": {"enabled": False, "window": 8}}),
                     show_progress=False, outputs=False)
    assert not (out / "result.npz").exists()  # never a half-written result
    monkeypatch.undo()
    run_sequence(seq, out, load_config(overrides={**TINY, "refine": {"enabled": False, "window": 8}}),
                 show_progress=False, outputs=False)
    st = _stages(out)
    # refine finished before the interruption (new setting), so only contacts and later reran
    assert [s for s in STAGES if not st[s]["cached"]] == ["contacts", "joint_opt"]
    assert (out / "result.npz").is_file()


def test_sensor_depth_without_depth_fails_at_start_naming_the_body_source(seq, tmp_path):
    s = tmp_path / "nodepth"
    shutil.copytree(seq, s)
    shutil.rmtree(s / "depth")
    cfg = load_config(overrides={**TINY, "depth": {"backend": "sensor"}})
    with pytest.raises(InputError, match="no depth/ folder; run with --depth body"):
        run_sequence(s, tmp_path / "out", cfg, show_progress=False)


def test_no_depth_and_no_object_mesh_builds_the_shape_from_the_silhouette(seq, tmp_path):
    s = tmp_path / "nodepth"
    shutil.copytree(seq, s)
    shutil.rmtree(s / "depth")
    for mesh in s.glob("object_mesh.*"):
        mesh.unlink()
    run_sequence(s, tmp_path / "out", load_config(overrides=TINY), show_progress=False, outputs=False)
    info = json.loads((tmp_path / "out" / "run.json").read_text())
    assert info["config"]["object_shape"]["backend"] == "silhouette"
    gt = load_result(s / "gt" / "gt.npz").object
    res = load_result(tmp_path / "out" / "result.npz").object
    # the silhouette's mesh at the hands' scale: its size within a factor 2 of the truth's
    ratio = np.linalg.norm(np.ptp(res.vertices, 0)) / np.linalg.norm(np.ptp(gt.vertices, 0))
    assert 0.5 < ratio < 2.0


def test_the_hunyuan3d_shape_without_hy3dgen_stops_before_any_stage(seq, tmp_path):
    from cari4d.core.errors import BackendUnavailable

    with pytest.raises(BackendUnavailable, match="hy3dgen") as err:
        run_sequence(seq, tmp_path / "out", load_config(overrides={**TINY, "object_shape": {"backend": "hunyuan3d"}}),
                     show_progress=False, outputs=False)
    assert "\n" not in str(err.value) and not (tmp_path / "out" / "cache" / "human_observe.npz").exists()


def test_cuda_asked_for_but_absent_stops_before_any_stage(seq, tmp_path, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(InputError, match="--device cpu"):
        run_sequence(seq, tmp_path / "out", load_config(overrides={**TINY, "device": "cuda"}), show_progress=False,
                     outputs=False)
    assert not (tmp_path / "out" / "cache").exists() or not any((tmp_path / "out" / "cache").glob("*.npz"))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(InputError, match="cuda:0 to cuda:0"):
        run_sequence(seq, tmp_path / "out2", load_config(overrides={**TINY, "device": "cuda:3"}), show_progress=False,
                     outputs=False)


def test_no_person_is_one_clear_sentence(seq, tmp_path):
    s = tmp_path / "empty"
    shutil.copytree(seq, s)
    from cari4d.io.images import write_png

    for p in (s / "rgb").iterdir():
        write_png(p, np.full((240, 320, 3), 90, np.uint8))
    shutil.rmtree(s / "masks" / "human")
    with pytest.raises(InputError, match="No person and no hand was found"):
        run_sequence(s, tmp_path / "out", load_config(overrides=TINY), show_progress=False)


def test_refine_cache_key_follows_the_checkpoint_contents(tmp_path):
    from cari4d.run.cache import stage_key

    ckpt = tmp_path / "coconet.pt"
    ckpt.write_bytes(b"weights v1")
    cfg = load_config(None, overrides={"refine": {"checkpoint": str(ckpt)}})
    first = stage_key("refine", registry.settings(cfg, "refine"), [], "fp")
    assert stage_key("refine", registry.settings(cfg, "refine"), [], "fp") == first
    ckpt.write_bytes(b"weights v2, retrained")  # same path, new contents
    assert stage_key("refine", registry.settings(cfg, "refine"), [], "fp") != first
    off = load_config(None, overrides={"refine": {"enabled": False}})
    assert registry.settings(off, "refine")["weights"] is None
    packaged = registry.settings(load_config(None), "refine")["weights"]
    assert packaged is not None and len(packaged) == 16  # the shipped model is hashed too


def test_cpu_runs_use_the_configured_torch_threads_and_restore_them():
    import torch

    from cari4d.core.threads import torch_threads

    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with torch_threads(None):
        assert torch.get_num_threads() == before


def test_a_sequence_without_depth_runs_with_the_body_as_the_ruler(tmp_path_factory):
    """No depth/: the depth source resolves to ``body`` (recorded in run.json), the human stays the
    fit, a normalised template gets a provisional scale from frame 0 that object_metric makes metric,
    and result.npz carries the camera it is in."""
    from cari4d.io.results import load_result
    from cari4d.run.cache import StageCache
    from cari4d.synth import generate_sequence

    s = generate_sequence(tmp_path_factory.mktemp("mono") / "seq", frames=8, seed=4, width=320, height=240)
    shutil.rmtree(s / "depth")
    out = tmp_path_factory.mktemp("mono_run") / "out"
    run_sequence(s, out, load_config(overrides=TINY), show_progress=False, outputs=False)
    info = json.loads((out / "run.json").read_text())
    assert info["config"]["depth"]["backend"] == "body" and info["camera_source"] == "camera.json"
    cache = StageCache(out / "cache")
    assert cache.read("depth").hands.shape == (8, 2, 3)
    assert "body depth source" in cache.read("human_align").info["reason"]
    sc, metric = cache.read("scale"), cache.read("object_metric")
    assert sc.provisional and sc.info["anchor"] in ("hand", "person")
    assert metric.scale == pytest.approx(sc.scale * metric.factor)
    res = load_result(out / "result.npz")
    cam = json.loads((s / "camera.json").read_text())
    assert np.allclose(res.extras["camera_K"], [[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]])
    assert res.extras["image_size"].tolist() == [320, 240] and float(res.extras["fps"]) == 30.0
    # the result's object is the provisional one times the hands' factor (or kept, with the
    # reason); the accuracy with contacts: bench_monocular, test_metric_anchor
    assert ("kept" in metric.info) == (metric.factor == 1.0) and metric.info["hand_frames"] >= 0
    assert np.allclose(np.ptp(res.object.vertices, 0), metric.factor * np.ptp(sc.mesh.vertices, 0))
    assert info["object_metric"]["ruler"] == "body" and info["config"]["human_fit"]["w_root_depth"] > 0
    assert info["camera_motion"] == {"method": "none", "reason": "no background depth"}
    assert "camera_extrinsics_world" not in res.extras  # not estimated: not claimed still


def test_a_bare_video_with_a_mask_and_a_mesh_runs_from_the_command_line(seq, tmp_path):
    """`cari4d run clip.mp4 --object-mask --object-mesh --fov`: no folder, no camera.json, no depth."""
    from typer.testing import CliRunner

    from cari4d.cli import app
    from cari4d.io.images import read_rgb
    from cari4d.io.results import load_result
    from cari4d.io.video import VideoWriter

    clip = tmp_path / "clip.mp4"
    with VideoWriter(clip, fps=24.0) as w:
        for p in sorted((seq / "rgb").iterdir()):
            w.write(read_rgb(p))
    out = tmp_path / "out"
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    res = CliRunner().invoke(app, ["run", str(clip), "--out", str(out), "--config", str(cfg), "--no-outputs",
                                   "--object-mask", str(seq / "masks/object/000000.png"),
                                   "--object-mesh", str(seq / "object_mesh.ply"), "--fov", "62"])
    assert res.exit_code == 0, res.output
    info = json.loads((out / "run.json").read_text())
    assert info["camera_source"] == "--fov" and info["config"]["depth"]["backend"] == "body"
    K = load_result(out / "result.npz").extras["camera_K"]
    assert K[0, 0] == pytest.approx(160 / np.tan(np.radians(31))) and float(info["camera"]["fps"]) == 24.0
