"""`cari4d run`: one sequence, with the config file, preset and device of the command line."""

from __future__ import annotations

from pathlib import Path

from cari4d.run.recipes import load_config
from cari4d.run.runner import run_sequence


def run_cli(seq: Path, out: Path, from_stage=None, config_path=None, device="cpu", fast=False, outputs=True) -> None:
    from rich.console import Console

    cfg = load_config(config_path, device=device, fast=fast)
    track = run_sequence(seq, out, cfg, from_stage=from_stage, outputs=outputs)
    Console().print(f"[green]done[/]: {track.num_frames} frames -> {out / 'result.npz'}")
