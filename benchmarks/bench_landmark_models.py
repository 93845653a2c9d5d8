"""mediapipe's pose landmark models on synth-bench: ``full`` (in the wheel) against ``heavy``.

mediapipe 0.10.x's wheels carry ``pose_landmark_full.tflite`` only; its legacy API fetches the
``heavy`` model at run time (which fails offline). The npm package ``@mediapipe/pose`` ships
``pose_landmark_heavy.tflite`` (and a ``full`` model byte-identical to the wheel's). Get it with

    npm pack @mediapipe/pose && tar xzf mediapipe-pose-*.tgz package/pose_landmark_heavy.tflite

and pass ``--heavy package/pose_landmark_heavy.tflite``: the file is copied into mediapipe's
``modules/pose_landmark/`` for the run and removed afterwards (when the run put it there).

Per sequence and model: detection rate; 2D landmark error against the true joints projected
(median over landmarks, mean over landmarks with confidence >= 0.4, the hips' median); the world
landmarks' error against the true hip-centred joints (cm); the hips' 2D error in bent frames
(mediapipe's own shoulder-hip-knee angle < 120 deg) against upright ones; CPU seconds per frame.

    python benchmarks/bench_landmark_models.py --data DATA/synth-bench --only 00,04,09 \\
        --heavy package/pose_landmark_heavy.tflite --out benchmarks/results/landmark_models.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import time
from datetime import date
from pathlib import Path

import numpy as np

HIPS = (23, 24)
BENT_DEG = 120.0


def hip_angle_deg(p3: np.ndarray) -> np.ndarray:
    """(T,) mean shoulder-hip-knee angle of (T, 33, 3) mediapipe-ordered points."""
    out = []
    for sh, hip, knee in ((11, 23, 25), (12, 24, 26)):
        u, v = p3[:, sh] - p3[:, hip], p3[:, knee] - p3[:, hip]
        c = (u * v).sum(-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1) + 1e-9)
        out.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    return 0.5 * (out[0] + out[1])


def score(seq: Path, complexity: int) -> dict:
    from cari4d.body import load_body_model
    from cari4d.core.types import Frame
    from cari4d.io.sequence import open_sequence
    from cari4d.perception.mediapipe_pose import MediapipeConfig, MediapipeHumanEstimator

    reader = open_sequence(seq)
    cam = reader.camera
    frames = [Frame(index=t, rgb=reader.rgb(t)) for t in range(len(reader))]
    idx = np.asarray(load_body_model("anny").mediapipe_pose_indices(), int)
    ok = idx >= 0
    gj = np.load(seq / "gt" / "gt.npz")["human_joints"][:, np.where(ok, idx, 0)]
    g2 = np.asarray(cam.project(gj))
    t0 = time.process_time()
    obs = MediapipeHumanEstimator(MediapipeConfig(model_complexity=complexity)).estimate(frames, cam)
    cpu = (time.process_time() - t0) / len(frames)
    det = np.asarray(obs.detected, bool)
    e2 = np.linalg.norm(obs.pose2d - g2, axis=-1)
    hip = 0.5 * (gj[:, 23] + gj[:, 24])
    e3 = np.linalg.norm(obs.pose3d - (gj - hip[:, None]), axis=-1)
    conf = obs.pose_conf >= 0.4
    bent = (hip_angle_deg(obs.pose3d) < BENT_DEG) & det
    hips = e2[:, list(HIPS)].mean(1)
    return {"frames": len(frames), "detected": float(det.mean()), "cpu_seconds_per_frame": cpu,
            "px_median": float(np.median(e2[det][:, ok])),
            "px_mean_confident": float(e2[det][(conf & ok[None])[det]].mean()),
            "hip_px_median": float(np.median(e2[det][:, list(HIPS)])),
            "world_cm_mean": float(e3[det][:, ok].mean() * 100),
            "bent_frames": float(bent.mean()),
            "hip_px_bent": float(hips[bent].mean()) if bent.any() else None,
            "hip_px_upright": float(hips[det & ~bent].mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="the synth-bench folder")
    ap.add_argument("--only", default="00,04,09")
    ap.add_argument("--heavy", type=Path, default=None, help="pose_landmark_heavy.tflite from @mediapipe/pose")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/landmark_models.json"))
    args = ap.parse_args()
    import mediapipe

    from cari4d.apps.benchmark import split_sequences

    target = Path(mediapipe.__file__).parent / "modules" / "pose_landmark" / "pose_landmark_heavy.tflite"
    placed = False
    if args.heavy is not None and not target.exists():
        shutil.copyfile(args.heavy, target)
        placed = True
    models = {"full": 1} | ({"heavy": 2} if target.exists() else {})
    rows: dict = {}
    try:
        for seq in split_sequences("synth-bench", args.data.parent, only=args.only.split(",")):
            rows[seq.name] = {}
            for name, complexity in models.items():
                rows[seq.name][name] = score(seq, complexity)
                print(seq.name, name, {k: round(v, 3) if isinstance(v, float) else v
                                       for k, v in rows[seq.name][name].items()}, flush=True)
    finally:
        if placed:
            target.unlink()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"benchmark": "landmark_models", "commit": commit, "date": str(date.today()),
                                    "machine": platform.machine(), "load_average": os.getloadavg(),
                                    "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
