"""Two versions of the code on one synthetic sequence, in one run: CPU seconds per stage and per
frame, peak memory and the metrics of each, and their ratios.

    python benchmarks/bench_before_after.py --before REV [--after REV] [--frames 120]
        [--preset default] [--out benchmarks/results/speed_before_after.json]

``--before`` (and ``--after``; default: the working tree) is any git revision; its ``src/`` is
exported with `git archive` into the work folder and put first on PYTHONPATH of a fresh process
running `bench_end_to_end.py`, so both versions use this environment and the same sequence
(generated once, by the current code). Each process's whole CPU time (getrusage of the child:
imports, model loading and the evaluation included) is recorded beside the stages' own figures.
The versions run one after the other on a shared machine; the load average is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tarfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_end_to_end import code_version  # noqa: E402  (the same commit label as the runs' "code")


def export_src(rev: str, dest: Path) -> Path:
    """``rev``'s src/ under ``dest`` (replaced), from `git archive`."""
    import io
    import shutil

    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "src"], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(dest, filter="data")
    return dest / "src"


def run_version(src: Path, seq: Path, run: Path, out: Path, preset: str, frames: int) -> dict:
    """bench_end_to_end.py in a child process importing cari4d from ``src``."""
    env = dict(os.environ, PYTHONPATH=str(src))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_end_to_end.py"), "--seq", str(seq),
                    "--run", str(run), "--out", str(out), "--preset", preset, "--frames", str(frames)],
                   check=True, env=env)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    result = json.loads(out.read_text())
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    result.update(process_cpu_seconds=round(cpu, 1), process_cpu_seconds_per_frame=round(cpu / frames, 3),
                  process_wall_seconds=round(time.perf_counter() - t0, 1))
    if not Path(result["code"]).resolve().is_relative_to(src.parent.resolve()) and src != ROOT / "src":
        raise SystemExit(f"the child imported cari4d from {result['code']}, not {src}")
    return result


def ratios(before: dict, after: dict) -> dict:
    """after / before of the CPU figures, per stage and in total."""
    def r(a, b):
        return round(a / b, 3) if a is not None and b else None

    stages = {k: r((after["stages"].get(k) or {}).get("cpu_seconds"), v.get("cpu_seconds"))
              for k, v in before["stages"].items()}
    return {"process_cpu": r(after["process_cpu_seconds"], before["process_cpu_seconds"]),
            "stage_cpu": r(after["cpu_seconds"], before["cpu_seconds"]), "stages": stages}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, help="git revision of the baseline")
    ap.add_argument("--after", default=None, help="git revision to compare (default: the working tree)")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--work", type=Path, default=Path("out/bench_before_after"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/speed_before_after.json"))
    a = ap.parse_args()
    a.work = a.work.resolve()

    sys.path.insert(0, str(ROOT / "src"))
    from cari4d.synth import generate_sequence

    seq = a.work / f"seq_{a.seed}_{a.frames}"
    if not (seq / "gt" / "gt.npz").is_file():
        generate_sequence(seq, frames=a.frames, seed=a.seed)
    versions = {"before": export_src(a.before, a.work / "code_before"),
                "after": export_src(a.after, a.work / "code_after") if a.after else ROOT / "src"}
    results = {}
    for name, src in versions.items():
        results[name] = run_version(src, seq, a.work / f"run_{name}", a.work / f"{name}.json", a.preset, a.frames)
        print(f"{name}: {results[name]['process_cpu_seconds']} s CPU", flush=True)
    report = {"benchmark": "before_after", "date": time.strftime("%Y-%m-%d %H:%M"), "preset": a.preset,
              "frames": a.frames, "seed": a.seed, "before": a.before,
              "after": a.after or f"working tree: {code_version(ROOT / 'src')}", "cpus": os.cpu_count(),
              "load_average_at_end": [round(x, 2) for x in os.getloadavg()],
              "ratios_after_over_before": ratios(results["before"], results["after"]), "runs": results}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report["ratios_after_over_before"], indent=1))


if __name__ == "__main__":
    main()
