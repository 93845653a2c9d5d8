"""`cari4d demo`: a short synthetic sequence, reconstructed end to end on the CPU, with metrics."""

from __future__ import annotations

from pathlib import Path


def run_demo(out: Path, frames: int = 120, seed: int = 0, preset: str = "fast", settings=(),
             body_model: str | None = None, config_flags=()) -> dict:
    """Generate (or reuse) ``out/sequence``, reconstruct it into ``out/result`` with recipe ``preset``
    (the fast one by default), the ``--set`` options ``settings``, the generated flags
    ``config_flags`` and ``body_model``, and print metrics."""
    from rich.console import Console

    from cari4d.apps.run import flag_overrides
    from cari4d.run.config_flags import settings_from_flags
    from cari4d.run.recipes import load_config
    from cari4d.run.runner import run_sequence
    from cari4d.synth import generate_sequence

    # bad flags: one sentence before any work
    cfg = load_config(None, preset=preset, settings=[*settings, *settings_from_flags(config_flags)],
                      overrides=flag_overrides(body_model=body_model))
    console = Console()
    out = Path(out)
    seq = out / "sequence"
    marker = seq / "gt" / "gt.npz"
    if not marker.is_file():
        console.print(f"[bold]1/2[/] generating a {frames}-frame synthetic sequence (seed {seed}) in {seq}")
        generate_sequence(seq, frames=frames, seed=seed, width=640, height=480)
    else:
        console.print(f"[bold]1/2[/] reusing the synthetic sequence in {seq}")
    console.print("[bold]2/2[/] reconstructing it")
    run_sequence(seq, out / "result", cfg)
    import json

    info = json.loads((out / "result" / "run.json").read_text())
    metrics = info.get("metrics") or {}
    _print_summary(console, out / "result", metrics, info)
    return metrics


def _print_summary(console, result_dir: Path, metrics: dict, info: dict) -> None:
    from rich.table import Table

    table = Table(title="demo: result vs ground truth",
                  caption="aligned: the paper's first-frame alignment; camera: no alignment (metric camera frame)")
    table.add_column("metric")
    table.add_column("aligned", justify="right")
    table.add_column("camera", justify="right")
    table.add_column("unit")
    units = metrics.get("units") or {}
    camera = metrics.get("camera_frame") or {}
    for key, value in (metrics.get("summary") or {}).items():
        if isinstance(value, (int, float)):
            raw = camera.get(key)
            table.add_row(key, f"{value:.3f}", "" if raw is None else f"{raw:.3f}", str(units.get(key, "")))
    console.print(table)
    console.print(f"total time {info['total_seconds']:.1f} s; outputs in {result_dir}:")
    for name in ("result.npz", "object.obj", "scene.glb", "overlay.mp4", "recording.rrd", "report.html", "run.json"):
        if (result_dir / name).exists():
            console.print(f"  {result_dir / name}")
