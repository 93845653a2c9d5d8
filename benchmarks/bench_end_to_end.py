"""End-to-end benchmark: one synthetic sequence through `cari4d run`, per-stage wall and CPU time and
peak memory, plus the metrics against its ground truth.

    python benchmarks/bench_end_to_end.py --frames 300 --out benchmarks/results/end_to_end.json

Issue 8's target: 300 frames at 640x480 in <= 10 minutes and <= 8 GB on the 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--work", type=Path, default=Path("out/bench_end_to_end"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/end_to_end.json"))
    ap.add_argument("--fast", action="store_true", help="the demo's reduced optimisation steps")
    args = ap.parse_args()

    from cari4d.run.recipes import load_config
    from cari4d.run.runner import run_sequence
    from cari4d.synth import generate_sequence

    seq = args.work / f"seq_{args.seed}_{args.frames}"
    t0 = time.perf_counter()
    if not (seq / "gt" / "gt.npz").is_file():
        generate_sequence(seq, frames=args.frames, seed=args.seed)
    gen_s = time.perf_counter() - t0
    out = args.work / f"run_{args.seed}_{args.frames}{'_fast' if args.fast else ''}"
    t0 = time.perf_counter()
    run_sequence(seq, out, load_config(None, fast=args.fast), from_stage="human_observe")
    total = time.perf_counter() - t0
    info = json.loads((out / "run.json").read_text())
    stages = {k: {"seconds": v.get("seconds"), "cpu_seconds": v.get("cpu_seconds"), "peak_rss_mb": v.get("peak_rss_mb")}
              for k, v in info["stages"].items()}
    result = {
        "machine": f"{platform.node()} {platform.machine()}, {__import__('os').cpu_count()} cores",
        "frames": args.frames, "width": 640, "height": 480, "fast": args.fast,
        "generation_seconds": round(gen_s, 1), "run_seconds": round(total, 1),
        "seconds_per_frame": round(total / args.frames, 2),
        "cpu_seconds": round(sum(s["cpu_seconds"] or 0 for s in stages.values()), 1),
        "load_average_1_5_15min_at_end": [round(x, 2) for x in __import__("os").getloadavg()],
        "peak_rss_mb": max((s["peak_rss_mb"] or 0) for s in stages.values()),
        "stages": stages, "metrics": (info.get("metrics") or {}).get("summary"),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
