"""The body's temporal model (issue: a smooth, accurate human), on synth-bench: ablation rows.

Variants, each a full `cari4d run` of the sequence (fast preset unless --full):

- ``off``: the temporal model disabled (``temporal.enabled = false``): the previous pipeline;
- ``on``: the default (the temporal model after the landmark fit and after the depth alignment);
- ``transl_free``: ``on`` with the joint optimisation also moving the body's orientation and
  translation (its joint-acceleration term keeps them smooth);
- ``body_off`` / ``body_on``: the same without depth (``--depth body``, the person as the ruler).

Variants of one sequence share the stages that do not depend on them (the object's): the first
run's cache is copied into the next run's folder, so only the human stages and what follows are
recomputed.

Recorded per sequence and variant: the paper-protocol metrics (first-frame aligned and camera
frame: CD-h, CD-c, Acc-h, MPJPE root-relative), the body centre's (mean of the joints) mean
acceleration against the truth's own, the pelvis's likewise, and the human stages' seconds per
frame (wall, as run.json records them).

    python benchmarks/bench_human_temporal.py --data DATA/synth-bench --out out/bench_temporal \\
        --only 00,02,04,05,09,10 --variants off,on

Writes OUT/human_temporal.json (resumes from it: finished rows are kept unless --redo names
their variant).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from variant_runs import run_all, run_variant, stage_seconds, variant_arguments

VARIANTS = {
    "off": {"temporal": {"enabled": False}},
    "on": {},
    "transl_free": {"joint_opt": {"optimize_transl": True, "optimize_global_orient": True}},
    "body_off": {"temporal": {"enabled": False}, "depth": {"backend": "body"}},
    "body_on": {"depth": {"backend": "body"}},
}
HUMAN_STAGES = ("human_observe", "human_fit", "human_align")


def _mean_acc_cm(x: np.ndarray) -> float:
    """Mean norm of the second difference of (T, 3) positions, cm/frame^2."""
    return float(np.linalg.norm(x[2:] - 2 * x[1:-1] + x[:-2], axis=-1).mean() * 100)


def motion_scores(result: Path, gt: Path) -> dict:
    r, g = np.load(result), np.load(gt)
    pj, gj = np.asarray(r["human_joints"], np.float64), np.asarray(g["human_joints"], np.float64)
    return {"centre_acc": _mean_acc_cm(pj.mean(1)), "centre_acc_gt": _mean_acc_cm(gj.mean(1)),
            "pelvis_acc": _mean_acc_cm(pj[:, 0]), "pelvis_acc_gt": _mean_acc_cm(gj[:, 0]),
            "joint_acc_gt": float(np.linalg.norm(gj[2:] - 2 * gj[1:-1] + gj[:-2], axis=-1).mean() * 100)}


def row_of(seq: Path, work: Path, variant: str, fast: bool) -> dict:
    out = work / "runs" / f"{seq.name}_{variant}"
    base = work / "runs" / f"{seq.name}_{'body_on' if variant.startswith('body') else 'on'}"
    info = run_variant(seq, out, VARIANTS[variant], base, fast)
    frames = int(info["frames"])
    secs = stage_seconds(info)
    human = [secs.get(k) for k in HUMAN_STAGES]
    return {"means": info["metrics"]["summary"], "camera_frame": info["metrics"].get("camera_frame"),
            "frames": frames, "motion": motion_scores(out / "result.npz", seq / "gt" / "gt.npz"),
            "stage_seconds": secs,
            "human_seconds_per_frame": (sum(float(h) for h in human) / frames
                                        if all(isinstance(h, (int, float)) for h in human) else None)}


def summarise(rows: dict) -> dict:
    """Frame-pooled means per variant (equal sequence lengths: the mean of the sequences)."""
    out = {}
    variants = sorted({v for r in rows.values() for v in r})
    for v in variants:
        got = [r[v] for r in rows.values() if v in r]
        s = {"sequences": len(got)}
        for key in ("cd_h", "cd_c", "acc_h", "mpjpe"):
            s[key] = float(np.mean([g["means"][key] for g in got]))
            s[f"{key}_camera"] = float(np.mean([g["camera_frame"][key] for g in got if g.get("camera_frame")]))
        for key in ("centre_acc", "centre_acc_gt", "pelvis_acc", "pelvis_acc_gt"):
            s[key] = float(np.mean([g["motion"][key] for g in got]))
        s["centre_acc_ratio"] = float(np.mean([g["motion"]["centre_acc"] / g["motion"]["centre_acc_gt"] for g in got]))
        hs = [g["human_seconds_per_frame"] for g in got if g["human_seconds_per_frame"] is not None]
        s["human_seconds_per_frame"] = float(np.mean(hs)) if hs else None
        out[v] = s
    return out


def main() -> None:
    ap = variant_arguments(__doc__.split("\n")[0], "out/bench_temporal", "on,off")
    args = ap.parse_args()
    from cari4d.apps.benchmark import split_sequences

    seqs = split_sequences("synth-bench", args.data.parent, only=args.only.split(","))

    def show(name, variant, row):
        print(name, variant, {k: round(float(row["means"][k]), 2) for k in ("cd_h", "acc_h", "mpjpe")},
              {k: round(v, 3) for k, v in row["motion"].items()}, flush=True)

    run_all("human_temporal", seqs, args.variants.split(","), args.out / "human_temporal.json",
            set(filter(None, args.redo.split(","))), lambda seq, v: row_of(seq, args.out, v, not args.full),
            summarise, {"preset": "default" if args.full else "fast", "variants": VARIANTS}, show)


if __name__ == "__main__":
    main()
