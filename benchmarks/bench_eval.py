"""Speed of `cari4d eval` and the sampling floor of the protocol, on a synthetic sequence.

    PYTHONPATH=src python benchmarks/bench_eval.py [--seq SEQ] [--frames 120] [--repeats 3]
        [--result RUN/result.npz] [--out benchmarks/results/eval.json]

SEQ is a sequence folder with gt/gt.npz (generated with `cari4d synth` when missing). The
prediction is the ground truth with its body shifted by 1 cm of Gaussian noise per frame and its
object moved by 2 cm, so every metric has work to do; with ``--result``, a pipeline's result on
SEQ instead (its errors are larger, so the nearest-neighbour queries search farther and the union
terms prune less: the figure a user meets). Reported, each the median of ``--repeats``
runs in one process (wall and CPU seconds, with the load average: the machine is shared):
the whole `evaluate` with its defaults (both views, penetration) and its phases; the sampling
floor, i.e. the chamfers of a perfect prediction (the ground truth against itself).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def _timed(fn, repeats: int) -> tuple[object, dict]:
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return out, {"wall_s": statistics.median(walls), "cpu_s": statistics.median(cpus), "runs": repeats}


def _prediction(gt):
    rng = np.random.default_rng(0)
    h = gt.human
    shift = rng.normal(0, 0.01, (h.vertices.shape[0], 1, 3))
    pose = np.array(gt.object.pose, copy=True)
    pose[:, :3, 3] += [0.02, 0.0, 0.0]
    return replace(gt, human=replace(h, vertices=(h.vertices + shift).astype(np.float32), joints=h.joints + shift),
                   object=replace(gt.object, pose=pose))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seq", type=Path, default=Path("out/bench_eval/seq120"))
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--result", type=Path, default=None, help="a pipeline's result.npz on SEQ as the prediction")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/eval.json"))
    a = ap.parse_args()

    from cari4d.eval import metrics as M
    from cari4d.eval.measures import penetration_cm
    from cari4d.eval.surface import chamfer_views, draw_samples
    from cari4d.io.results import load_result

    if not (a.seq / "gt" / "gt.npz").is_file():
        from cari4d.synth.generate import generate_sequence

        generate_sequence(a.seq, frames=a.frames, seed=1)
    gt = load_result(a.seq / "gt" / "gt.npz")
    pred = _prediction(gt) if a.result is None else load_result(a.result)
    cfg = M.EvalConfig()
    T = gt.num_frames
    pos = np.arange(T)
    M.evaluate(pred, gt, replace(cfg, n_samples=64))  # imports and warp's initialisation, once

    result, total = _timed(lambda: M.evaluate(pred, gt, cfg), a.repeats)
    sims, _ = M.align(pred, gt, cfg)
    (ps, gs), sampling = _timed(lambda: draw_samples(pred, gt, cfg.n_samples, cfg.seed, pos), a.repeats)
    _, chamfer = _timed(lambda: chamfer_views(pred, gt, ps, gs, pos, {"aligned": sims, "camera": [M.IDENTITY] * T}),
                        a.repeats)
    _, penetration = _timed(lambda: penetration_cm(ps.object[:, ::4], np.asarray(pred.human.vertices, np.float64),
                                                   pred.human.faces, pos, T), a.repeats)
    floor = M.evaluate(gt, gt, replace(cfg, penetration=False, camera_frame=False)).means

    report = {
        "benchmark": "eval", "date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(), "load_average": os.getloadavg(),
        "sequence": str(a.seq), "frames": T, "body_vertices": int(gt.human.vertices.shape[1]),
        "prediction": "ground truth perturbed (1 cm body, 2 cm object)" if a.result is None else "a pipeline result",
        "body_faces": int(len(gt.human.faces)), "object_vertices": int(len(gt.object.vertices)),
        "samples": cfg.n_samples, "target_s": 5.0,
        "evaluate": total, "phases": {"sampling": sampling, "chamfer_two_views": chamfer, "penetration": penetration},
        "means": {k: result.means[k] for k in ("cd_h", "cd_o", "cd_c", "mpjpe", "acc_h", "trans_err")},
        "camera_frame": {k: result.camera_means[k] for k in ("cd_h", "cd_o", "cd_c", "trans_err")},
        "sampling_floor_cm": {k: floor[k] for k in ("cd_h", "cd_o", "cd_c")},
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps({k: report[k] for k in ("evaluate", "phases", "sampling_floor_cm", "load_average")}, indent=1))


if __name__ == "__main__":
    main()
