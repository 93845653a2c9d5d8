"""Batch benchmark: Ray with 2 workers vs 1, and Ray vs the local engine, on short synthetic sequences.

    PYTHONPATH=src python benchmarks/bench_batch.py --out benchmarks/results/batch.json

Generates N synthetic sequences (kept in --work so that a second run reuses them), then runs the
same batch three times, each in a fresh Python process into an empty output folder (no cache):
``local`` (--engine local, sequential), ``ray1`` (local Ray cluster, 1 worker), ``ray2`` (2 workers).
Every sequence runs with one torch thread (num_cpus=1) in all three modes, so they do the same
work per sequence. Ray's cluster start is timed apart from the batch.

Writes JSON: wall seconds per mode (batch only, and with the cluster start), speed-up
ray1 / ray2, Ray's overhead per sequence vs local ((ray1 - local) / N, with and without the
cluster start), mean per-sequence seconds as the rows report them, and the machine's load. All
modes run a frozen copy of src/cari4d taken at the start (the working tree may change meanwhile).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

def _overrides() -> dict:
    """The batch machinery, not the method, is measured: the light settings tests/distributed uses.
    Imported lazily so that every mode runs the frozen copy of the package."""
    from cari4d.run.recipes import recipe_overrides

    return recipe_overrides("smoke")


def make_sequences(work: Path, n: int, frames: int, width: int, height: int) -> list[Path]:
    from cari4d.synth import generate_sequence

    seqs = []
    for i in range(n):
        p = work / "seqs" / f"seq{i:02d}"
        if not (p / "gt" / "gt.npz").is_file():
            generate_sequence(p, frames=frames, seed=100 + i, width=width, height=height)
        seqs.append(p)
    return seqs


def run_mode(mode: str, seqs: list[str], out: str) -> dict:
    """One batch in this process: mode is 'local', 'ray1' or 'ray2'."""
    from rich.console import Console

    from cari4d.apps.batch import BatchConfig, _init_ray, run_batch

    engine = "local" if mode == "local" else "ray"
    workers = 1 if mode != "ray2" else 2
    cfg = BatchConfig(engine=engine, workers=workers, retries=0, fast=True, overrides=_overrides(), outputs=False,
                      progress=False)
    init_s = 0.0
    if engine == "ray":
        import ray

        t0 = time.perf_counter()
        _init_ray(cfg)
        init_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    rows = run_batch(seqs, Path(out), cfg, console=Console(file=open(os.devnull, "w")))
    batch_s = time.perf_counter() - t0
    if engine == "ray":
        t1 = time.perf_counter()
        ray.shutdown()
        init_s += time.perf_counter() - t1  # start and stop: what a one-off batch pays
    failed = [r["name"] for r in rows if r["status"] != "done"]
    return {"mode": mode, "batch_seconds": round(batch_s, 2), "cluster_start_stop_seconds": round(init_s, 2),
            "total_seconds": round(batch_s + init_s, 2), "failed": failed,
            "mean_sequence_seconds": round(sum(r["seconds"] for r in rows) / len(rows), 2),
            "sequence_seconds": {r["name"]: r["seconds"] for r in rows}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/batch.json"))
    ap.add_argument("--work", type=Path, default=Path("/tmp/cari4d_bench_batch"))
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--modes", default="local,ray1,ray2")
    ap.add_argument("--_mode", help=argparse.SUPPRESS)
    ap.add_argument("--_seqs", nargs="*", help=argparse.SUPPRESS)
    ap.add_argument("--_dest", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._mode:  # child process: one mode, result JSON on the last stdout line
        import cari4d

        result = run_mode(args._mode, args._seqs, args._dest)
        result["package"] = str(Path(cari4d.__file__).parent)
        print(json.dumps(result))
        return

    t0 = time.perf_counter()
    seqs = [str(p) for p in make_sequences(args.work, args.n, args.frames, args.width, args.height)]
    gen_s = time.perf_counter() - t0
    # Every mode (and its Ray workers, which inherit PYTHONPATH) runs one frozen copy of the package,
    # so that edits to the working tree during the benchmark cannot make the modes differ.
    snapshot = args.work / f"src_{int(time.time())}"
    shutil.copytree(Path(__file__).resolve().parents[1] / "src" / "cari4d", snapshot / "cari4d",
                    ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "PYTHONPATH": str(snapshot)}
    results, load = {}, {}
    for mode in args.modes.split(","):
        dest = args.work / f"out_{mode}_{int(time.time())}"
        load[mode] = os.getloadavg()[0]
        proc = subprocess.run([sys.executable, __file__, "--_mode", mode, "--_dest", str(dest), "--_seqs", *seqs],
                              capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            raise SystemExit(f"mode {mode} failed:\n{proc.stderr[-3000:]}")
        results[mode] = json.loads(proc.stdout.strip().splitlines()[-1])
        results[mode]["load_average_1min_at_start"] = load[mode]
        print(mode, {k: v for k, v in results[mode].items() if k != "sequence_seconds"}, flush=True)

    n = args.n
    summary = {}
    if {"ray1", "ray2"} <= results.keys():
        summary["speedup_2_vs_1_workers"] = round(results["ray1"]["batch_seconds"] / results["ray2"]["batch_seconds"], 3)
        summary["speedup_2_vs_1_workers_with_cluster_start"] = round(
            results["ray1"]["total_seconds"] / results["ray2"]["total_seconds"], 3)
    if {"local", "ray1"} <= results.keys():
        summary["ray_overhead_per_sequence_s"] = round(
            (results["ray1"]["batch_seconds"] - results["local"]["batch_seconds"]) / n, 2)
        summary["ray_overhead_per_sequence_with_cluster_start_s"] = round(
            (results["ray1"]["total_seconds"] - results["local"]["batch_seconds"]) / n, 2)
        summary["ray_overhead_in_sequence_rows_s"] = round(
            results["ray1"]["mean_sequence_seconds"] - results["local"]["mean_sequence_seconds"], 2)
    report = {
        "sequences": n, "frames": args.frames, "size": [args.width, args.height], "config_overrides": _overrides(),
        "threads_per_sequence": 1, "generation_seconds": round(gen_s, 1), "modes": results, **summary,
        "cpus": os.cpu_count(), "platform": platform.platform(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
