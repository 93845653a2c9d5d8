"""`cari4d config show`: the configuration a run would use, as JSON, from the same flags as
`cari4d run` (``--preset``, ``--config``, ``--set``, the generated ``--SECTION.KEY``) in the same
order, without running anything; `cari4d config flags`: every setting as its generated flag."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from cari4d.run.config import config_as_dict
from cari4d.run.config_flags import flag_rows, settings_from_flags
from cari4d.run.recipes import load_config


def effective_config(preset: str | None = None, config_path: Path | None = None, settings=(),
                     device: str = "cpu", config_flags=()) -> dict:
    """The `RunConfig` of recipe ``preset``, the ``--config`` file, the ``--set`` options and the
    generated flags, as a dict."""
    settings = [*settings, *settings_from_flags(config_flags)]
    return config_as_dict(load_config(config_path, device=device, preset=preset, settings=settings))


def show_config_cli(preset: str | None = None, config_path: Path | None = None, settings=(),
                    device: str = "cpu", config_flags=()) -> None:
    text = json.dumps(effective_config(preset, config_path, settings, device, config_flags), indent=2, default=str)
    sys.stdout.write(text + "\n")


def list_flags_cli(preset: str | None = None) -> None:
    """One line per setting: its flag, its type (the choices of a fixed set) and the preset's value."""
    rows = flag_rows(load_config(preset=preset))
    w_flag, w_kind = (max(len(row[i]) for row in rows) for i in (0, 1))
    sys.stdout.write("".join(f"{flag:<{w_flag}}  {kind:<{w_kind}}  {value}\n" for flag, kind, value in rows))
