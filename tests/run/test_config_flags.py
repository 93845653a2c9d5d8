"""Flags generated from the typed configuration (`cari4d.run.config_flags`): every field of
RunConfig is ``--section.key VALUE`` on `cari4d run` and `cari4d config show`, checked like --set,
with one sentence naming the flag when it is wrong."""

import json
from types import SimpleNamespace

import pytest
from typer.testing import CliRunner

from cari4d.cli import app
from cari4d.core.errors import InputError
from cari4d.run.config import RunConfig
from cari4d.run.config_flags import flag_rows, settings_from_flags
from cari4d.run.recipes import load_config, recipe


def test_the_forms_of_a_flag_become_set_items():
    assert settings_from_flags(["--joint-opt.n-steps", "7", "--joint_opt.lr=0.5", "--temporal.enabled",
                                "--no-refine.enabled", "--overlay-stride", "2", "--alignment.refit-lr", "-0.1"]) == [
        "joint_opt.n_steps=7", "joint_opt.lr=0.5", "temporal.enabled=true", "refine.enabled=false",
        "overlay_stride=2", "alignment.refit_lr=-0.1"]
    # a true/false field also takes a value; a bare one before another flag is true
    assert settings_from_flags(["--temporal.enabled", "false", "--rrd-depth", "--overlay-stride=3"]) == [
        "temporal.enabled=false", "rrd_depth=true", "overlay_stride=3"]


def test_every_setting_has_a_flag_that_sets_it():
    """Each listed flag, given a value of its field's own kind, lands on exactly that field."""
    base = recipe("default")
    rows = flag_rows(base)
    assert len(rows) > 300 and len({flag for flag, _, _ in rows}) == len(rows)
    checked = 0
    for flag, kind, value in rows:
        if kind not in ("int", "float", "bool"):
            continue
        new = {"int": "3", "float": "0.25", "bool": "false" if value == "True" else "true"}[kind]
        (item,) = settings_from_flags([flag, new], base)
        path = item.partition("=")[0]
        cfg = load_config(settings=[item])
        node = cfg
        for part in path.split("."):
            node = getattr(node, part)
        assert node == json.loads(new), (flag, node)
        checked += 1
    assert checked > 250


@pytest.mark.parametrize("args, says", [
    (["--joint-opt.n-stepz", "3"], "--joint-opt.n-stepz: there is no setting 'n_stepz' in joint_opt"),
    (["--bogus", "1"], "--bogus is neither an option of this command (see --help) nor a setting"),
    (["--bogus.x", "1"], "--bogus.x: there is no setting 'bogus' at the top level"),
    (["--joint-opt", "3"], "--joint-opt is a group of settings"),
    (["--temporal.enabled.x", "1"], "temporal.enabled is one setting, not a group"),
    (["--joint-opt.n-steps"], "--joint-opt.n-steps needs a value"),
    (["--no-joint-opt.n-steps"], "only true/false settings take a bare flag or --no-"),
    (["--joint-opt.n-steps", "abc"], "--joint-opt.n-steps: 'abc' is not an integer (now 300)"),
    (["--joint-opt.n-steps", "true"], "--joint-opt.n-steps: True is not an integer"),
    (["--joint-opt.n-steps", "2.5"], "--joint-opt.n-steps: 2.5 is not an integer"),
    (["--temporal.enabled", "1"], "--temporal.enabled: 1 is not true or false"),
    (["--depth.backend", "lidar"], "--depth.backend: 'lidar' is not one of 'auto', 'sensor', 'body', 'unidepth'"),
    (["stray"], "unexpected argument 'stray'"),
])
def test_a_wrong_flag_is_one_sentence_naming_it(args, says):
    with pytest.raises(InputError) as err:
        settings_from_flags(args, RunConfig())
    assert says in str(err.value)


def test_run_and_config_show_take_the_generated_flags_after_set(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr("cari4d.apps.run.run_sequence", lambda seq, out, cfg, **kw: seen.append(cfg)
                        or SimpleNamespace(num_frames=3))
    res = CliRunner().invoke(app, ["run", str(tmp_path / "clip.mp4"), "--out", str(tmp_path / "o"), "--preset", "fast",
                                   "--set", "joint_opt.n_steps=5", "--joint-opt.n-steps", "7",
                                   "--no-temporal.enabled", "--depth", "body"])
    assert res.exit_code == 0, res.output
    (cfg,) = seen
    assert cfg.joint_opt.n_steps == 7 and not cfg.temporal.enabled and cfg.depth.backend == "body"
    assert cfg.human_fit == recipe("fast").human_fit  # the preset still underneath

    res = CliRunner().invoke(app, ["config", "show", "--selection.iou-threshold=0.3"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["selection"]["iou_threshold"] == 0.3

    res = CliRunner().invoke(app, ["run", str(tmp_path / "clip.mp4"), "--out", str(tmp_path / "o"),
                                   "--joint-opt.n-stepz", "7"])
    assert res.exit_code == 1 and res.output.startswith("error: --joint-opt.n-stepz") and "Traceback" not in res.output
    assert len(seen) == 1


def test_config_flags_lists_every_setting_with_its_type_and_the_presets_value():
    res = CliRunner().invoke(app, ["config", "flags", "--preset", "fast"])
    assert res.exit_code == 0, res.output
    lines = {ln.split()[0]: ln.split()[1:] for ln in res.output.splitlines()}
    assert len(lines) == len(flag_rows(RunConfig()))
    assert lines["--joint-opt.n-steps"] == ["int", str(recipe("fast").joint_opt.n_steps)]
    assert lines["--depth.backend"] == ["auto|sensor|body|unidepth", "'auto'"]
