"""`cari4d run`: one sequence or video, with the config file, preset, device and input flags of the
command line. The order: the preset (``--preset``, ``--fast``), the ``--config`` file, the ``--set``
options and the flags generated from the config (``--joint-opt.n-steps 500``), then the named flags
(``--depth``, ``--body-model``, ...)."""

from __future__ import annotations

import json
from pathlib import Path

from cari4d.core.errors import InputError
from cari4d.run.recipes import load_config
from cari4d.run.runner import run_sequence


def flag_overrides(depth=None, fov=None, fx=None, max_size=None, object_mask=None, object_mesh=None,
                   object_box=None, object_point=None, object_frame=None, shape=None, rrd_depth=False,
                   body_model=None) -> dict:
    """The nested config overrides of the input flags that were given (a flag left out keeps the
    config file's value); a depth source, shape or body model that does not exist is one sentence
    naming its flag (`_choice`)."""
    from dataclasses import replace

    from cari4d.io.input_options import InputOptions, validate_input_options
    from cari4d.object.prompt import parse_box, parse_point

    given = {k: v for k, v in (("max_size", max_size), ("fov_deg", fov), ("fx", fx),
                               ("object_mask", None if object_mask is None else str(object_mask)),
                               ("object_box", None if object_box is None else parse_box(object_box)),
                               ("object_point", None if object_point is None else parse_point(object_point)),
                               ("object_frame", object_frame)) if v is not None}
    validate_input_options(replace(InputOptions(), **given))
    out: dict = {"input": given} if given else {}
    if depth is not None:
        out["depth"] = {"backend": _choice("--depth", ("depth", "backend"), depth)}
    if object_mesh is not None:
        out["object_template"] = str(object_mesh)
    if shape is not None:
        out["object_shape"] = {"backend": _choice("--shape", ("object_shape", "backend"), shape)}
    if rrd_depth:
        out["rrd_depth"] = True
    if body_model is not None:
        out["body_model"] = _choice("--body-model", ("body_model",), body_model)
    return out


def _choice(flag: str, path: tuple[str, ...], value: str) -> str:
    """``value`` of ``flag``, checked against the choices of the `RunConfig` field at ``path``
    (`apply_overrides` would check them too, but its message names the config key, not the flag)."""
    from cari4d.run.config import RunConfig, choices

    owner = RunConfig()
    for name in path[:-1]:
        owner = getattr(owner, name)
    allowed = choices(type(owner), path[-1])
    if allowed is not None and value not in allowed:
        raise InputError(f"{flag} {value!r} is not one of {', '.join(allowed)}.")
    return value


def run_cli(seq: Path, out: Path, from_stage=None, config_path=None, device="cpu", fast=False, outputs=True,
            preset=None, settings=(), config_flags=(), **flags) -> None:
    """``config_flags``: the generated --SECTION.KEY flags (`cari4d.run.config_flags`), after --set."""
    from rich.console import Console

    from cari4d.run.config_flags import settings_from_flags

    cfg = load_config(config_path, device=device, fast=fast, preset=preset,
                      settings=[*settings, *settings_from_flags(config_flags)], overrides=flag_overrides(**flags))
    track = run_sequence(seq, out, cfg, from_stage=from_stage, outputs=outputs)
    # a long video's windowed run returns no track (it is never whole in memory): run.json says
    frames = track.num_frames if track is not None else json.loads((out / "run.json").read_text())["frames"]
    Console().print(f"[green]done[/]: {frames} frames -> {out / 'result.npz'}")
