"""Monocular RGB alone against the same sequences with their simulated depth (issue: monocular RGB).

For each synth-bench sequence and variant, runs the pipeline (fast preset) and records the paper-
protocol metrics (first-frame aligned and camera frame), the object's scale error (diagonal of the
result's object mesh over the ground truth's) and the person's root error (distance between the
predicted and true body centroids, mean over frames, over the true distance to the camera):

- ``sensor``: the sequence as generated, its simulated monocular depth estimate in depth/;
- ``body``: the same sequence with ``--depth body`` (depth/ ignored: the person is the ruler);
- ``body_nocam``: a copy without depth/ and without camera.json, opened with the default
  intrinsics (60 degree horizontal field of view; the synth-bench cameras have 55-70 degrees,
  each row records its own as ``true_hfov_deg``). With ``--fov`` set to the true field of view
  the camera equals camera.json's exactly (a unit test checks that), so that variant is the
  ``body`` row.

    python benchmarks/bench_monocular.py --data out/bench/data/synth-bench --out out/bench_mono \\
        --only 00,02,04,05,09,10 --variants sensor,body,body_nocam

Writes OUT/monocular.json (per sequence and variant, and the ratios against ``sensor``).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
from datetime import date
from pathlib import Path

import numpy as np

from variant_runs import sequence_view

VARIANTS = {
    "sensor": {"depth": {"backend": "sensor"}},
    "body": {"depth": {"backend": "body"}},
    "body_nocam": {"depth": {"backend": "auto"}},
}


def _diag(v: np.ndarray) -> float:
    return float(np.linalg.norm(np.ptp(np.asarray(v, np.float64), axis=0)))


def geometry_errors(result: Path, gt: Path) -> dict:
    """Object scale ratio and the person's root error relative to the camera distance."""
    r, g = np.load(result), np.load(gt)
    pc, gc = r["human_vertices"].mean(1), g["human_vertices"].mean(1)
    dist = np.linalg.norm(gc, axis=-1)
    ratio = pc[:, 2] / gc[:, 2]
    return {"object_scale_ratio": _diag(r["object_vertices"]) / _diag(g["object_vertices"]),
            "root_error_rel": float(np.mean(np.linalg.norm(pc - gc, axis=-1) / dist)),
            "root_depth_ratio": float(np.median(ratio)),
            # scale drift: how much the person's depth error changes over the video (one camera,
            # one person: a constant ratio is a size error, a varying one is drift)
            "root_depth_ratio_iqr": float(np.subtract(*np.percentile(ratio, [75, 25])))}


def run_variant(seq: Path, work: Path, variant: str, fast: bool) -> dict:
    from cari4d.run.recipes import load_config
    from cari4d.run.runner import run_sequence

    src = seq
    if variant == "body_nocam":  # only rgb, masks, the object mesh and gt
        src = sequence_view(seq, work / "input" / seq.name, lambda name: name not in ("depth", "camera.json"))
    out = work / "runs" / f"{seq.name}_{variant}"
    cfg = load_config(None, fast=fast, overrides=VARIANTS[variant])
    t0 = time.process_time()
    run_sequence(src, out, cfg, show_progress=False, outputs=False)
    info = json.loads((out / "run.json").read_text())
    m = info["metrics"]
    stage_s = {k: v.get("seconds", v.get("computed_seconds")) for k, v in info["stages"].items()}
    true = json.loads((seq / "camera.json").read_text())
    return {"true_hfov_deg": float(np.degrees(2 * np.arctan(0.5 * true["width"] / true["fx"]))),
            "used_fx_over_true": float(info["camera"]["fx"] / true["fx"]), "means": m["summary"], "camera_frame": m.get("camera_frame", {}).get("means", m.get("camera_frame")),
            **geometry_errors(out / "result.npz", seq / "gt" / "gt.npz"),
            "object_metric": info.get("object_metric"), "camera_source": info.get("camera_source"),
            "stage_seconds": stage_s, "cpu_seconds": time.process_time() - t0, "frames": info["frames"]}


def _cd_c(row: dict, frame: str) -> float:
    d = row["means"] if frame == "aligned" else row["camera_frame"]
    return float(d["cd_c"]) if isinstance(d, dict) and "cd_c" in d else float("nan")


def summarise(rows: dict) -> dict:
    out = {}
    for variant in {v for r in rows.values() for v in r}:
        if variant == "sensor":
            continue
        pairs = [(r[variant], r["sensor"]) for r in rows.values() if variant in r and "sensor" in r]
        out[variant] = {
            "cd_c_ratio_aligned": [_cd_c(a, "aligned") / _cd_c(b, "aligned") for a, b in pairs],
            "cd_c_ratio_camera": [_cd_c(a, "camera") / _cd_c(b, "camera") for a, b in pairs],
            "object_scale_error": [abs(a["object_scale_ratio"] - 1) for a, _ in pairs],
            "root_error_rel": [a["root_error_rel"] for a, _ in pairs],
        }
        for k in list(out[variant]):
            out[variant][f"{k}_mean"] = float(np.nanmean(out[variant][k])) if out[variant][k] else None
    return out


def rescore(res_file: Path, data: Path) -> None:
    """Recompute `geometry_errors` of every row from its run's result.npz (after a change to them)."""
    res = json.loads(res_file.read_text())
    for seq, variants in res["rows"].items():
        for variant, row in variants.items():
            row.update(geometry_errors(res_file.parent / "runs" / f"{seq}_{variant}" / "result.npz",
                                       data / seq / "gt" / "gt.npz"))
    res["summary"] = summarise(res["rows"])
    res_file.write_text(json.dumps(res, indent=2, default=str))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path("out/bench/data/synth-bench"))
    ap.add_argument("--out", type=Path, default=Path("out/bench_mono"))
    ap.add_argument("--only", default="00,02,04,05,09,10")
    ap.add_argument("--variants", default="sensor,body,body_nocam")
    ap.add_argument("--full", action="store_true", help="the default preset instead of the fast one")
    ap.add_argument("--rescore", action="store_true", help="recompute the geometry errors of finished runs only")
    ap.add_argument("--redo", default="", help="variants to rerun although OUT/monocular.json has them (the "
                                               "stage cache keeps what a code change did not touch)")
    args = ap.parse_args()
    if args.rescore:
        return rescore(args.out / "monocular.json", args.data)
    from cari4d.apps.benchmark import split_sequences

    seqs = split_sequences("synth-bench", args.data.parent, only=args.only.split(","))
    res_file = args.out / "monocular.json"
    rows: dict = json.loads(res_file.read_text())["rows"] if res_file.is_file() else {}
    redo = set(filter(None, args.redo.split(",")))
    for seq in seqs:
        for variant in args.variants.split(","):
            if variant in rows.get(seq.name, {}) and variant not in redo:
                continue  # resumed: this row was measured by an earlier invocation
            rows.setdefault(seq.name, {})[variant] = run_variant(seq, args.out, variant, not args.full)
            commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
            res_file.parent.mkdir(parents=True, exist_ok=True)
            res_file.write_text(json.dumps({
                "benchmark": "monocular", "commit": commit, "date": str(date.today()), "machine": platform.machine(),
                "preset": "default" if args.full else "fast", "rows": rows, "summary": summarise(rows)},
                indent=2, default=str))
            print(seq.name, variant, json.dumps({k: rows[seq.name][variant][k] for k in
                                                 ("object_scale_ratio", "root_error_rel")}), flush=True)


if __name__ == "__main__":
    main()
