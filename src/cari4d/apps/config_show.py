"""`cari4d config show`: the configuration a run would use, as JSON, from the same flags as
`cari4d run` (``--preset``, ``--config``, ``--set``) in the same order, without running anything."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from cari4d.run.config import config_as_dict
from cari4d.run.recipes import load_config


def effective_config(preset: str | None = None, config_path: Path | None = None, settings=(),
                     device: str = "cpu") -> dict:
    """The `RunConfig` of recipe ``preset``, the ``--config`` file and the ``--set`` options, as a dict."""
    return config_as_dict(load_config(config_path, device=device, preset=preset, settings=settings))


def show_config_cli(preset: str | None = None, config_path: Path | None = None, settings=(),
                    device: str = "cpu") -> None:
    text = json.dumps(effective_config(preset, config_path, settings, device), indent=2, default=str)
    sys.stdout.write(text + "\n")
