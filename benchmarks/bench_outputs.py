"""The outputs stage of a finished run, written again by two versions of the code in one run: its
CPU seconds and its share of the whole run's CPU (the other stages' figures as their cache
recorded them when they were computed).

    python benchmarks/bench_outputs.py --run out/bench_end_to_end/run_1000_300_default \
        --seq out/bench_end_to_end/seq_1000_300 --before REV [--after REV] [--repeat 2] \
        [--out benchmarks/results/outputs_before_after.json]

Every stage of RUN must be cached (a finished `cari4d run` or `bench_end_to_end.py`). The versions
alternate (before, after, before, after, ...) so that both see the same load on a shared machine;
each is a fresh process importing cari4d from its own `git archive` of src/ (bench_before_after.py).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_before_after import export_src  # noqa: E402

CHILD = """
import json, sys
from pathlib import Path
from cari4d.run.recipes import load_config
from cari4d.run.runner import run_sequence
run_sequence(Path(sys.argv[1]), Path(sys.argv[2]), load_config(preset=sys.argv[3]), from_stage=None,
             show_progress=False)
"""


def stage_cpu(run_json: dict) -> tuple[float, float]:
    """(outputs CPU seconds, the other stages' CPU seconds as computed) of a rerun's run.json."""
    other = 0.0
    for name, rec in run_json["stages"].items():
        if name != "outputs":
            other += rec.get("cpu_seconds") or rec.get("computed_cpu_seconds") or 0.0
    return run_json["stages"]["outputs"]["cpu_seconds"], other


def one(src: Path, seq: Path, run: Path, preset: str) -> dict:
    subprocess.run([sys.executable, "-c", CHILD, str(seq), str(run), preset], check=True,
                   env=dict(os.environ, PYTHONPATH=str(src)))
    info = json.loads((run / "run.json").read_text())
    outputs, other = stage_cpu(info)
    return {"outputs_cpu_seconds": outputs, "other_stages_cpu_seconds": round(other, 1),
            "outputs_share": round(outputs / (outputs + other), 4),
            "outputs_cpu_seconds_per_frame": round(outputs / info["frames"], 4),
            "load_average_1min": round(os.getloadavg()[0], 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--seq", type=Path, required=True)
    ap.add_argument("--before", required=True)
    ap.add_argument("--after", default=None, help="git revision (default: the working tree)")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--work", type=Path, default=Path("out/bench_outputs"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/outputs_before_after.json"))
    a = ap.parse_args()
    work = a.work.resolve()
    versions = {"before": export_src(a.before, work / "code_before"),
                "after": export_src(a.after, work / "code_after") if a.after else ROOT / "src"}
    runs: dict[str, list] = {name: [] for name in versions}
    for _ in range(a.repeat):
        for name, src in versions.items():
            runs[name].append(one(src, a.seq.resolve(), a.run.resolve(), a.preset))
            print(name, runs[name][-1], flush=True)
    best = {name: min(r["outputs_cpu_seconds"] for r in rs) for name, rs in runs.items()}
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    report = {"benchmark": "outputs_before_after", "date": time.strftime("%Y-%m-%d %H:%M"), "preset": a.preset,
              "run": a.run.name, "sequence": a.seq.name, "before": a.before,
              "after": a.after or f"working tree on {head}", "cpus": os.cpu_count(),
              "fewest_outputs_cpu_seconds": best,
              "ratio_after_over_before": round(best["after"] / best["before"], 3), "runs": runs}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps({k: report[k] for k in ("fewest_outputs_cpu_seconds", "ratio_after_over_before")}))


if __name__ == "__main__":
    main()
