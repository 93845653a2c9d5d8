"""Synthetic data benchmark: generation time of one sequence and mediapipe's detection rate on it.

    PYTHONPATH=src python benchmarks/bench_synth.py --frames 300 --out benchmarks/results/synth.json
    PYTHONPATH=src python benchmarks/bench_synth.py --contact-sheet docs/img/synth_contact_sheet.jpg --split-dir DATA/synth-bench
    PYTHONPATH=src python benchmarks/bench_synth.py --split-dir DATA/synth-bench --out benchmarks/results/synth_detection.json

Writes JSON: total seconds, seconds before the first frame (object + motion/IK + skinning setup),
seconds per rendered+written frame, and the fraction of frames in which mediapipe's pose detector
(video mode, model_complexity=1) finds a person whose hips lie inside the GT human mask's box.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def detection_rate(seq_dir: Path, max_frames: int | None = None) -> dict:
    import mediapipe as mp

    from cari4d.io.sequence import open_sequence

    reader = open_sequence(seq_dir)
    W, H = reader.camera.width, reader.camera.height
    n = len(reader) if max_frames is None else min(len(reader), max_frames)
    hits = 0
    t0 = time.perf_counter()
    with mp.solutions.pose.Pose(static_image_mode=False, model_complexity=1) as pose:
        for t in range(n):
            f = reader[t]
            res = pose.process(np.ascontiguousarray(f.rgb))
            if res.pose_landmarks is None or not f.human_mask.any():
                continue
            lm = res.pose_landmarks.landmark
            hip = ((lm[23].x + lm[24].x) / 2 * W, (lm[23].y + lm[24].y) / 2 * H)
            ys, xs = np.nonzero(f.human_mask)
            if xs.min() - 5 <= hip[0] <= xs.max() + 5 and ys.min() - 5 <= hip[1] <= ys.max() + 5:
                hits += 1
    return {"frames": n, "detected": hits, "rate": hits / max(n, 1),
            "seconds_per_frame": (time.perf_counter() - t0) / max(n, 1)}


def split_detection(split_dir: Path) -> dict:
    """mediapipe's detection rate on every sequence of a generated split folder."""
    rows = {}
    for seq in sorted(p for p in split_dir.iterdir() if (p / "gt" / "gt.npz").exists()):
        r = detection_rate(seq)
        r["view"] = str(np.load(seq / "gt" / "gt.npz")["camera_view"])
        rows[seq.name] = r
        print(seq.name, r)
    full = [r for r in rows.values() if r["view"] == "full"]
    return {"benchmark": "synth_detection", "split_dir": split_dir.name, "sequences": rows,
            "full_view_rate": sum(r["detected"] for r in full) / max(sum(r["frames"] for r in full), 1),
            "model_complexity": 1}


def contact_sheet(path: Path, seeds=((101, "crate", "lift_carry"), (102, "bottle", "one_hand"),
                                     (103, "chair", "push"), (104, "stool", "rotate"),
                                     (105, "bucket", "lift_carry"), (106, "irregular", "one_hand")),
                  frames: int = 40, size=(320, 240), split_dir: Path | None = None) -> None:
    """Rows of frames at 0 / 33 / 50 / 75 %, the depth estimate and the masks: of new 40-frame
    sequences, or (``split_dir``) of sequences of a generated split, every other one."""
    from PIL import Image

    from cari4d.synth import generate_sequence

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        if split_dir is not None:
            seqs = sorted(p for p in split_dir.iterdir() if (p / "gt" / "gt.npz").exists())[::2]
        else:
            seqs = [generate_sequence(Path(tmp) / str(seed), frames=frames, seed=seed, family=fam,
                                      interaction=inter, width=size[0], height=size[1])
                    for seed, fam, inter in seeds]
        for p in seqs:
            n = len(list((p / "rgb").glob("*.png")))
            # Start, reach/grasp, held, late: the phases of every interaction script.
            pick = (np.array([0.0, 0.33, 0.5, 0.75]) * (n - 1)).round().astype(int)
            ims = [np.array(Image.open(p / "rgb" / f"{t:06d}.png")) for t in pick]
            d = np.array(Image.open(p / "depth" / f"{pick[2]:06d}.png")).astype(float)
            d = (255 * (1 - d / max(d.max(), 1))).astype(np.uint8)
            ims.append(np.repeat(d[..., None], 3, -1))
            m = np.zeros(ims[0].shape, np.uint8)
            m[np.array(Image.open(p / "masks" / "human" / f"{pick[2]:06d}.png")) > 0] = (60, 120, 255)
            m[np.array(Image.open(p / "masks" / "object" / f"{pick[2]:06d}.png")) > 0] = (255, 140, 0)
            ims.append(m)
            rows.append(np.concatenate(ims, 1))
    sheet = np.concatenate(rows, 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    k = 2 if split_dir is None else 4
    Image.fromarray(sheet).resize((sheet.shape[1] // k, sheet.shape[0] // k), Image.LANCZOS).save(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--family", default="box")
    ap.add_argument("--interaction", default="lift_carry")
    ap.add_argument("--mp-frames", type=int, default=None, help="detect on the first N frames (default all)")
    ap.add_argument("--mp-seqs", type=int, default=0,
                    help="also measure detection on N extra 60-frame sequences of random families")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/synth.json"))
    ap.add_argument("--keep", type=Path, default=None, help="keep the generated sequence here")
    ap.add_argument("--contact-sheet", type=Path, default=None, help="only render the docs contact sheet")
    ap.add_argument("--split-dir", type=Path, default=None,
                    help="a generated split: the contact sheet from its sequences, or (alone) mediapipe's "
                         "detection rate on each of them")
    args = ap.parse_args()
    if args.contact_sheet is not None:
        contact_sheet(args.contact_sheet, split_dir=args.split_dir)
        print(f"wrote {args.contact_sheet}")
        return
    if args.split_dir is not None:
        res = split_detection(args.split_dir)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2))
        print(json.dumps({"full_view_rate": res["full_view_rate"]}))
        return

    from cari4d.synth import generate_sequence
    from cari4d.synth.generate import _body_model

    t_load = time.perf_counter()
    _body_model()  # the model load is a one-off per process, reported apart
    load_s = time.perf_counter() - t_load
    first = {}

    def progress(done, total):
        if done == 1:
            first["t"] = time.perf_counter()

    with tempfile.TemporaryDirectory() as tmp:
        out = args.keep or Path(tmp) / "seq"
        t0 = time.perf_counter()
        generate_sequence(out, frames=args.frames, seed=args.seed, family=args.family,
                          interaction=args.interaction, width=args.width, height=args.height,
                          progress=progress)
        total = time.perf_counter() - t0
        setup = first["t"] - t0
        det = detection_rate(out, args.mp_frames)
        extra = []
        for i in range(args.mp_seqs):
            p = generate_sequence(Path(tmp) / f"x{i}", frames=60, seed=2000 + i, width=args.width,
                                  height=args.height)
            r = detection_rate(p)
            r["seed"] = 2000 + i
            r["family"] = str(__import__("numpy").load(p / "gt" / "gt.npz")["object_family"])
            extra.append(r)
    res = {
        "benchmark": "synth",
        "frames": args.frames, "width": args.width, "height": args.height, "seed": args.seed,
        "family": args.family, "interaction": args.interaction,
        "body_model_load_s": round(load_s, 2),
        "generation_s": round(total, 2),
        "setup_before_first_frame_s": round(setup, 2),
        "render_write_s_per_frame": round((total - setup) / args.frames, 4),
        "mediapipe_detection": det,
        "mediapipe_detection_extra": extra,
        "mediapipe_detection_extra_rate": (sum(r["detected"] for r in extra) / max(sum(r["frames"] for r in extra), 1)
                                           if extra else None),
        "machine": {"cpus": __import__("os").cpu_count(), "python": platform.python_version()},
        "note": "2 shared CPU cores; other processes compete, so times are upper bounds.",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
