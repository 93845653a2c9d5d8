"""Named run configurations ("recipes"), each a `RunConfig` that differs from the default in a few
fields, and `load_config`, which starts from one and applies a JSON file and overrides on top.

`recipe(name)` builds a fresh instance every call: a recipe is never mutated in place, so a caller
may change its copy freely. `recipe_overrides(name)` gives the same difference as the nested dict a
``--config`` file or a batch manifest line would hold. ``cari4d run --preset NAME`` picks one
(``--fast``: ``--preset fast``); ``--set SECTION.KEY=VALUE`` options (`parse_settings`) apply after
the ``--config`` file.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Sequence

from cari4d.core.errors import InputError
from cari4d.run.config import RunConfig, apply_overrides


def _fast(base: RunConfig) -> RunConfig:
    return replace(base, human_fit=replace(base.human_fit, steps=20, init_iters=100))


def _smoke(base: RunConfig) -> RunConfig:
    return replace(
        base,
        joint_opt=replace(base.joint_opt, n_steps=10, n_pen_points=1000, n_contact_points=200),
        human_fit=replace(base.human_fit, steps=10, init_iters=10),
        temporal=replace(base.temporal, fit_iters=10),
        refine=replace(base.refine, enabled=False),
        pose=replace(base.pose, n_views=6, n_inplane=2, roi_size=32, icp_refine_top=2, num_output=2,
                     rgb_refine_top=1, icp_iters=3, icp_coarse_iters=1, model_points=500, icp_points=150,
                     icp_coarse_points=60),
        selection=replace(base.selection, reregister_attempts=1),
        scale=replace(base.scale, coarse_n=5, top_k=1, fine_n=2, extra_passes=0, mesh_samples=1000,
                      max_obs_points=1000),
    )


RECIPES: dict[str, Callable[[RunConfig], RunConfig]] = {
    "default": lambda base: base,
    "fast": _fast,
    "smoke": _smoke,
}
DESCRIPTIONS: dict[str, str] = {
    "default": "the method as documented (docs/method.md), with 300 joint-optimisation steps",
    "fast": "fewer body-fit steps (20 instead of 100): quick looks, the demo, tests",
    "smoke": "minimal work per stage, CoCoNet off: checks the machinery (batch tests), not the method",
}


def recipe(name: str, device: str = "cpu") -> RunConfig:
    """A fresh `RunConfig` of recipe ``name``."""
    if name not in RECIPES:
        raise InputError(f"Unknown recipe {name!r}; choose one of {', '.join(RECIPES)}.")
    return RECIPES[name](RunConfig(device=device))


def _difference(cfg: Any, base: Any) -> dict:
    out = {}
    for f in dataclasses.fields(cfg):
        value, default = getattr(cfg, f.name), getattr(base, f.name)
        if dataclasses.is_dataclass(value):
            sub = _difference(value, default)
            if sub:
                out[f.name] = sub
        elif value != default:
            out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


def recipe_overrides(name: str) -> dict:
    """Recipe ``name`` as the nested overrides of the default that `apply_overrides` takes."""
    return _difference(recipe(name), recipe("default"))


def preset_name(preset: str | None = None, fast: bool = False) -> str:
    """The recipe that ``--preset`` / ``--fast`` name (``--fast`` is ``--preset fast``); default: default."""
    if preset is None:
        return "fast" if fast else "default"
    if preset not in RECIPES:
        raise InputError(f"--preset {preset!r} is not a preset; choose one of {', '.join(RECIPES)}.")
    if fast and preset != "fast":
        raise InputError(f"--fast is --preset fast, which contradicts --preset {preset}; give one of them.")
    return preset


def _set_value(raw: str) -> Any:
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def parse_settings(items: Sequence[str] | None) -> dict:
    """``--set SECTION.KEY=VALUE`` options as the nested overrides `apply_overrides` takes. A value
    is JSON where it parses as JSON (``500``, ``0.4``, ``true``, ``null``, ``[1, 2]``, ``"5"``),
    else the plain string (``cosine``); a later option for the same key wins."""
    out: dict = {}
    for item in items or ():
        key, sep, raw = item.partition("=")
        parts = key.strip().split(".")
        if not sep or not all(p.strip() for p in parts):
            raise InputError(f"--set takes SECTION.KEY=VALUE (e.g. --set joint_opt.n_steps=500), not {item!r}.")
        node = out
        for i, part in enumerate(parts[:-1]):
            node = node.setdefault(part.strip(), {})
            if not isinstance(node, dict):
                raise InputError(f"--set {item!r}: an earlier --set gave {'.'.join(parts[:i + 1])} a value, "
                                 "not settings inside it.")
        node[parts[-1].strip()] = _set_value(raw.strip())
    return out


def load_config(path: str | Path | None = None, device: str = "cpu", fast: bool = False,
                overrides: dict | None = None, preset: str | None = None,
                settings: Sequence[str] | None = None) -> RunConfig:
    """Recipe ``preset`` (None: default, or fast with ``fast``), then the JSON file at ``path``,
    then the ``--set`` options ``settings`` (`parse_settings`), then ``overrides``."""
    cfg = recipe(preset_name(preset, fast), device=device)
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise InputError(f"Config file {p} does not exist; give a JSON file of overrides.")
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"Config file {p} is not valid JSON ({exc.msg} at line {exc.lineno}).") from None
        cfg = apply_overrides(cfg, data, str(p))
    if settings:
        cfg = apply_overrides(cfg, parse_settings(settings), "--set")
    if overrides:
        cfg = apply_overrides(cfg, overrides, "overrides")
    return cfg
