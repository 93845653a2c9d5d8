"""How the synthetic people move, against the recorded motion they are built from.

    PYTHONPATH=src python benchmarks/bench_synth_motion.py --out benchmarks/results/synth_motion.json

For every synth-bench sequence (its scene only: no pixels), the joint-acceleration statistics
(cm/frame^2 at 30 fps, all joints of the body model: mean, 95th percentile, worst frame's mean)
of the generated motion, over all frames and over the frames that play the recorded walk at full
amplitude; and the same statistics of each shipped motion-capture clip played as recorded
on the same person. The ratios compare pooled frames of the whole split.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
from pathlib import Path

import numpy as np


def _acc(J: np.ndarray) -> np.ndarray:
    """(T-2, J) acceleration magnitudes, cm/frame^2."""
    return np.linalg.norm(J[2:] - 2 * J[1:-1] + J[:-2], axis=-1) * 100.0


def _stats(a: np.ndarray) -> dict:
    return {"mean": float(a.mean()), "p95": float(np.percentile(a, 95)), "frames": int(a.shape[0])}


def clip_accelerations(body, shape) -> dict:
    from cari4d.synth import mocap
    from cari4d.synth.motion import _mat_to_rotvec, _Rig

    rig = _Rig(body, shape)
    rt = mocap.Retarget(body.joint_names, body.pose_joint_names, rig.rest_joints())
    out = {}
    for name in mocap.CLIPS:
        go, pose, pos = mocap.play(mocap.load_clip(name), rt)
        out[name] = _acc(rig.joints(_mat_to_rotvec(go), pose, pos))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/synth_motion.json")
    args = ap.parse_args()

    from cari4d.synth.generate import SPLITS, SynthConfig, build_scene

    t0 = time.perf_counter()
    rows, pooled, walking, clips = [], [], [], {}
    for spec in SPLITS["synth-bench"]:
        sc = build_scene(spec["frames"], spec["seed"], spec["family"], spec["interaction"], SynthConfig())
        m = sc["motion"]
        a = _acc(m.joints)
        amp = getattr(m, "gait_amplitude", None)  # absent before generator version 2
        walk = (amp[1:-1] > 0.95) if amp is not None else np.zeros(len(a), bool)
        row = {"sequence": spec["name"], "all": _stats(a), "worst_frame": float(a.mean(1).max()),
               "stature_m": float(sc.get("stature", np.nan)), "camera_motion": sc.get("camera_motion", "")}
        if walk.any():
            row["walking"] = _stats(a[walk])
            walking.append(a[walk])
        pooled.append(a)
        for k, v in clip_accelerations(sc["body"], m.body_params.shape.numpy()).items():
            clips.setdefault(k, []).append(v)
        rows.append(row)
        print(spec["name"], json.dumps(row))
    gen = _stats(np.concatenate(pooled))
    gen_walk = _stats(np.concatenate(walking)) if walking else {"mean": float("nan"), "p95": float("nan"), "frames": 0}
    clip_stats = {k: _stats(np.concatenate(v)) for k, v in clips.items()}
    ref = _stats(np.concatenate([np.concatenate(v) for v in clips.values()]))
    result = {
        "benchmark": "synth_motion", "split": "synth-bench", "joints": "all joints of the body model",
        "units": "cm/frame^2 at 30 fps",
        "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
        "date": time.strftime("%Y-%m-%d"), "machine": platform.processor() or platform.machine(),
        "generated_all_frames": gen, "generated_walking_frames": gen_walk,
        "mocap_clips": clip_stats, "mocap_pooled": ref,
        "ratio_all_to_mocap": {"mean": gen["mean"] / ref["mean"], "p95": gen["p95"] / ref["p95"]},
        "ratio_walking_to_mocap": {"mean": gen_walk["mean"] / ref["mean"], "p95": gen_walk["p95"] / ref["p95"]},
        "sequences": rows, "seconds": time.perf_counter() - t0,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(json.dumps({k: result[k] for k in ("generated_all_frames", "generated_walking_frames", "mocap_pooled",
                                             "ratio_all_to_mocap", "ratio_walking_to_mocap")}, indent=1))


if __name__ == "__main__":
    main()
