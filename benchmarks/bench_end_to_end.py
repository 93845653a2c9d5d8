"""End-to-end benchmark: one synthetic sequence through `cari4d run`, per-stage wall and CPU time and
peak memory, plus the metrics against its ground truth.

    python benchmarks/bench_end_to_end.py --frames 120 --preset default --out benchmarks/results/end_to_end.json

``--seq`` / ``--run`` name the sequence and run folders (default: under ``--work``), so that
`bench_before_after.py` can run two versions of the code on one sequence.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path


def code_version(src: Path) -> str:
    """The code's folder relative to the working folder, with the repository's commit when it is
    this repository's src/ ("+changes" when src/ differs from that commit)."""
    import subprocess

    rel = os.path.relpath(src)
    root = Path(__file__).resolve().parents[1]
    if src != root / "src":
        return rel
    git = ["git", "-C", str(root)]
    head = subprocess.run(git + ["rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    if head.returncode:
        return rel
    dirty = subprocess.run(git + ["status", "--porcelain", "--", "src"], capture_output=True, text=True).stdout.strip()
    return f"{rel} ({head.stdout.strip()}{'+changes' if dirty else ''})"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--work", type=Path, default=Path("out/bench_end_to_end"))
    ap.add_argument("--seq", type=Path, default=None, help="sequence folder (generated when it has neither gt/ nor rgb/)")
    ap.add_argument("--run", type=Path, default=None, help="run folder (cleared caches: every stage runs)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/end_to_end.json"))
    ap.add_argument("--preset", default=None, help="default, fast or smoke (default: default)")
    ap.add_argument("--fast", action="store_true", help="the same as --preset fast")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a setting over the preset, as `cari4d run --set` (e.g. windows.frames=300)")
    args = ap.parse_args()
    preset = args.preset or ("fast" if args.fast else "default")

    import cari4d
    from cari4d.run.recipes import load_config
    from cari4d.run.runner import run_sequence
    from cari4d.synth import generate_sequence

    seq = args.seq or args.work / f"seq_{args.seed}_{args.frames}"
    t0 = time.perf_counter()
    if not (seq / "gt" / "gt.npz").is_file() and not (seq / "rgb").is_dir():
        generate_sequence(seq, frames=args.frames, seed=args.seed)
    gen_s = time.perf_counter() - t0
    out = args.run or args.work / f"run_{args.seed}_{args.frames}_{preset}"
    t0 = time.perf_counter()
    run_sequence(seq, out, load_config(preset=preset, settings=args.set), from_stage="human_observe")
    total = time.perf_counter() - t0
    info = json.loads((out / "run.json").read_text())
    stages = {k: {"seconds": v.get("seconds"), "cpu_seconds": v.get("cpu_seconds"), "peak_rss_mb": v.get("peak_rss_mb")}
              for k, v in info["stages"].items()}
    frames = int(info.get("frames") or args.frames)
    cpu = sum(s["cpu_seconds"] or 0 for s in stages.values())
    result = {
        "machine": f"{platform.node()} {platform.machine()}, {os.cpu_count()} cores",
        # relative to the working folder: committed results must not name this machine's paths
        "code": code_version(Path(cari4d.__file__).resolve().parents[1]),
        "date": time.strftime("%Y-%m-%d %H:%M"), "preset": preset, "settings": args.set,
        "frames": frames, "width": 640, "height": 480,
        "generation_seconds": round(gen_s, 1), "run_seconds": round(total, 1),
        "seconds_per_frame": round(total / frames, 2),
        "cpu_seconds": round(cpu, 1), "cpu_seconds_per_frame": round(cpu / frames, 3),
        "load_average_1_5_15min_at_end": [round(x, 2) for x in os.getloadavg()],
        "peak_rss_mb": max((s["peak_rss_mb"] or 0) for s in stages.values()),
        "stages": stages, "metrics": (info.get("metrics") or {}).get("summary"),
        "metrics_camera_frame": (info.get("metrics") or {}).get("camera_frame"),
        "windows": info.get("windows"),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("preset", "frames", "cpu_seconds", "cpu_seconds_per_frame",
                                             "peak_rss_mb")}, indent=1))


if __name__ == "__main__":
    main()
