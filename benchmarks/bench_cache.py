"""Stage cache benchmark: the .npz + JSON cache against the pickle cache it replaced.

    PYTHONPATH=src python benchmarks/bench_cache.py [--out benchmarks/results/cache.json] [--frames 300]

The stage outputs of a 300-frame 640x480 run, built synthetically with the shapes, dtypes and
types a real run produces (person masks (T, 480, 640) bool are ~90 % of the bytes; the joint
optimisation's 3 000-step loss log of 12 terms is the largest JSON-like part). Each stage is saved
and loaded through `StageCache` and through the previous pickle cache (reproduced below: one
``pickle.dumps((key, value))`` written atomically, read back with ``pickle.load``). Times are
medians over ``--repeats`` rounds after one warm-up round, in milliseconds, with the two formats
alternating within each round so that a load change on the shared machine hits both; files are
in the page cache (a resume right after a run), the load average is recorded. "resume" is
loading all nine stages, which is what a rerun of a finished run does before writing its outputs.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from cari4d.perception.human_pose import HumanObservations  # noqa: E402
from cari4d.perception.object_shape import ObjectMesh  # noqa: E402
from cari4d.core.files import atomic_write_bytes  # noqa: E402
from cari4d.run.cache import StageCache  # noqa: E402
from cari4d.object.selection import SelectionResult  # noqa: E402
from cari4d.run.runner import STAGES  # noqa: E402
from cari4d.run.stages import HumanOutput, JointOutput, RefineOutput, ScaleOutput  # noqa: E402

LOSS_TERMS = ("contact", "hand_pen", "j2d", "mask", "pen", "acc_body", "acc_object", "transl_prior",
              "body_prior", "total", "step", "lr")


def stage_outputs(T: int, H: int = 480, W: int = 640, steps: int = 3000, seed: int = 0) -> dict:
    """One output per stage, shaped like a T-frame run at H x W with ``steps`` joint-optimisation steps."""
    g = np.random.default_rng(seed)
    f32 = lambda *s: g.normal(size=s).astype(np.float32)  # noqa: E731
    obs = HumanObservations(
        pose2d=f32(T, 33, 2), pose3d=f32(T, 33, 3), pose_conf=f32(T, 33), hands2d=f32(T, 2, 21, 2),
        hands_conf=f32(T, 2, 21), detected=g.random(T) > 0.05, person_mask=g.random((T, H, W)) > 0.8,
        hands3d=f32(T, 2, 21, 3), interpolated=g.random(T) > 0.9, long_gaps=[(40, 52)],
        extras={"pose3d_cam": f32(T, 33, 3)})
    mesh = ObjectMesh(g.normal(size=(5000, 3)), g.integers(0, 5000, (10000, 3)),
                      g.integers(0, 255, (5000, 3)).astype(np.uint8))
    poses = np.tile(np.eye(4), (T, 1, 1))
    source = np.array(g.choice(["track", "register", "jump", "backward", "interpolated"], T), dtype=object)
    sel = SelectionResult(poses, g.random(T), g.random(T) > 0.2, g.integers(-1, 8, T),
                          [{"gap_start": 40, "target": 55, "chain": 1, "backward_frames": 15, "backward_passed": 12}],
                          g.random(T), source)
    params = {"global_orient": f32(T, 3), "body_pose": f32(T, 21, 3), "shape": f32(1, 6), "transl": f32(T, 3)}
    info = {"offset_mean": [0.01, -0.02, 0.1], "scale": 0.97, "fell_back": False, "reason": ""}
    log = {k: g.random(steps).tolist() for k in LOSS_TERMS}
    return {
        "human_observe": obs,
        "object_shape": mesh,
        "scale": ScaleOutput(mesh, 1.0, [(float(s), float(g.random())) for s in np.linspace(0.5, 2, 25)], True),
        "object_track": sel,
        "human_fit": HumanOutput(params, obs.detected, {}),
        "human_align": HumanOutput(params, obs.detected, info),
        "refine": RefineOutput(params, poses, g.random((T, 2)), True, "coconet.pt"),
        "contacts": g.random((T, 2)),
        "joint_opt": JointOutput({**params, "hand_pose": f32(T, 2, 15, 3)}, poses, log,
                                 {"setup": 2.8, "loop": 150.0, "outputs": 0.01}, steps),
    }


class PickleCache:
    """The cache before issue 27 (cache/<stage>.pkl), for comparison only: loading it can run code."""

    def __init__(self, root: Path):
        self.root = root

    def save(self, stage: str, key: str, value) -> None:
        atomic_write_bytes(self.root / f"{stage}.pkl", pickle.dumps((key, value), protocol=pickle.HIGHEST_PROTOCOL))

    def load(self, stage: str, key: str):
        with open(self.root / f"{stage}.pkl", "rb") as f:
            stored_key, value = pickle.load(f)
        return value if stored_key == key else None


def _ms(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1000.0


def measure(outputs: dict, root: Path, repeats: int) -> dict:
    caches = {"pickle": PickleCache(root / "pickle"), "npz": StageCache(root / "npz")}
    for c in caches.values():
        c.root.mkdir(parents=True)
    times = {fmt: {op: {s: [] for s in STAGES} for op in ("save", "load")} for fmt in caches}
    for round_ in range(repeats + 1):  # round 0 warms up
        order = list(caches) if round_ % 2 else list(caches)[::-1]
        for fmt in order:
            c = caches[fmt]
            for s in STAGES:
                t_save = _ms(lambda: c.save(s, "key", outputs[s]))
                t_load = _ms(lambda: c.load(s, "key"))
                if round_:
                    times[fmt]["save"][s].append(t_save)
                    times[fmt]["load"][s].append(t_load)
    out = {}
    for fmt, c in caches.items():
        suffix = ".pkl" if fmt == "pickle" else ".npz"
        out[fmt] = {
            "save_ms": {s: round(statistics.median(v), 2) for s, v in times[fmt]["save"].items()},
            "load_ms": {s: round(statistics.median(v), 2) for s, v in times[fmt]["load"].items()},
            "bytes": {s: (c.root / f"{s}{suffix}").stat().st_size for s in STAGES},
        }
        # totals per round, then the median (not the sum of medians)
        for op in ("save", "load"):
            per_round = [sum(times[fmt][op][s][r] for s in STAGES) for r in range(repeats)]
            out[fmt][f"{op}_all_ms"] = round(statistics.median(per_round), 2)
        out[fmt]["bytes_all"] = sum(out[fmt]["bytes"].values())
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "cache.json")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args()
    outputs = stage_outputs(args.frames)
    with tempfile.TemporaryDirectory(prefix="bench_cache_") as tmp:
        res = measure(outputs, Path(tmp), args.repeats)
    p, n = res["pickle"], res["npz"]
    summary = {
        "resume_load_ratio_npz_over_pickle": round(n["load_all_ms"] / p["load_all_ms"], 3),
        "save_ratio_npz_over_pickle": round(n["save_all_ms"] / p["save_all_ms"], 3),
        "limit": "resume (load of all stages) at most 1.2x pickle",
    }
    report = {
        "benchmark": "stage cache save/load, .npz + JSON (format 2) vs pickle (format 1)",
        "frames": args.frames, "image": "640x480", "joint_opt_steps": 3000, "repeats": args.repeats,
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "load_average": os.getloadavg(),
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                    "numpy": np.__version__},
        "summary": summary, **res,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"resume (load all {len(STAGES)} stages): pickle {p['load_all_ms']:.0f} ms, npz {n['load_all_ms']:.0f} ms "
          f"(x{summary['resume_load_ratio_npz_over_pickle']:.2f}); save all: pickle {p['save_all_ms']:.0f} ms, "
          f"npz {n['save_all_ms']:.0f} ms (x{summary['save_ratio_npz_over_pickle']:.2f}); "
          f"{p['bytes_all'] / 1e6:.1f} MB vs {n['bytes_all'] / 1e6:.1f} MB -> {args.out}")


if __name__ == "__main__":
    main()
