"""The object from the video alone on real footage recorded by others: a hand moving an object.

Each clip runs end to end as a user would run it (`cari4d run VIDEO --object-box ...`: no depth,
no camera file, no mesh, no masks beyond the box). The box is the bounding box of frame 0's
reference mask (what a user would draw). The reference masks are colour thresholds, one per clip,
checked by eye on the overlay (docs/object_from_video.md): ``cup``, a dark cup before a white
wall (value < 100 and, unless very dark, saturation < 90); ``box``, a yellow box (hue 12-32,
saturation and value > 120); the largest component, after a small opening/closing.

Recorded per clip: the object masks of the object_masks stage against the reference (IoU per
frame), the projected reconstruction's bounding box against the reference mask's (box IoU per
frame, the issue's measure), the reconstructed object's metric extent and distance, the frames
with a body, stage seconds; and an overlay strip (reference box green, projected reconstruction
red outline) as a PNG.

    python benchmarks/bench_real_objects.py cup.mp4 box.mp4 --out out/bench_real_objects \\
        --source "Debian opencv-doc 4.6.0+dfsg-12: html/cup.mp4.gz, html/box.mp4.gz"

The clip's name (its stem) chooses its reference threshold. Writes OUT/real_objects.json.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import subprocess
import time
from datetime import date
from pathlib import Path

import numpy as np

STRIP_FRAMES = 4


def reference_mask(kind: str, rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool: the clip's colour-threshold reference mask of the object."""
    import cv2

    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV).astype(int)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    if kind == "cup":
        # near black is "saturated" in HSV (noise over a tiny value): dark enough is cup either way
        m = (v < 100) & ((s < 90) | (v < 45))
        m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    elif kind == "box":
        m = (h >= 12) & (h <= 32) & (s > 120) & (v > 120)
        m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    else:
        raise SystemExit(f"no reference threshold for clip kind {kind!r} (cup, box)")
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m)
    if n < 2:
        return np.zeros(m.shape, bool)
    return lab == 1 + int(np.argmax(stats[1:, 4]))


def bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    ys, xs = np.nonzero(mask)
    return None if len(xs) == 0 else (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)


def box_iou(a, b) -> float:
    if a is None or b is None:
        return 0.0
    w = max(0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    area = lambda r: (r[2] - r[0]) * (r[3] - r[1])  # noqa: E731
    return inter / float(area(a) + area(b) - inter)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0


def projected_masks(result: Path) -> np.ndarray:
    """(T, H, W) bool silhouettes of the result's object in its camera."""
    from cari4d.core.types import Camera
    from cari4d.geometry.render import render_object_poses

    r = np.load(result)
    K, (w, h) = r["camera_K"], r["image_size"]
    cam = Camera(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(w), int(h))
    out = render_object_poses(cam, r["object_vertices"], r["object_faces"], r["object_pose"], maps=("instance",))
    return out.instance >= 0


def _reader(video: Path, out: Path):
    """``video`` opened at the working size of the run in ``out``."""
    from cari4d.io.input_options import InputOptions
    from cari4d.io.sequence import open_sequence

    size = json.loads((out / "run.json").read_text())["config"]["input"]["max_size"]
    return open_sequence(video, InputOptions(max_size=size))


def score(video: Path, out: Path, kind: str) -> dict:
    """Per-frame measures of the run in ``out`` on ``video`` against the reference masks."""
    from cari4d.run.cache import StageCache

    reader = _reader(video, out)
    masks = StageCache(out / "cache").read("object_masks")
    proj = projected_masks(out / "result.npz")
    rows = []
    for t in range(len(reader)):
        ref = reference_mask(kind, reader.rgb(t))
        rows.append({"mask_iou": mask_iou(masks.mask(t), ref), "box_iou": box_iou(bbox(proj[t]), bbox(ref)),
                     "ref_px": int(np.count_nonzero(ref))})
    return {"per_frame": rows, "mask_iou_mean": float(np.mean([r["mask_iou"] for r in rows])),
            "box_iou_mean": float(np.mean([r["box_iou"] for r in rows])),
            "box_iou_min": float(np.min([r["box_iou"] for r in rows])),
            "box_iou_at_least_0.5": float(np.mean([r["box_iou"] >= 0.5 for r in rows]))}


def overlay_strip(video: Path, out: Path, kind: str, png: Path) -> None:
    """STRIP_FRAMES frames side by side: reference box (green), reconstruction outline (red)."""
    import cv2

    reader = _reader(video, out)
    proj = projected_masks(out / "result.npz")
    tiles = []
    for t in np.linspace(0, len(reader) - 1, STRIP_FRAMES).round().astype(int):
        img = np.ascontiguousarray(reader.rgb(int(t)))
        ref = bbox(reference_mask(kind, img))
        contours, _ = cv2.findContours(proj[t].astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, (255, 40, 40), 2)
        if ref is not None:
            cv2.rectangle(img, ref[:2], (ref[2] - 1, ref[3] - 1), (40, 220, 40), 1)
        tiles.append(img)
    png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(png), cv2.cvtColor(np.concatenate(tiles, 1), cv2.COLOR_RGB2BGR))


def run_clip(video: Path, work: Path, fast: bool, config: dict) -> dict:
    from cari4d.io.sequence import open_sequence
    from cari4d.run.recipes import load_config
    from cari4d.run.runner import run_sequence

    kind = video.stem.split("_")[0]
    first = open_sequence(video).rgb(0)
    box = bbox(reference_mask(kind, first))
    out = work / "runs" / video.stem
    cfg = load_config(None, fast=fast, overrides={**config, "input": {"object_box": tuple(map(float, box))}})
    t0 = time.process_time()
    run_sequence(video, out, cfg, show_progress=False, outputs=False)
    cpu = time.process_time() - t0
    info = json.loads((out / "run.json").read_text())
    r = np.load(out / "result.npz")
    v = np.asarray(r["object_vertices"], np.float64)
    centre = np.einsum("tij,j->ti", r["object_pose"][:, :3, :3], v.mean(0)) + r["object_pose"][:, :3, 3]
    row = {"clip": video.name, "sha256": hashlib.sha256(video.read_bytes()).hexdigest(), "kind": kind,
           "object_box_px": box, "num_frames": info["frames"], "cpu_seconds": cpu,
           "object_extent_m": np.sort(np.ptp(v, 0)).tolist(), "object_distance_m_median": float(
               np.median(np.linalg.norm(centre, axis=-1))),
           "body_frames": int(np.count_nonzero(r["human_detected"])) if "human_detected" in r else None,
           "object_metric": info.get("object_metric"), "camera_source": info.get("camera_source"),
           "stage_seconds": {k: v.get("seconds") for k, v in info["stages"].items()}}
    row.update(score(video, out, kind))
    overlay_strip(video, out, kind, work / f"real_{kind}_overlay.png")
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("videos", type=Path, nargs="+")
    ap.add_argument("--out", type=Path, default=Path("out/bench_real_objects"))
    ap.add_argument("--full", action="store_true", help="the default preset instead of the fast one")
    ap.add_argument("--source", default="", help="where the clips come from (recorded in the JSON)")
    args = ap.parse_args()
    rows = [run_clip(v, args.out, not args.full, {}) for v in args.videos]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    res = {"benchmark": "real_objects", "commit": commit, "date": str(date.today()), "machine": platform.machine(),
           "preset": "default" if args.full else "fast", "source": args.source, "clips": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "real_objects.json").write_text(json.dumps(res, indent=2, default=str))
    for r in rows:
        print(r["clip"], f"mask IoU {r['mask_iou_mean']:.3f}", f"box IoU mean {r['box_iou_mean']:.3f}",
              f"min {r['box_iou_min']:.3f}", f">=0.5 on {100 * r['box_iou_at_least_0.5']:.0f} %",
              f"extent {np.round(r['object_extent_m'], 3).tolist()} m", flush=True)


if __name__ == "__main__":
    main()
