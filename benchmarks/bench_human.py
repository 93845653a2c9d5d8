"""Human track benchmark: mediapipe -> whole-sequence anny fit -> depth alignment, on synth sequences.

    PYTHONPATH=src python benchmarks/bench_human.py [--out benchmarks/results/human.json]
        [--frames 60] [--seeds 1000,1003,1005] [--width 640 --height 480] [--preset default|fast]
        [--no-synthetic] [--set SECTION.KEY=VALUE ...]

For each seed a synth-bench sequence (``cari4d.synth.generate_sequence``, the split's family and
interaction for that seed) is generated with the simulated monocular depth estimate in depth/ and
the true depth in gt/depth/. The fit and alignment configs are those of ``cari4d run``
(``load_config(fast=...)``: ``--preset fast`` is the demo's). Two observation sources are fitted:
  - ``mediapipe``: the real embedded detector on the rendered frames;
  - ``synthetic``: the true joints projected with 2 px and 2 cm noise (isolates the fit).
Reported per source, for the fit and after alignment to the true and to the estimated depth:
MPJPE (cm; absolute and root-relative) over the 33 mediapipe landmark joints and over all joints,
root (pelvis) translation error (cm and % of its distance), median orientation error of the pelvis
(``global_orient``) and of the torso frame (hips + shoulders), and the paper's CD-h and MPJPE after
the first-frame similarity alignment (``cari4d.eval.evaluate``, chamfer on every 3rd frame).
Time per frame of mediapipe / fit / alignment, wall and CPU (``time.process_time``), with the
load average: the machine is shared, so wall time depends on the other processes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

MP_TORSO = (11, 12, 23, 24)  # mediapipe left/right shoulder, left/right hip


class Clock:
    """Wall and CPU seconds of a block."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.w, time.process_time() - self.c


def _rot_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Geodesic angle (degrees) between rotation matrices (..., 3, 3)."""
    c = (np.einsum("...ij,...ij->...", a, b) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _torso_frame(lm: np.ndarray) -> np.ndarray:
    """(T, 3, 3) frame of mediapipe-ordered landmarks (T, 33, 3): x = right hip -> left hip,
    y = down (mid-shoulder -> mid-hip, orthogonalised), z = x cross y."""
    ls, rs, lh, rh = (lm[:, i] for i in MP_TORSO)
    x = lh - rh
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = 0.5 * (lh + rh) - 0.5 * (ls + rs)
    y -= (y * x).sum(-1, keepdims=True) * x
    y /= np.linalg.norm(y, axis=-1, keepdims=True)
    return np.stack([x, y, np.cross(x, y)], -1)


def _errors(track, gt, mp_idx) -> dict:
    import roma
    import torch

    from cari4d.eval.metrics import EvalConfig, evaluate

    J, G = track.joints, gt.human.joints
    out = {}
    for name, idx in (("landmarks", mp_idx), ("all_joints", np.arange(J.shape[1]))):
        a, b = J[:, idx], G[:, idx]
        out[f"mpjpe_abs_cm_{name}"] = float(100 * np.linalg.norm(a - b, axis=-1).mean())
        out[f"mpjpe_rel_cm_{name}"] = float(100 * np.linalg.norm((a - J[:, :1]) - (b - G[:, :1]), axis=-1).mean())
    root = np.linalg.norm(J[:, 0] - G[:, 0], axis=-1)
    out["root_err_cm"] = float(100 * root.mean())
    out["root_err_pct_of_distance"] = float(100 * (root / np.linalg.norm(G[:, 0], axis=-1)).mean())
    rot = lambda p: roma.rotvec_to_rotmat(torch.as_tensor(np.asarray(p["global_orient"], np.float64))).numpy()  # noqa: E731
    out["pelvis_orient_err_deg_median"] = float(np.median(_rot_deg(rot(track.params), rot(gt.human.params))))
    out["torso_orient_err_deg_median"] = float(np.median(_rot_deg(_torso_frame(J[:, mp_idx]), _torso_frame(G[:, mp_idx]))))
    ev = evaluate(replace(gt, human=track), gt, EvalConfig(penetration=False, chamfer_stride=3))
    out["cd_h_cm_first_frame_aligned"] = ev.means["cd_h"]
    out["mpjpe_cm_first_frame_aligned"] = ev.means["mpjpe"]
    return out


def _load_sequence(seed: int, frames: int, width: int, height: int, workdir: Path):
    from cari4d.io.images import read_depth
    from cari4d.io.results import load_result
    from cari4d.io.sequence import open_sequence
    from cari4d.synth.generate import SPLITS, generate_sequence

    spec = next((s for s in SPLITS["synth-bench"] if s["seed"] == seed), None)
    fam, inter = (spec["family"], spec["interaction"]) if spec else (None, None)
    path = generate_sequence(workdir / f"seq{seed}", frames=frames, seed=seed, family=fam, interaction=inter,
                             width=width, height=height, depth="estimate")
    reader = open_sequence(path)
    seq = [reader[t] for t in range(len(reader))]
    true_depth = [read_depth(path / "gt" / "depth" / f"{t:06d}.png") for t in range(len(seq))]
    seq_true = [replace(f, depth=d) for f, d in zip(seq, true_depth)]
    return reader.camera, seq, seq_true, load_result(path / "gt" / "gt.npz"), fam, inter


def _fit_and_align(obs, cam, body, run_cfg, seq, seq_true, gt, mp_idx, T: int) -> dict:
    from cari4d.human.alignment import align_to_depth
    from cari4d.human.fit import fit_body_to_observations

    with Clock() as c:
        params, track = fit_body_to_observations(obs, cam, body, replace(run_cfg.human_fit, timings={}))
    r = {"fit_s_per_frame": c.wall / T, "fit_cpu_s_per_frame": c.cpu / T, "fit": _errors(track, gt, mp_idx)}
    for dname, fr in (("true_depth", seq_true), ("estimated_depth", seq)):
        # As the pipeline's stage: the alignment skins the fitted parameters itself.
        with Clock() as c:
            al = align_to_depth(params, body, fr, cam, run_cfg.alignment)
        r[f"aligned_{dname}"] = {**_errors(al.track, gt, mp_idx), "scale": al.scale, "fell_back": al.fell_back,
                                 "reason": al.reason, "refit_error_cm": 100 * al.refit_error,
                                 "align_s_per_frame": c.wall / T, "align_cpu_s_per_frame": c.cpu / T,
                                 "phases_s": {k: round(v, 3) for k, v in al.timings.items()}}
    return r


def run_seed(seed: int, frames: int, width: int, height: int, preset: str, synthetic: bool, workdir: Path,
             settings: tuple[str, ...] = ()) -> dict:
    from cari4d.run.recipes import load_config
    from cari4d.perception.factory import make_human_estimator
    from cari4d.perception.human_pose import observations_from_joints
    from cari4d.synth.generate import _body_model

    with Clock() as c:
        cam, seq, seq_true, gt, fam, inter = _load_sequence(seed, frames, width, height, workdir)
    run_cfg = load_config(fast=preset == "fast", settings=settings)
    body = _body_model()
    mp_idx = body.mediapipe_pose_indices()
    T = len(seq)
    res = {"seed": seed, "family": fam, "interaction": inter, "frames": T, "size": [width, height],
           "generate_s": c.wall}
    with Clock() as c:
        obs_mp = make_human_estimator("mediapipe").estimate(seq, cam)
    res.update(mediapipe_detected_frames=int(obs_mp.detected.sum()), mediapipe_s_per_frame=c.wall / T,
               mediapipe_cpu_s_per_frame=c.cpu / T)
    mp2d = obs_mp.pose2d[obs_mp.detected][:, list(MP_TORSO)]
    gt2d = cam.project(gt.human.joints[obs_mp.detected][:, mp_idx[list(MP_TORSO)]])
    res["mediapipe_torso_px_err"] = float(np.linalg.norm(mp2d - gt2d, axis=-1).mean()) if len(mp2d) else None
    sources = [("mediapipe", obs_mp)]
    if synthetic:
        sources.append(("synthetic", observations_from_joints(gt.human.joints, cam, mp_idx, pixel_noise=2.0,
                                                              world_noise=0.02, seed=seed)))
    for name, obs in sources:
        if not obs.detected.any():
            res[name] = {"error": "no person detected"}
            continue
        r = _fit_and_align(obs, cam, body, run_cfg, seq, seq_true, gt, mp_idx, T)
        est = res["mediapipe_s_per_frame"] if name == "mediapipe" else 0.0
        est_cpu = res["mediapipe_cpu_s_per_frame"] if name == "mediapipe" else 0.0
        r["end_to_end_s_per_frame"] = est + r["fit_s_per_frame"] + r["aligned_estimated_depth"]["align_s_per_frame"]
        r["end_to_end_cpu_s_per_frame"] = est_cpu + r["fit_cpu_s_per_frame"] \
            + r["aligned_estimated_depth"]["align_cpu_s_per_frame"]
        res[name] = r
    res["depth_estimate_scale"] = float(gt.extras["depth_scale"]) if "depth_scale" in gt.extras else None
    res["load_average"] = list(os.getloadavg())
    return res


def _summary(results: list[dict]) -> dict:
    """Means over sequences of the mediapipe source, and the issue's targets."""
    mp = [r["mediapipe"] for r in results if "fit" in r.get("mediapipe", {})]
    if not mp:
        return {}
    mean = lambda f: float(np.mean([f(r) for r in mp]))  # noqa: E731
    true_root = mean(lambda r: r["aligned_true_depth"]["root_err_cm"])
    est_pct = mean(lambda r: r["aligned_estimated_depth"]["root_err_pct_of_distance"])
    e2e = mean(lambda r: r["end_to_end_s_per_frame"])
    e2e_cpu = mean(lambda r: r["end_to_end_cpu_s_per_frame"])
    return {"mediapipe_mean": {
        "root_err_cm_true_depth": true_root, "root_err_pct_estimated_depth": est_pct,
        "end_to_end_s_per_frame": e2e, "end_to_end_cpu_s_per_frame": e2e_cpu,
        "mediapipe_s_per_frame": float(np.mean([r["mediapipe_s_per_frame"] for r in results])),
        "fit_s_per_frame": mean(lambda r: r["fit_s_per_frame"]),
        "align_s_per_frame": mean(lambda r: r["aligned_estimated_depth"]["align_s_per_frame"]),
        "mpjpe_rel_cm_landmarks_true_depth": mean(lambda r: r["aligned_true_depth"]["mpjpe_rel_cm_landmarks"]),
        "cd_h_cm_true_depth": mean(lambda r: r["aligned_true_depth"]["cd_h_cm_first_frame_aligned"]),
    }, "targets": {
        "root_err_true_depth_le_5cm": true_root <= 5.0, "root_err_estimate_le_10pct": est_pct <= 10.0,
        "end_to_end_le_0.3s_per_frame_wall": e2e <= 0.3, "end_to_end_le_0.3s_per_frame_cpu": e2e_cpu <= 0.3,
    }}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="benchmarks/results/human.json")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seeds", default="1000,1003,1005")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--preset", choices=("default", "fast"), default="default",
                    help="fit/alignment config of `cari4d run` (default) or of `--fast` / the demo")
    ap.add_argument("--no-synthetic", action="store_true", help="skip the true-joints observation source")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a setting of the run's configuration, as `cari4d run --set` (repeatable)")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)  # the machine is shared: one thread per process
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for s in a.seeds.split(","):
            results.append(run_seed(int(s), a.frames, a.width, a.height, a.preset, not a.no_synthetic, Path(tmp),
                                    tuple(a.set)))
            print(json.dumps(results[-1], indent=1), flush=True)
    out = {"benchmark": "human_track", "machine": f"{platform.processor() or platform.machine()}, "
           f"{os.cpu_count()} CPU cores (shared)", "torch_threads": 1,
           "note": "wall time includes contention from other processes (see load_average); CPU time does not",
           "config": vars(a), "summary": _summary(results), "results": results}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print("wrote", a.out)


if __name__ == "__main__":
    main()
