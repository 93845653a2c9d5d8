"""Shared by the ablation benchmarks: `cari4d run` of synth-bench sequences under config variants,
sharing the stages a variant does not change, with a resumable JSON of the rows."""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
from datetime import date
from pathlib import Path
from typing import Callable


def run_variant(seq: Path, out: Path, overrides: dict, seed_from: Path | None, fast: bool) -> dict:
    """Run ``seq`` into ``out`` with config ``overrides``; ``seed_from`` (another variant's run
    folder) lends its cache, so that only the stages whose settings differ are recomputed.
    Returns run.json."""
    from cari4d.run.recipes import load_config
    from cari4d.run.runner import run_sequence

    if seed_from is not None and seed_from != out and (seed_from / "cache").is_dir() and not (out / "cache").exists():
        shutil.copytree(seed_from / "cache", out / "cache")
    cfg = load_config(None, fast=fast, overrides=overrides)
    run_sequence(seq, out, cfg, show_progress=False, outputs=False)
    return json.loads((out / "run.json").read_text())


def stage_seconds(info: dict, cpu: bool = False) -> dict:
    """Seconds per stage as run.json records them (the computing run's, for a cached stage): wall,
    or CPU with ``cpu``."""
    key = "cpu_seconds" if cpu else "seconds"
    return {k: v.get("computed_" + key, v.get(key)) for k, v in info["stages"].items()}


def run_all(name: str, seqs: list[Path], variants: list[str], res_file: Path, redo: set[str],
            row_of: Callable[[Path, str], dict], summarise: Callable[[dict], dict], extra: dict,
            show: Callable[[str, str, dict], None]) -> dict:
    """Rows {sequence: {variant: row_of(seq, variant)}}, resumed from ``res_file`` (rows of the
    variants in ``redo`` are recomputed) and written back after each row."""
    rows: dict = json.loads(res_file.read_text())["rows"] if res_file.is_file() else {}
    for seq in seqs:
        for variant in variants:
            if variant in rows.get(seq.name, {}) and variant not in redo:
                continue
            rows.setdefault(seq.name, {})[variant] = row_of(seq, variant)
            commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True).stdout.strip()
            res_file.parent.mkdir(parents=True, exist_ok=True)
            res_file.write_text(json.dumps({
                "benchmark": name, "commit": commit, "date": str(date.today()), "machine": platform.machine(),
                "load_average": os.getloadavg(), **extra, "rows": rows, "summary": summarise(rows)},
                indent=2, default=str))
            show(seq.name, variant, rows[seq.name][variant])
    return rows


def variant_arguments(description: str, out: str, variants: str) -> argparse.ArgumentParser:
    """The options every ablation benchmark takes (more can be added to the parser)."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--data", type=Path, required=True, help="the synth-bench folder")
    ap.add_argument("--out", type=Path, default=Path(out))
    ap.add_argument("--only", default="00,02,04,05,09,10")
    ap.add_argument("--variants", default=variants)
    ap.add_argument("--full", action="store_true", help="the default preset instead of the fast one")
    ap.add_argument("--redo", default="", help="variants to rerun although the JSON has them")
    return ap


def seeded_split_arguments(description: str, out: str, variants: str,
                           seed_help: str = "earlier runs SEQ_on whose caches are reused") -> argparse.ArgumentParser:
    """`variant_arguments` plus ``--seed-runs`` and ``--split`` (the named split DATA holds)."""
    ap = variant_arguments(description, out, variants)
    ap.add_argument("--seed-runs", type=Path, default=None, help=seed_help)
    ap.add_argument("--split", default="synth-bench", help="the named split DATA holds (synth-bench, synth-flip)")
    return ap


def split_of(args) -> list[Path]:
    """The sequences of ``args.split`` under DATA's parent that ``args.only`` names."""
    from cari4d.apps.benchmark import split_sequences

    return split_sequences(args.split, args.data.parent, only=args.only.split(","))


def metric_means(got: list[dict], keys) -> dict:
    """Per key the mean over the rows' paper-protocol means (None when no row has it), and the
    object track's seconds per frame."""
    import numpy as np

    out = {}
    for key in keys:
        vals = [g["means"].get(key) for g in got if g["means"].get(key) is not None]
        out[key] = float(np.mean(vals)) if vals else None
    out["object_track_seconds_per_frame"] = float(np.mean([g["object_track_seconds_per_frame"] for g in got]))
    return out


def sequence_view(seq: Path, dst: Path, keep: Callable[[str], bool]) -> Path:
    """``dst``: a view of the sequence folder ``seq`` by symbolic links to the entries whose name
    ``keep`` accepts (a sequence without its depth, its mesh, ...)."""
    dst.mkdir(parents=True, exist_ok=True)
    for item in seq.iterdir():
        if keep(item.name) and not (dst / item.name).exists():
            (dst / item.name).symlink_to(item.resolve())
    return dst

