"""`cari4d batch` and `cari4d benchmark` take the configuration flags of `cari4d run`: --preset (with
--fast as its alias), --config, --set SECTION.KEY=VALUE after it, in the same order (recipes'
`load_config`); a batch's manifest lines and a benchmark's ablations apply on top. Bad values are one
sentence naming the flag, before any folder is made or sequence generated. The pipeline is replaced
by a stand-in that records the configuration it was given (tests/apps/test_run_flags.py's pattern)."""

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cari4d.apps.batch import BatchConfig, BatchItem, run_config
from cari4d.cli import app
from cari4d.run.recipes import recipe
from tests.apps.test_run_flags import _one_sentence_error


def _fake_seqs(root: Path, *names) -> Path:
    for n in names:
        (root / n).mkdir(parents=True)
        (root / n / "camera.json").write_text("{}")
    return root


@pytest.fixture
def ran(monkeypatch):
    """{sequence folder name: [RunConfig, ...]} of every `run_sequence` call; the stand-in writes
    what a finished run leaves (result.npz, run.json)."""
    seen: dict[str, list] = {}

    def fake_run_sequence(seq, out, cfg, **kwargs):
        seen.setdefault(Path(seq).name, []).append(cfg)
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "result.npz").write_bytes(b"")
        (out / "run.json").write_text(json.dumps({"total_seconds": 1.0, "metrics": None,
                                                  "stages": {"human_fit": {"seconds": 0.5}}}))

    monkeypatch.setattr("cari4d.run.runner.run_sequence", fake_run_sequence)
    monkeypatch.setattr("cari4d.io.sequence.open_sequence", lambda *a, **k: None)
    return seen


# ------------------------------------------------------------------------------------- batch
def _batch(tmp_path, *args):
    return CliRunner().invoke(app, ["batch", str(tmp_path / "in"), "--out", str(tmp_path / "out"),
                                    "--engine", "local", "--no-outputs", *args])


def test_batch_preset_config_and_set_in_run_order(tmp_path, ran):
    _fake_seqs(tmp_path / "in", "a", "b")
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps({"joint_opt": {"n_steps": 100, "lr": 0.5}}))
    res = _batch(tmp_path, "--preset", "smoke", "--config", str(cfg_file), "--set", "joint_opt.n_steps=7",
                 "--set", "selection.iou_threshold=0.3")
    assert res.exit_code == 0, res.output
    assert sorted(ran) == ["a", "b"]
    for (cfg,) in ran.values():
        assert cfg.joint_opt.n_steps == 7  # --set wins over the file
        assert cfg.joint_opt.lr == 0.5 and cfg.selection.iou_threshold == 0.3
        assert cfg.refine.enabled is False and cfg.human_fit.steps == recipe("smoke").human_fit.steps  # the preset


def test_batch_fast_is_preset_fast_and_the_default_is_default(tmp_path, ran):
    _fake_seqs(tmp_path / "in", "a")
    assert _batch(tmp_path, "--fast").exit_code == 0
    assert _batch(tmp_path, "--preset", "fast").exit_code == 0  # the same configuration: skipped
    assert _batch(tmp_path).exit_code == 0  # another configuration: run again
    fast, default = ran["a"]
    assert fast == recipe("fast") and default == recipe("default")
    rows = json.loads((tmp_path / "out" / "batch.json").read_text())["sequences"]
    assert [r["status"] for r in rows] == ["done"]


def test_batch_rerun_with_another_set_is_not_skipped(tmp_path, ran):
    _fake_seqs(tmp_path / "in", "a")
    for n in (5, 5, 6):
        assert _batch(tmp_path, "--preset", "smoke", "--set", f"joint_opt.n_steps={n}").exit_code == 0
    assert [c.joint_opt.n_steps for c in ran["a"]] == [5, 6]


def test_batch_manifest_lines_apply_after_set(tmp_path, ran):
    _fake_seqs(tmp_path / "data", "a", "b")
    manifest = tmp_path / "m.txt"
    manifest.write_text('data/a {"joint_opt": {"n_steps": 3}}\ndata/b\n')
    res = CliRunner().invoke(app, ["batch", str(manifest), "--out", str(tmp_path / "out"), "--engine", "local",
                                   "--no-outputs", "--set", "joint_opt.n_steps=9", "--set", "refine.enabled=false"])
    assert res.exit_code == 0, res.output
    assert ran["a"][0].joint_opt.n_steps == 3 and ran["b"][0].joint_opt.n_steps == 9
    assert ran["a"][0].refine.enabled is ran["b"][0].refine.enabled is False


@pytest.mark.parametrize("args, says", [
    (["--preset", "slow"], ["--preset 'slow'", "default, fast, smoke"]),
    (["--fast", "--preset", "smoke"], ["--fast", "--preset smoke"]),
    (["--set", "joint_opt.stepz=3"], ["--set joint_opt: unknown setting 'stepz'"]),
    (["--set", "joint_opt.n_steps"], ["--set takes SECTION.KEY=VALUE"]),
])
def test_batch_bad_flags_are_one_sentence_before_any_folder(tmp_path, ran, args, says):
    _fake_seqs(tmp_path / "in", "a")
    _one_sentence_error(_batch(tmp_path, *args), *says)
    assert ran == {} and not (tmp_path / "out").exists()


def test_batch_config_fields_from_python():
    item = BatchItem("a", Path("a"), {"joint_opt": {"lr": 0.25}}, "m.txt:1")
    cfg = run_config(item, BatchConfig(preset="smoke", settings=("joint_opt.n_steps=4",),
                                       overrides={"selection": {"iou_threshold": 0.2}}))
    assert cfg.joint_opt.n_steps == 4 and cfg.joint_opt.lr == 0.25 and cfg.selection.iou_threshold == 0.2
    assert cfg.refine.enabled is False


# --------------------------------------------------------------------------------- benchmark
def _benchmark(tmp_path, *args):
    return CliRunner().invoke(app, ["benchmark", str(tmp_path / "in"), "--out", str(tmp_path / "out"), *args])


def test_benchmark_preset_config_and_set_under_the_ablations(tmp_path, ran):
    _fake_seqs(tmp_path / "in", "00_a", "01_b")
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps({"joint_opt": {"n_steps": 100, "lr": 0.5}}))
    res = _benchmark(tmp_path, "--stages", "all", "--preset", "smoke", "--config", str(cfg_file),
                     "--set", "joint_opt.n_steps=7", "--set", "refine.enabled=true",
                     "--set", "depth.backend=unidepth", "--depth", "body")
    assert res.exit_code == 0, res.output
    assert sorted(ran) == ["00_a", "01_b"]
    for cfgs in ran.values():
        init, refine, full = cfgs  # the ablations, in ABLATIONS' order
        assert [c.joint_opt.n_steps for c in cfgs] == [0, 0, 7]  # the ablation wins over --set
        assert [c.refine.enabled for c in cfgs] == [False, True, True]
        for c in cfgs:
            assert c.joint_opt.lr == 0.5  # the file
            assert c.human_fit.steps == recipe("smoke").human_fit.steps  # the preset
            assert c.depth.backend == "body"  # --depth after --set
    assert sorted(p.name for p in (tmp_path / "out").glob("benchmark_*.json")) == [
        "benchmark_full.json", "benchmark_init.json", "benchmark_refine.json"]


def test_benchmark_fast_is_preset_fast(tmp_path, ran):
    _fake_seqs(tmp_path / "in", "00_a")
    assert _benchmark(tmp_path, "--fast").exit_code == 0
    assert _benchmark(tmp_path, "--preset", "fast").exit_code == 0
    assert _benchmark(tmp_path).exit_code == 0
    fast, alias, default = ran["00_a"]
    assert fast == alias == recipe("fast") and default == recipe("default")


@pytest.mark.parametrize("args, says", [
    (["--preset", "slow"], ["--preset 'slow'", "default, fast, smoke"]),
    (["--fast", "--preset", "default"], ["--fast", "--preset default"]),
    (["--set", "nope.x=1"], ["--set: unknown setting 'nope'"]),
    (["--set", "joint_opt.n_steps=abc"], ["--set joint_opt.n_steps: 'abc' is not an integer"]),
])
def test_benchmark_bad_flags_are_one_sentence_before_any_sequence(tmp_path, ran, monkeypatch, args, says):
    generated = []
    monkeypatch.setattr("cari4d.synth.generate.generate_sequence", lambda *a, **k: generated.append(a))
    res = CliRunner().invoke(app, ["benchmark", "synth-bench", "--out", str(tmp_path / "out"), *args])
    _one_sentence_error(res, *says)
    assert ran == {} and generated == [] and not (tmp_path / "out").exists()
