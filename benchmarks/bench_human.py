"""Human track benchmark: mediapipe -> whole-sequence anny fit -> depth alignment, on synth sequences.

    PYTHONPATH=src python benchmarks/bench_human.py [--out benchmarks/results/human.json]
        [--frames 30] [--seeds 1000] [--width 320 --height 240] [--steps 100 --init-iters 150]

For each seed a synth-bench style sequence (``cari4d.synth.generate_sequence``, the split's family
and interaction for that seed) is generated with the simulated monocular depth estimate in depth/
and the true depth in gt/depth/. Two observation sources are fitted:
  - ``mediapipe``: the real embedded detector on the rendered frames;
  - ``synthetic``: the true joints projected with 2 px and 2 cm noise (isolates the fit).
Reported per source: MPJPE (cm; absolute and root-relative) over the 33 mediapipe landmark joints
and over all body joints, root translation error (cm) before alignment and after alignment to the
true depth and to the estimated depth (with the recovered scale), CD-h after the first-frame
alignment of METHOD.md section 6 is left to the eval package; time per frame of each stage.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def _errors(track, gt_joints, mp_idx) -> dict:
    J, G = track.joints, gt_joints
    body = np.arange(J.shape[1])
    out = {}
    for name, idx in (("landmarks", mp_idx), ("all_joints", body)):
        a, b = J[:, idx], G[:, idx]
        out[f"mpjpe_abs_cm_{name}"] = float(100 * np.linalg.norm(a - b, axis=-1).mean())
        ra, rb = a - J[:, :1], b - G[:, :1]
        out[f"mpjpe_rel_cm_{name}"] = float(100 * np.linalg.norm(ra - rb, axis=-1).mean())
    out["root_err_cm"] = float(100 * np.linalg.norm(J[:, 0] - G[:, 0], axis=-1).mean())
    out["root_err_pct_of_distance"] = float(100 * (np.linalg.norm(J[:, 0] - G[:, 0], axis=-1)
                                                  / np.linalg.norm(G[:, 0], axis=-1)).mean())
    return out


def run_seed(seed: int, frames: int, width: int, height: int, steps: int, init_iters: int, workdir: Path) -> dict:
    from cari4d.io.images import read_depth
    from cari4d.io.results import load_result
    from cari4d.io.sequence import open_sequence
    from cari4d.perception.human_pose import make_human_estimator, observations_from_joints
    from cari4d.pipeline.human_alignment import HumanAlignmentConfig, align_to_depth
    from cari4d.pipeline.human_fit import HumanFitConfig, fit_body_to_observations
    from cari4d.synth.generate import SPLITS, _body_model, generate_sequence

    spec = next((s for s in SPLITS["synth-bench"] if s["seed"] == seed), None)
    fam, inter = (spec["family"], spec["interaction"]) if spec else (None, None)
    t0 = time.perf_counter()
    path = generate_sequence(workdir / f"seq{seed}", frames=frames, seed=seed, family=fam, interaction=inter,
                             width=width, height=height, depth="estimate")
    t_gen = time.perf_counter() - t0
    reader = open_sequence(path)
    cam = reader.camera
    seq = [reader[t] for t in range(len(reader))]
    true_depth = [read_depth(path / "gt" / "depth" / f"{t:06d}.png") for t in range(len(seq))]
    seq_true = [replace(f, depth=d) for f, d in zip(seq, true_depth)]
    gt = load_result(path / "gt" / "gt.npz")
    body = _body_model()
    mp_idx = body.mediapipe_pose_indices()
    T = len(seq)
    res = {"seed": seed, "family": fam, "interaction": inter, "frames": T, "size": [width, height],
           "generate_s": t_gen}

    t0 = time.perf_counter()
    obs_mp = make_human_estimator("mediapipe").estimate(seq, cam)
    t_est = time.perf_counter() - t0
    obs_syn = observations_from_joints(gt.human.joints, cam, mp_idx, pixel_noise=2.0, world_noise=0.02, seed=seed)
    res["mediapipe_detected_frames"] = int(obs_mp.detected.sum())
    res["mediapipe_s_per_frame"] = t_est / T
    mp2d = obs_mp.pose2d[obs_mp.detected][:, [11, 12, 23, 24]]
    gt2d = cam.project(gt.human.joints[obs_mp.detected][:, mp_idx[[11, 12, 23, 24]]])
    res["mediapipe_torso_px_err"] = float(np.linalg.norm(mp2d - gt2d, axis=-1).mean()) if len(mp2d) else None

    for name, obs in (("mediapipe", obs_mp), ("synthetic", obs_syn)):
        if not obs.detected.any():
            res[name] = {"error": "no person detected"}
            continue
        cfg = HumanFitConfig(steps=steps, init_iters=init_iters)
        t0 = time.perf_counter()
        params, track = fit_body_to_observations(obs, cam, body, cfg)
        t_fit = time.perf_counter() - t0
        r = {"fit_s_per_frame": t_fit / T, "fit": _errors(track, gt.human.joints, mp_idx)}
        for dname, fr in (("true_depth", seq_true), ("estimated_depth", seq)):
            t0 = time.perf_counter()
            al = align_to_depth(params, body, fr, cam, HumanAlignmentConfig(), track=track)
            r[f"aligned_{dname}"] = {**_errors(al.track, gt.human.joints, mp_idx), "scale": al.scale,
                                     "fell_back": al.fell_back, "reason": al.reason,
                                     "refit_error_cm": 100 * al.refit_error,
                                     "align_s_per_frame": (time.perf_counter() - t0) / T}
        r["end_to_end_s_per_frame"] = res["mediapipe_s_per_frame"] * (name == "mediapipe") + r["fit_s_per_frame"] \
            + r["aligned_true_depth"]["align_s_per_frame"]
        res[name] = r
    res["depth_estimate_scale"] = float(gt.extras["depth_scale"]) if "depth_scale" in gt.extras else None
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="benchmarks/results/human.json")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--seeds", default="1000")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--init-iters", type=int, default=150)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(2)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for s in a.seeds.split(","):
            results.append(run_seed(int(s), a.frames, a.width, a.height, a.steps, a.init_iters, Path(tmp)))
            print(json.dumps(results[-1], indent=1))
    out = {"benchmark": "human_track", "machine": platform.processor() or platform.machine(),
           "note": "2 shared CPU cores; timings include contention from other processes",
           "config": vars(a), "results": results}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print("wrote", a.out)


if __name__ == "__main__":
    main()
