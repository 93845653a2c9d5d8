"""A resting object keeps still (issue: object rotation), on synth-bench: the rest hold on and off.

Variants, each a full `cari4d run` (fast preset unless --full), sharing the stages before the
object track (``--seed-runs``: a folder of earlier runs named SEQ_on, e.g. bench_human_temporal's):

- ``rest_on``: the default (`SelectionConfig.rest_mask_iou` 0.95: the pose is held while the
  object's image is unchanged);
- ``rest_off``: ``selection.rest_mask_iou = 0`` (every frame tracked).

Per sequence and variant, over the frames where the true object rests untouched (from frame 0
until its true pose in the world first changes by 0.05 deg or 0.5 mm, or a hand first touches it;
the estimate is taken to the world by the true camera motion): the largest change of the
estimated pose from its first frame (rotation in degrees, symmetry-aware about the object's
symmetry axis, and translation in mm); over the whole sequence the paper-protocol metrics (CD-o, rotation error
relative to frame 0, Acc-o) and the object track's seconds per frame.

    python benchmarks/bench_object_rest.py --data DATA/synth-bench --out out/bench_rest \\
        --seed-runs out/bench_temporal/runs --only 00,02,04,05,09,10

Writes OUT/object_rest.json (resumes from it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from variant_runs import metric_means, run_all, run_variant, seeded_split_arguments, split_of, stage_seconds

VARIANTS = {"rest_on": {}, "rest_off": {"selection": {"rest_mask_iou": 0.0}}}


def first_move(P: np.ndarray, tol_deg: float = 0.05, tol_m: float = 0.0005) -> int:
    """Number of leading frames whose pose (T, 4, 4) equals frame 0's within the tolerances."""
    from cari4d.eval.measures import rotation_error_deg

    ang = rotation_error_deg(P[:, :3, :3], np.repeat(P[:1, :3, :3], len(P), 0))
    moved = (ang > tol_deg) | (np.linalg.norm(P[:, :3, 3] - P[0, :3, 3], axis=-1) > tol_m)
    return int(np.argmax(moved)) if moved.any() else len(P)


def rest_drift(result: Path, gt: Path, scale: float = 1.0) -> dict:
    """The estimate's largest pose change over the frames where the true object rests untouched
    (before it first moves and before the first contact), in the world frame when the ground
    truth has the camera's motion (``camera_extrinsics_world``: under a moving camera a resting
    object moves in the camera frame; the estimate is taken to the world by the true camera), else
    in the camera frame. ``scale``: the result's metric against the truth's (the depth estimate's
    ``depth_scale`` when the run used the sequence's depth): the true camera's travel is taken at
    that scale, so that a result uniformly 1.1x too large but still in its own world measures
    still; ``translation_change_max_mm_unscaled`` is the same against the unscaled travel."""
    from cari4d.eval.measures import rotation_error_deg

    r, g = np.load(result), np.load(gt)
    G, E = np.asarray(g["object_pose"], np.float64), np.asarray(r["object_pose"], np.float64)
    frame, worlds = "camera", {"": E, "_unscaled": E}
    if "camera_extrinsics_world" in g.files:
        ext = np.asarray(g["camera_extrinsics_world"], np.float64)
        at_scale = ext.copy()
        at_scale[:, :3, 3] *= scale
        G, frame = np.linalg.inv(ext) @ G, "world"
        worlds = {"": np.linalg.inv(at_scale[:len(E)]) @ E, "_unscaled": np.linalg.inv(ext[:len(E)]) @ E}
    n = first_move(G)
    if "contacts" in g.files and np.asarray(g["contacts"]).any():  # untouched: before the first contact
        n = min(n, int(np.argmax(np.asarray(g["contacts"]).any(-1))))
    if n < 2:
        return {"rest_frames": n, "frame": frame}
    E = worlds[""][:n]
    sym = str(g["object_symmetry"]) if "object_symmetry" in g.files else "none"
    # the estimate's own frame is the template's here (the sequence's mesh), so its symmetry holds
    ang = rotation_error_deg(E[:, :3, :3], np.repeat(E[:1, :3, :3], n, 0), sym)
    d = {k: np.linalg.norm(W[:n, :3, 3] - W[0, :3, 3], axis=-1) * 1000 for k, W in worlds.items()}
    return {"rest_frames": n, "rotation_change_max_deg": float(ang.max()), "rotation_change_mean_deg": float(ang.mean()),
            "translation_change_max_mm": float(d[""].max()), "translation_change_mean_mm": float(d[""].mean()),
            "translation_change_max_mm_unscaled": float(d["_unscaled"].max()), "scale": float(scale),
            "symmetry": sym, "frame": frame}


def run_scale(info: dict, gt: Path) -> float:
    """The result's metric against the truth's for `rest_drift`: the depth estimate's scale when the
    run (run.json ``info``) used the sequence's depth, else 1."""
    g = np.load(gt)
    sensor = info.get("backends", {}).get("depth") == "sensor"
    return float(g["depth_scale"]) if sensor and "depth_scale" in g.files else 1.0


def rest_summary(rests: list[dict]) -> dict:
    """The worst and the mean over sequences of the `rest_drift` maxima (those with >= 2 rest frames)."""
    rest = [r for r in rests if r.get("rest_frames", 0) >= 2]
    s = {"sequences_with_rest": len(rest)}
    for key in ("rotation_change_max_deg", "translation_change_max_mm"):
        s[f"{key}_worst"] = float(max(r[key] for r in rest)) if rest else None
        s[f"{key}_mean"] = float(np.mean([r[key] for r in rest])) if rest else None
    return s


def row_of(seq: Path, work: Path, seeds: Path | None, variant: str, fast: bool) -> dict:
    out = work / "runs" / f"{seq.name}_{variant}"
    seed = seeds / f"{seq.name}_on" if seeds is not None else work / "runs" / f"{seq.name}_rest_on"
    info = run_variant(seq, out, VARIANTS[variant], seed, fast)
    secs = stage_seconds(info)
    frames = int(info["frames"])
    return {"means": info["metrics"]["summary"], "camera_frame": info["metrics"].get("camera_frame"),
            "frames": frames,
            "rest": rest_drift(out / "result.npz", seq / "gt" / "gt.npz", run_scale(info, seq / "gt" / "gt.npz")),
            "object_track_seconds_per_frame": float(secs["object_track"]) / frames}


def summarise(rows: dict) -> dict:
    out = {}
    for v in VARIANTS:
        got = [r[v] for r in rows.values() if v in r]
        if not got:
            continue
        s = {"sequences": len(got), **rest_summary([g["rest"] for g in got])}
        s.update(metric_means(got, ("cd_o", "rot_err_rel", "acc_o")))
        out[v] = s
    return out


def main() -> None:
    ap = seeded_split_arguments(__doc__.split("\n")[0], "out/bench_rest", "rest_on,rest_off")
    args = ap.parse_args()
    seqs = split_of(args)

    def show(name, variant, row):
        print(name, variant, {k: round(v, 2) if isinstance(v, float) else v for k, v in row["rest"].items()},
              {k: round(float(row["means"][k]), 2) for k in ("cd_o", "rot_err_rel") if k in row["means"]}, flush=True)

    run_all("object_rest", seqs, args.variants.split(","), args.out / "object_rest.json",
            set(filter(None, args.redo.split(","))), lambda seq, v: row_of(seq, args.out, args.seed_runs, v, not args.full),
            summarise, {"preset": "default" if args.full else "fast", "variants": VARIANTS}, show)


if __name__ == "__main__":
    main()
