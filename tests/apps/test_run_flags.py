"""The configuration flags of `cari4d run` / `cari4d demo` and `cari4d config show`: --preset (with
--fast as its alias), --set SECTION.KEY=VALUE after --config, --body-model; bad values are one
sentence naming the flag and the choices, before any work. The pipeline itself is replaced by a
stand-in that records the configuration it was given."""

import json
from types import SimpleNamespace

import pytest
from typer.testing import CliRunner

from cari4d.cli import app
from cari4d.core.errors import InputError
from cari4d.run.recipes import load_config, parse_settings, recipe


@pytest.fixture
def ran(monkeypatch):
    """The RunConfig each `cari4d run` passed to the runner."""
    seen = []

    def fake_run_sequence(seq, out, cfg, **kwargs):
        seen.append(cfg)
        return SimpleNamespace(num_frames=3)

    monkeypatch.setattr("cari4d.apps.run.run_sequence", fake_run_sequence)
    return seen


def _run(tmp_path, *args):
    return CliRunner().invoke(app, ["run", str(tmp_path / "clip.mp4"), "--out", str(tmp_path / "o"), *args])


def _one_sentence_error(res, *says):
    assert res.exit_code == 1, res.output
    assert "Traceback" not in res.output
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    for s in says:
        assert s in res.output, res.output


def test_preset_picks_the_recipe_and_fast_is_its_alias(tmp_path, ran):
    for args in (["--preset", "smoke"], ["--preset", "fast"], ["--fast"], ["--fast", "--preset", "fast"], []):
        assert _run(tmp_path, *args).exit_code == 0
    smoke, fast, alias, both, default = ran
    assert smoke == recipe("smoke") and default == recipe("default")
    assert fast == alias == both == recipe("fast")


def test_unknown_preset_is_one_sentence_naming_the_choices(tmp_path, ran):
    _one_sentence_error(_run(tmp_path, "--preset", "slow"), "--preset 'slow'", "default, fast, smoke")
    _one_sentence_error(_run(tmp_path, "--fast", "--preset", "smoke"), "--fast", "--preset smoke")
    assert ran == []


def test_set_applies_after_the_config_file_and_parses_json(tmp_path, ran):
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps({"joint_opt": {"n_steps": 100, "lr": 0.5}, "selection": {"iou_threshold": 0.3}}))
    res = _run(tmp_path, "--preset", "fast", "--config", str(cfg_file), "--set", "joint_opt.n_steps=7",
               "--set", "joint_opt.lr_schedule=cosine", "--set", "refine.enabled=false",
               "--set", "object_template=mesh.obj", "--set", "input.object_box=[1, 2, 30, 40]")
    assert res.exit_code == 0, res.output
    (cfg,) = ran
    assert cfg.joint_opt.n_steps == 7  # --set wins over the file
    assert cfg.joint_opt.lr == 0.5 and cfg.selection.iou_threshold == 0.3  # the file's other values stay
    assert cfg.human_fit.steps == recipe("fast").human_fit.steps  # the preset underneath
    assert cfg.joint_opt.lr_schedule == "cosine" and cfg.refine.enabled is False
    assert cfg.object_template == "mesh.obj" and tuple(cfg.input.object_box) == (1, 2, 30, 40)


def test_named_flags_apply_after_set(tmp_path, ran):
    assert _run(tmp_path, "--set", "depth.backend=unidepth", "--depth", "body").exit_code == 0
    assert ran[0].depth.backend == "body"


@pytest.mark.parametrize("setting, says", [
    ("joint_opt.stepz=3", "--set joint_opt: unknown setting 'stepz'; known:"),
    ("jointopt.n_steps=3", "--set: unknown setting 'jointopt'; known:"),
    ("joint_opt.n_steps=abc", "--set joint_opt.n_steps: 'abc' is not an integer"),
    ("depth.backend=lidar", "--set depth.backend: 'lidar' is not one of"),
    ("joint_opt=3", "--set joint_opt is a group of settings"),
    ("joint_opt.n_steps", "--set takes SECTION.KEY=VALUE"),
    ("=3", "--set takes SECTION.KEY=VALUE"),
])
def test_bad_set_is_one_sentence_before_any_work(tmp_path, ran, setting, says):
    _one_sentence_error(_run(tmp_path, "--set", setting), says)
    assert ran == [] and not (tmp_path / "o").exists()


def test_body_model(tmp_path, ran):
    assert _run(tmp_path, "--body-model", "smplh").exit_code == 0
    assert ran[0].body_model == "smplh"
    _one_sentence_error(_run(tmp_path, "--body-model", "smpl"), "--body-model 'smpl'", "anny, smplh")
    assert len(ran) == 1


def test_parse_settings_values_and_nesting():
    got = parse_settings(["joint_opt.n_steps=500", "joint_opt.lr=1e-3", "refine.enabled=true", "a.b.c=null",
                          "s=cosine", "q=\"5\"", "lst=[1,2]", "joint_opt.n_steps=600", "x.y= two words "])
    assert got == {"joint_opt": {"n_steps": 600, "lr": 1e-3}, "refine": {"enabled": True}, "a": {"b": {"c": None}},
                   "s": "cosine", "q": "5", "lst": [1, 2], "x": {"y": "two words"}}
    assert parse_settings(None) == {} and parse_settings([]) == {}
    with pytest.raises(InputError, match="earlier --set"):
        parse_settings(["a=1", "a.b=2"])
    assert load_config(settings=["joint_opt.n_steps=9"]).joint_opt.n_steps == 9


def test_config_show_prints_the_effective_configuration(tmp_path):
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps({"joint_opt": {"n_steps": 100}, "selection": {"iou_threshold": 0.3}}))
    res = CliRunner().invoke(app, ["config", "show", "--preset", "smoke", "--config", str(cfg_file),
                                   "--set", "joint_opt.n_steps=42", "--set", "body_model=smplh"])
    assert res.exit_code == 0, res.output
    shown = json.loads(res.output)
    assert shown["joint_opt"]["n_steps"] == 42 and shown["selection"]["iou_threshold"] == 0.3
    assert shown["body_model"] == "smplh" and shown["refine"]["enabled"] is False  # the smoke recipe
    assert json.loads(CliRunner().invoke(app, ["config", "show"]).output)["joint_opt"]["n_steps"] == \
        recipe("default").joint_opt.n_steps


def test_config_show_errors_are_one_sentence():
    _one_sentence_error(CliRunner().invoke(app, ["config", "show", "--preset", "slow"]), "default, fast, smoke")
    _one_sentence_error(CliRunner().invoke(app, ["config", "show", "--set", "nope.x=1"]), "unknown setting 'nope'")


def test_demo_takes_preset_set_and_body_model(tmp_path, monkeypatch):
    seen = []

    def fake_run_sequence(seq, out, cfg, **kwargs):
        seen.append(cfg)
        out.mkdir(parents=True)
        (out / "run.json").write_text(json.dumps({"metrics": {}, "total_seconds": 1.0}))

    monkeypatch.setattr("cari4d.synth.generate_sequence", lambda *a, **k: None)
    monkeypatch.setattr("cari4d.run.runner.run_sequence", fake_run_sequence)
    out = tmp_path / "demo"
    assert CliRunner().invoke(app, ["demo", "--out", str(out / "a")]).exit_code == 0
    res = CliRunner().invoke(app, ["demo", "--out", str(out / "b"), "--preset", "smoke",
                                   "--set", "joint_opt.n_steps=4", "--body-model", "smplh", "--joint-opt.lr", "0.5"])
    assert res.exit_code == 0, res.output
    assert seen[0] == recipe("fast")  # the demo's default preset
    assert seen[1].joint_opt.n_steps == 4 and seen[1].refine.enabled is False and seen[1].body_model == "smplh"
    assert seen[1].joint_opt.lr == 0.5  # a flag generated from the config
    bad = CliRunner().invoke(app, ["demo", "--out", str(out / "c"), "--preset", "slow"])
    _one_sentence_error(bad, "--preset 'slow'")
    assert not (out / "c").exists()  # before generating anything


def test_the_help_names_every_preset():
    from cari4d.cli import PRESETS
    from cari4d.run.recipes import RECIPES

    assert PRESETS == ", ".join(RECIPES)
