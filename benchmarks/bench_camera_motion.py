"""The camera's motion from the background (docs/camera_motion.md) against the synthetic truth.

Per sequence: `estimate_camera_motion` on the sequence's frames and depth, with the person's and
the object's masks of an earlier run (``--seed-runs``: run folders named SEQ_on whose cache holds
human_observe and object_masks: what the pipeline itself sees), else the true person silhouette
rendered from the ground truth and the sequence's object masks. Against the true camera motion
(gt's ``camera_extrinsics_world``, relative to frame 0): the rotation error in degrees and the
translation error in mm, the truth's translation scaled by the sequence's depth scale (the depth
is a monocular-like estimate whose scale error moves every metric figure of the run alike), mean
and max over frames, and milliseconds per frame.

    python benchmarks/bench_camera_motion.py --data DATA/synth-bench --out out/bench_camera \\
        --seed-runs SEEDS --only 00,02,04,05,09,10,14,15,16

Writes OUT/camera_motion.json (resumes from it).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from variant_runs import run_all, seeded_split_arguments, split_of


class _Frame:
    def __init__(self, frame, person, obj):
        self.rgb, self.depth, self.human_mask, self.object_mask = frame.rgb, frame.depth, person, obj


def true_person_masks(gt, camera) -> np.ndarray:
    from cari4d.geometry.render import render_object_poses

    V, F = np.asarray(gt["human_vertices"]), np.asarray(gt["human_faces"])
    return np.stack([render_object_poses(camera, V[t], F, np.eye(4)[None]).instance[0] >= 0 for t in range(len(V))])


def frames_of(seq: Path, seed: Path | None, gt):
    from cari4d.io.sequence import open_sequence
    from cari4d.run.cache import StageCache

    reader = open_sequence(seq)
    cache = StageCache(seed / "cache") if seed is not None and (seed / "cache" / "human_observe.npz").exists() else None
    if cache is not None:
        person, masks, source = cache.read("human_observe").person_mask, cache.read("object_masks"), "pipeline"
    else:
        person, masks, source = true_person_masks(gt, reader.camera), None, "true"
    frames = []
    for t in range(len(reader)):
        f = reader[t]
        obj = masks.mask(t) if masks is not None else None
        frames.append(_Frame(f, None if person is None else person[t], obj if obj is not None else f.object_mask))
    return frames, reader.camera, source


def errors(est: np.ndarray, gt, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(T,) rotation error (deg) and (T,) translation error (mm) of ``est`` (frame 0 -> t)."""
    from cari4d.geometry.rotations import geodesic_angle

    E = np.asarray(gt["camera_extrinsics_world"], np.float64)
    truth = E @ np.linalg.inv(E[0])
    rot = np.degrees([geodesic_angle(a[:3, :3], b[:3, :3]) for a, b in zip(est, truth)])
    return rot, np.linalg.norm(est[:, :3, 3] - scale * truth[:, :3, 3], axis=1) * 1000


def row_of(seq: Path, seeds: Path | None) -> dict:
    from cari4d.perception.camera_motion import estimate_camera_motion

    gt = np.load(seq / "gt" / "gt.npz")
    frames, camera, source = frames_of(seq, None if seeds is None else seeds / f"{seq.name}_on", gt)
    t0 = time.process_time()
    cm = estimate_camera_motion(frames, camera)
    cpu = time.process_time() - t0
    rot, tr = errors(cm.extrinsics, gt, float(gt["depth_scale"]))
    E = np.asarray(gt["camera_extrinsics_world"], np.float64)
    moved = np.linalg.norm((E[-1] @ np.linalg.inv(E[0]))[:3, 3]) * 1000
    return {"camera": str(gt["camera_motion"]), "masks": source, "method": cm.method, "info": cm.info,
            "frames": len(frames), "true_travel_mm": float(moved),
            "rot_err_mean_deg": float(rot.mean()), "rot_err_max_deg": float(rot.max()),
            "trans_err_mean_mm": float(tr.mean()), "trans_err_max_mm": float(tr.max()),
            "cpu_ms_per_frame": 1000 * cpu / len(frames)}


def summarise(rows: dict) -> dict:
    got = [r["estimate"] for r in rows.values() if "estimate" in r]
    moving = [g for g in got if g["camera"] != "static"]
    still = [g for g in got if g["camera"] == "static"]
    out = {"sequences": len(got), "moving": len(moving),
           "static_exact": all(g["method"] == "static" and g["rot_err_max_deg"] < 1e-9 for g in still)}
    for k in ("rot_err_mean_deg", "rot_err_max_deg", "trans_err_mean_mm", "trans_err_max_mm", "cpu_ms_per_frame"):
        out[k] = float(np.mean([g[k] for g in moving])) if moving else None
    return {"estimate": out}


def main() -> None:
    ap = seeded_split_arguments(__doc__.split("\n")[0], "out/bench_camera", "estimate",
                                "earlier runs SEQ_on whose masks are used")
    args = ap.parse_args()
    seqs = split_of(args)

    def show(name, variant, row):
        print(name, {k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}, flush=True)

    redo = set(filter(None, args.redo.split(",")))
    run_all("camera_motion", seqs, ["estimate"], args.out / "camera_motion.json", redo,
            lambda seq, v: row_of(seq, args.seed_runs), summarise, {}, show)


if __name__ == "__main__":
    main()
