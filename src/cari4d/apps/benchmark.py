"""`cari4d benchmark`: the pipeline over every sequence of a split, with the stage ablations.

Ablations (the paper's Table 4 rows on our data): ``init`` (object selection + human alignment),
``refine`` (+ CoCoNet), ``full`` (+ joint optimisation), ``all`` (the three, sharing the cached
upstream stages of each sequence).
"""

from __future__ import annotations

import json
from pathlib import Path

from cari4d.core.errors import InputError

ABLATIONS = {
    "init": {"refine": {"enabled": False}, "joint_opt": {"n_steps": 0}},
    "refine": {"joint_opt": {"n_steps": 0}},
    "full": {},
}


def _picked(name: str, only: list[str] | None) -> bool:
    return only is None or any(name == o or name.startswith(f"{o}_") for o in only)


def split_sequences(split: str, data_root: Path, limit: int | None = None,
                    only: list[str] | None = None) -> list[Path]:
    """Folders of a named split (generated when missing) or the sequence folders inside ``split``;
    ``only``: sequence names or their leading numbers (``["00", "09_bucket_lift_carry"]``)."""
    p = Path(split)
    if p.is_dir():
        seqs = sorted(q for q in p.iterdir() if (q / "camera.json").is_file() and _picked(q.name, only))
        if not seqs:
            raise InputError(f"{p} contains no sequence folders (each needs camera.json and frames)"
                             + ("" if only is None else f" named {', '.join(only)}") + ".")
        return seqs[:limit]
    from cari4d.synth.generate import SPLITS, generate_spec

    if split not in SPLITS:
        raise InputError(f"{split!r} is neither a folder of sequences nor a named split ({', '.join(SPLITS)}).")
    specs = [spec for spec in SPLITS[split] if _picked(spec["name"], only)]
    if not specs:
        raise InputError(f"--only {','.join(only)} matches no sequence of {split} "
                         f"({', '.join(spec['name'] for spec in SPLITS[split])}).")
    out = []
    for spec in specs[:limit]:
        seq = data_root / split / spec["name"]
        if not (seq / "gt" / "gt.npz").is_file():
            generate_spec(spec, seq)
        out.append(seq)
    return out


def _row_metrics(metrics: dict | None) -> dict | None:
    """run.json's metrics as a benchmark row's: means, camera-frame means and the frame counts."""
    if not metrics:
        return None
    return {"means": metrics["summary"], **{k: metrics[k] for k in ("camera_frame", "counts", "contact_counts")
                                            if k in metrics}}


def run_benchmark(split: str, out: Path, stages: str = "full", limit: int | None = None,
                  fast: bool = False, console=None, only: list[str] | None = None,
                  depth: str | None = None, preset: str | None = None, config_path: str | Path | None = None,
                  settings=()) -> dict[str, dict]:
    """Run every ablation in ``stages`` over the split; returns {ablation: aggregated JSON}.
    Each run's configuration is built as `cari4d run` builds it (recipe ``preset`` or ``fast``, the
    JSON file ``config_path``, the ``--set`` options ``settings``), then the ablation's overrides
    and ``depth``, the depth source of every run (``body`` ignores the sequences' depth/)."""
    from cari4d.run.recipes import load_config
    from cari4d.eval.benchmark import aggregate
    from cari4d.run.runner import run_sequence

    names = list(ABLATIONS) if stages == "all" else [stages]
    unknown = [n for n in names if n not in ABLATIONS]
    if unknown:
        raise InputError(f"--stages {stages!r} is not one of {', '.join(ABLATIONS)} or 'all'.")
    # a bad preset, config file or --set: one sentence before any sequence is generated or run
    load_config(config_path, fast=fast, preset=preset, settings=settings)
    out = Path(out)
    seqs = split_sequences(split, out / "data", limit, only)
    rows: dict[str, list] = {n: [] for n in names}
    for seq in seqs:
        for name in names:
            work = out / "runs" / seq.name
            over = ABLATIONS[name] if depth is None else {**ABLATIONS[name], "depth": {"backend": depth}}
            cfg = load_config(config_path, fast=fast, preset=preset, settings=settings, overrides=over)
            if console:
                console.print(f"[bold]{seq.name}[/] ({name})")
            run_sequence(seq, work, cfg, show_progress=console is not None, outputs=False)
            info = json.loads((work / "run.json").read_text())
            (work / f"run_{name}.json").write_text(json.dumps(info, indent=2))
            rows[name].append({
                "sequence": seq.name, "metrics": _row_metrics(info.get("metrics")),
                "timings": {k: v.get("seconds", v.get("computed_seconds")) for k, v in info["stages"].items()},
                "peak_memory_mb": max((v.get("peak_rss_mb") or 0) for v in info["stages"].values()),
            })
    results = {}
    for name in names:
        js, md = aggregate(rows[name])
        (out / f"benchmark_{name}.json").write_text(json.dumps(js, indent=2, default=str))
        (out / f"benchmark_{name}.md").write_text(md)
        results[name] = js
    return results


def run_benchmark_cli(split: str, out: Path, stages: str = "full", limit: int | None = None,
                      fast: bool = False, only: str | None = None, depth: str | None = None,
                      preset: str | None = None, config: Path | None = None, settings=()) -> None:
    from rich.console import Console

    console = Console()
    picked = [o.strip() for o in only.split(",") if o.strip()] if only else None
    run_benchmark(split, out, stages=stages, limit=limit, fast=fast, console=console, only=picked, depth=depth,
                  preset=preset, config_path=config, settings=settings)
    for f in sorted(Path(out).glob("benchmark_*.md")):
        console.print(f"[bold]{f.name}[/]")
        console.print(f.read_text())
