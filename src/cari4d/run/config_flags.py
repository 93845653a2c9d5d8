"""Flags generated from the typed configuration: every field of `RunConfig` is a flag.

``--joint-opt.n-steps 500`` (or ``=500``; hyphens and underscores alike) is ``--set
joint_opt.n_steps=500``; a true/false field is also set by the bare flag (``--temporal.enabled``)
and cleared by ``--no-`` before it (``--no-temporal.enabled``). The flags are read from the
dataclasses, so a field added to a stage's config is a flag without touching the command line;
`flag_rows` lists them for ``cari4d config flags``. The values go through the same checks as
``--set`` (`cari4d.run.config.apply_overrides`).
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Sequence

from cari4d.core.errors import InputError
from cari4d.run.config import RunConfig, choices

_LIST_HINT = "`cari4d config flags` lists every setting"


def _flag(path: str) -> str:
    return "--" + path.replace("_", "-")


def _field_type(cls: type, name: str) -> str:
    hint = typing.get_type_hints(cls)[name]
    allowed = choices(cls, name)
    if allowed is not None:
        return "|".join(map(str, allowed))
    text = getattr(hint, "__name__", None) if typing.get_origin(hint) is None else None
    return text or str(hint).replace("typing.", "")


def _leaves(obj, prefix: str = ""):
    """(dotted path, owning dataclass type, field name, value) of every non-dataclass field."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        path = prefix + f.name
        if dataclasses.is_dataclass(value):
            yield from _leaves(value, path + ".")
        elif not f.metadata.get("output"):  # written by a stage (its timings), not a setting
            yield path, type(obj), f.name, value


def flag_rows(cfg: RunConfig) -> list[tuple[str, str, str]]:
    """(flag, type, value in ``cfg``) of every setting, in the config's order."""
    return [(_flag(path), _field_type(cls, name), repr(value)) for path, cls, name, value in _leaves(cfg)]


def _resolve(name: str, cfg: RunConfig) -> tuple[str, bool]:
    """A flag's name (without ``--``) -> (dotted field path, whether the field is true/false)."""
    node, parts, path = cfg, name.replace("-", "_").split("."), []
    for part in parts:
        if not dataclasses.is_dataclass(node):
            raise InputError(f"--{name}: {'.'.join(path)} is one setting, not a group; {_LIST_HINT}.")
        known = [f.name for f in dataclasses.fields(node)]
        if part not in known and not path and len(parts) == 1:
            raise InputError(f"--{name} is neither an option of this command (see --help) nor a setting "
                             f"(top-level settings: {', '.join(known)}); {_LIST_HINT}.")
        if part not in known:
            where = f"in {'.'.join(path)}" if path else "at the top level"
            raise InputError(f"--{name}: there is no setting {part!r} {where} (known: {', '.join(known)}); "
                             f"{_LIST_HINT}.")
        path.append(part)
        node = getattr(node, part)
    if dataclasses.is_dataclass(node):
        raise InputError(f"--{name} is a group of settings; set one inside it, e.g. "
                         f"{_flag('.'.join(path + [dataclasses.fields(node)[0].name]))}; {_LIST_HINT}.")
    return ".".join(path), isinstance(node, bool)


def _checked(item: str, path: str, cfg: RunConfig) -> str:
    """``item`` when its value suits the field; else the ``--set`` check's sentence, naming the flag."""
    from cari4d.run.config import apply_overrides
    from cari4d.run.recipes import parse_settings

    try:
        apply_overrides(cfg, parse_settings([item]), "--set")
    except InputError as err:
        raise InputError(str(err).replace(f"--set {path}", _flag(path), 1)) from None
    return item


def settings_from_flags(args: Sequence[str], cfg: RunConfig | None = None) -> list[str]:
    """The command line's generated flags (what the named options left) as ``--set`` items."""
    cfg = cfg or RunConfig()
    items, i = [], 0
    while i < len(args):
        token = args[i]
        if not token.startswith("--") or len(token) == 2:
            raise InputError(f"unexpected argument {token!r}; `cari4d run --help` lists the options and "
                             f"{_LIST_HINT} (as --SECTION.KEY VALUE).")
        name, eq, value = token[2:].partition("=")
        negated = name.startswith(("no-", "no_")) and not eq
        path, is_bool = _resolve(name[3:] if negated else name, cfg)
        if negated or (is_bool and not eq and (i + 1 == len(args) or args[i + 1].startswith("--"))):
            if not is_bool:
                raise InputError(f"{token} needs a value ({_flag(path)} VALUE); only true/false settings "
                                 "take a bare flag or --no-.")
            raw, used = ("false" if negated else "true"), 1
        elif eq:
            raw, used = value, 1
        elif i + 1 < len(args):
            raw, used = args[i + 1], 2
        else:
            raise InputError(f"{token} needs a value ({_flag(path)} VALUE).")
        items.append(_checked(f"{path}={raw}", path, cfg))
        i += used
    return items
