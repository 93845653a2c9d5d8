"""The stage registry, the recipes and the typed choices of the run configuration."""

import dataclasses
from dataclasses import replace

import pytest

from cari4d.core.errors import InputError
from cari4d.run import registry
from cari4d.run.config import RunConfig, apply_overrides, choices
from cari4d.run.recipes import DESCRIPTIONS, RECIPES, load_config, recipe, recipe_overrides


def test_every_stage_reads_only_earlier_stages_and_known_sections():
    fields = {f.name for f in dataclasses.fields(RunConfig)}
    assert len(set(registry.NAMES)) == len(registry.NAMES)
    for i, stage in enumerate(registry.STAGES):
        assert set(stage.inputs) <= set(registry.NAMES[:i]), stage.name
        assert set(stage.sections) <= fields, stage.name
        assert callable(stage.run) and stage.summary


def test_settings_hold_the_device_the_body_model_and_the_named_sections():
    cfg = RunConfig(device="cpu", body_model="smplh")
    s = registry.settings(cfg, "object_track")
    assert s == {"device": "cpu", "body_model": "smplh", "input": cfg.input, "pose_backend": "builtin",
                 "pose": cfg.pose, "selection": cfg.selection}
    # the depth settings reach the stages that read depth through the depth stage's key
    assert registry.settings(cfg, "depth")["depth"] == cfg.depth
    assert all("depth" in registry.stage(n).inputs for n in ("object_shape", "scale", "object_track",
                                                             "human_align", "refine"))
    # the body depth source reads the body fit; a sensor run's depth stage does not (its object
    # stages must not be recomputed when the body fit changes)
    assert registry.inputs(cfg, "depth") == ()
    body = RunConfig(depth=replace(cfg.depth, backend="body"))
    assert registry.inputs(body, "depth") == ("human_fit", "human_observe")
    # the scale search runs the pose generator too: changing its backend recomputes it
    assert "pose_backend" in registry.settings(cfg, "scale")


def test_recipes_are_fresh_typed_instances_with_small_diffs():
    assert set(RECIPES) == set(DESCRIPTIONS) == {"default", "fast", "smoke"}
    fast = recipe("fast")
    assert isinstance(fast, RunConfig)
    assert (fast.human_fit.steps, fast.human_fit.init_iters, fast.joint_opt.n_steps) == (20, 100, 300)
    fast.joint_opt.n_steps = 1  # a caller's copy: the next one is untouched
    assert recipe("fast").joint_opt.n_steps == 300
    assert recipe_overrides("fast") == {"human_fit": {"steps": 20, "init_iters": 100}}
    smoke = recipe_overrides("smoke")
    assert smoke["refine"] == {"enabled": False} and smoke["joint_opt"]["n_steps"] == 10
    assert apply_overrides(RunConfig(), smoke) == recipe("smoke")
    assert load_config(fast=True) == recipe("fast") and load_config() == recipe("default")
    with pytest.raises(InputError, match="Unknown recipe"):
        recipe("slow")


def test_choices_are_literals_checked_by_the_overrides():
    assert choices(RunConfig, "body_model") == ("anny", "smplh")
    assert choices(RunConfig, "device") is None
    cfg = load_config(overrides={"joint_opt": {"lr_schedule": "cosine"}, "depth": {"backend": "unidepth"}})
    assert (cfg.joint_opt.lr_schedule, cfg.depth.backend) == ("cosine", "unidepth")
    with pytest.raises(InputError, match=r"joint_opt\.rotation_param: 'quat' is not one of 'rotvec', '6d'"):
        load_config(overrides={"joint_opt": {"rotation_param": "quat"}})
    with pytest.raises(InputError, match="pose_backend"):
        load_config(overrides={"pose_backend": "megapose"})


def test_coconet_training_defaults_are_the_shipped_recipe():
    from cari4d.coconet.train import TrainConfig

    cfg = TrainConfig()
    assert (cfg.steps, cfg.normalise_targets) == (1200, True)
    assert (cfg.data.window, cfg.data.stride, cfg.data.draws) == (16, 8, 3)


def test_the_architecture_page_lists_the_registry():
    """docs/architecture.md's stage table: the registry's stages, in order, with their inputs and sections."""
    import re
    from pathlib import Path

    page = (Path(__file__).resolve().parents[2] / "docs" / "architecture.md").read_text()
    rows = []
    for line in page.split("## Stages and data flow")[1].split("\n## ")[0].splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and re.fullmatch(r"`\w+`", cells[0]):
            rows.append((cells[0].strip("`"), tuple(re.findall(r"`(\w+)`", cells[1])),
                         tuple(re.findall(r"`(\w+)`", cells[2]))))
    # the page lists every input a stage may read: those of the body depth source included
    body = RunConfig(depth=replace(RunConfig().depth, backend="body"))
    assert rows == [(s.name, registry.inputs(body, s.name), s.sections) for s in registry.STAGES]
