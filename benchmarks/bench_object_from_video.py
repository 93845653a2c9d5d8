"""The object from the video alone (issue: object from the video alone), on synth-bench.

Every variant runs without depth (the ``body`` source: the person is the ruler) with the
sequence's true intrinsics (camera.json), so that only the object's inputs differ:

- ``template``: the object's true mesh (object_mesh.ply) and the true masks of every frame;
- ``silhouette``: no mesh (the ``silhouette`` shape backend), the true masks of every frame;
- ``bare``: no mesh and no masks at all: a view of the sequence with rgb/, camera.json and gt/
  only, and ``--object-box`` set to the bounding box of the true frame-0 mask (what a user
  would draw); the object_masks stage makes every mask (GrabCut, then propagation).

Recorded per sequence and variant: the paper-protocol metrics (first-frame aligned and camera
frame, CD-o among them), the object's scale ratio (diagonal of the result's mesh over the
truth's), and for ``bare`` the masks against the true masks: frame-0 IoU of the box prompt,
and the propagated masks' IoU over the frames where the true mask has at least 50 pixels
(mean, 10th percentile, minimum) and the frames marked lost.

    python benchmarks/bench_object_from_video.py --data DATA/synth-bench --out out/bench_ofv \\
        --only 00,02,04,05,09,10 --variants template,silhouette,bare

Writes OUT/object_from_video.json (resumes from it: finished rows are kept unless --redo names
their variant).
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

VARIANTS = ("template", "silhouette", "bare")
MIN_GT_PIXELS = 50


def _gt_mask(seq: Path, t: int) -> np.ndarray:
    from cari4d.io.images import read_mask

    return read_mask(seq / "masks" / "object" / f"{t:06d}.png")


def _box_of(mask: np.ndarray) -> tuple[float, float, float, float]:
    ys, xs = np.nonzero(mask)
    return float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0


def mask_scores(run: Path, seq: Path) -> dict:
    """The object_masks stage's masks of ``run`` against the sequence's true masks."""
    from cari4d.run.cache import StageCache

    masks = StageCache(run / "cache").read("object_masks")
    if masks.packed is None:
        return {}
    ious, n = [], len(masks.packed)
    for t in range(n):
        gt = _gt_mask(seq, t)
        if np.count_nonzero(gt) >= MIN_GT_PIXELS:
            ious.append(_iou(masks.mask(t), gt))
    ious = np.asarray(ious)
    return {"prompt_iou": _iou(masks.mask(masks.frame), _gt_mask(seq, masks.frame)),
            "mask_iou_mean": float(ious.mean()), "mask_iou_p10": float(np.percentile(ious, 10)),
            "mask_iou_min": float(ious.min()), "frames_scored": int(len(ious)),
            "lost_frames": int(np.count_nonzero(masks.lost)), "source": masks.source}


def _scale_ratio(result: Path, gt: Path) -> float:
    r, g = np.load(result), np.load(gt)
    diag = [float(np.linalg.norm(np.ptp(np.asarray(a["object_vertices"], np.float64), axis=0))) for a in (r, g)]
    return diag[0] / diag[1]


def run_variant(seq: Path, work: Path, variant: str, fast: bool) -> dict:
    from cari4d.run.recipes import load_config
    from cari4d.run.runner import run_sequence

    overrides: dict = {"depth": {"backend": "body"}}
    src = seq
    if variant == "silhouette":
        overrides["object_shape"] = {"backend": "silhouette"}
    elif variant == "bare":
        src = sequence_view(seq, work / "input" / seq.name, lambda name: name in ("rgb", "camera.json", "gt"))
        overrides["input"] = {"object_box": _box_of(_gt_mask(seq, 0))}
    out = work / "runs" / f"{seq.name}_{variant}"
    cfg = load_config(None, fast=fast, overrides=overrides)
    t0 = time.process_time()
    run_sequence(src, out, cfg, show_progress=False, outputs=False)
    info = json.loads((out / "run.json").read_text())
    m = info["metrics"]
    row = {"means": m["summary"], "camera_frame": m.get("camera_frame"),
           "object_scale_ratio": _scale_ratio(out / "result.npz", seq / "gt" / "gt.npz"),
           "object_metric": info.get("object_metric"),
           "stage_seconds": {k: v.get("seconds", v.get("computed_seconds")) for k, v in info["stages"].items()},
           "cpu_seconds": time.process_time() - t0, "frames": info["frames"]}
    if variant == "bare":
        row["masks"] = mask_scores(out, seq)
    return row


def _cd(row: dict, key: str, frame: str = "aligned") -> float:
    d = row["means"] if frame == "aligned" else row["camera_frame"]
    return float(d[key]) if isinstance(d, dict) and key in d else float("nan")


def summarise(rows: dict) -> dict:
    out = {}
    for variant in ("silhouette", "bare"):
        pairs = [(r[variant], r["template"]) for r in rows.values() if variant in r and "template" in r]
        if not pairs:
            continue
        s = {f"cd_o_ratio_{fr}": [_cd(a, "cd_o", fr) / _cd(b, "cd_o", fr) for a, b in pairs]
             for fr in ("aligned", "camera")}
        s["object_scale_error"] = [abs(a["object_scale_ratio"] - 1) for a, _ in pairs]
        if variant == "bare":
            s["prompt_iou"] = [a["masks"]["prompt_iou"] for a, _ in pairs]
            s["mask_iou_mean"] = [a["masks"]["mask_iou_mean"] for a, _ in pairs]
        for k in list(s):
            s[f"{k}_mean"] = float(np.nanmean(s[k]))
        out[variant] = s
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="the synth-bench folder")
    ap.add_argument("--out", type=Path, default=Path("out/bench_ofv"))
    ap.add_argument("--only", default="00,02,04,05,09,10")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--full", action="store_true", help="the default preset instead of the fast one")
    ap.add_argument("--redo", default="", help="variants to rerun although the JSON has them")
    args = ap.parse_args()
    from cari4d.apps.benchmark import split_sequences

    seqs = split_sequences("synth-bench", args.data.parent, only=args.only.split(","))
    res_file = args.out / "object_from_video.json"
    rows: dict = json.loads(res_file.read_text())["rows"] if res_file.is_file() else {}
    redo = set(filter(None, args.redo.split(",")))
    for seq in seqs:
        for variant in args.variants.split(","):
            if variant in rows.get(seq.name, {}) and variant not in redo:
                continue
            rows.setdefault(seq.name, {})[variant] = run_variant(seq, args.out, variant, not args.full)
            commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True).stdout.strip()
            res_file.parent.mkdir(parents=True, exist_ok=True)
            res_file.write_text(json.dumps({
                "benchmark": "object_from_video", "commit": commit, "date": str(date.today()),
                "machine": platform.machine(), "preset": "default" if args.full else "fast",
                "rows": rows, "summary": summarise(rows)}, indent=2, default=str))
            row = rows[seq.name][variant]
            print(seq.name, variant, f"cd_o={_cd(row, 'cd_o'):.2f}", f"scale={row['object_scale_ratio']:.3f}",
                  json.dumps(row.get("masks", {})), flush=True)


if __name__ == "__main__":
    main()
