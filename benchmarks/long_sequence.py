"""A long sequence from a short one, for memory and speed benchmarks of long videos: the frames of
SRC played forwards, then backwards, then forwards again (ping-pong, so no frame jumps), as symbolic
links, until FRAMES frames.

    python benchmarks/long_sequence.py out/bench_end_to_end/seq_1000_1200 out/long_10000 --frames 10000

The ground truth is ping-ponged the same way only with ``--gt``: a run evaluates a stitched video
only up to 3 000 frames (`cari4d.run.stitch.EVAL_MAX_FRAMES`), and 10 000 frames of body vertices
are 1.6 GB.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np

FRAME_DIRS = ("rgb", "depth", "masks/human", "masks/object")
STATIC_FILES = ("camera.json", "object_mesh.ply")
MESH_KEYS = {"object_vertices", "object_faces", "object_vertex_colors", "human_faces", "joint_names",
             "body_params_shape"}


def ping_pong(n_source: int, frames: int) -> np.ndarray:
    """Index of the source frame for each of `frames` output frames: 0..n-1, n-2..1, 1..n-1, ..."""
    if n_source < 2:
        raise ValueError("a ping-pong needs a source of at least two frames")
    period = np.concatenate([np.arange(n_source), np.arange(n_source - 2, 0, -1)])
    return period[np.arange(frames) % len(period)]


def link_frames(src: Path, dst: Path, index: np.ndarray) -> None:
    for sub in FRAME_DIRS:
        files = sorted((src / sub).glob("*.png"))
        if not files:
            continue
        if len(files) < index.max() + 1:
            raise SystemExit(f"{src / sub} has {len(files)} frames; the source has more ({index.max() + 1}).")
        (dst / sub).mkdir(parents=True, exist_ok=True)
        for i, j in enumerate(index):
            (dst / sub / f"{i:06d}.png").symlink_to(files[j].resolve())


def ping_pong_gt(src: Path, dst: Path, index: np.ndarray) -> None:
    """gt.npz with every per-frame key indexed like the frames (the file's keys, docs/formats.md)."""
    with np.load(src / "gt" / "gt.npz", allow_pickle=False) as z:
        n = len(z["frames"])
        arrays = {}
        for key in z.files:
            a = z[key]
            per_frame = a.ndim and a.shape[0] == n and key not in MESH_KEYS
            arrays[key] = a[index] if per_frame else a
    arrays["frames"] = np.arange(len(index))
    (dst / "gt").mkdir(parents=True, exist_ok=True)
    np.savez(dst / "gt" / "gt.npz", **arrays)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    ap.add_argument("--frames", type=int, required=True)
    ap.add_argument("--gt", action="store_true", help="ping-pong the ground truth too")
    args = ap.parse_args()
    n_source = len(list((args.src / "rgb").glob("*.png")))
    index = ping_pong(n_source, args.frames)
    if args.dst.exists():
        raise SystemExit(f"{args.dst} exists; remove it or name another folder.")
    args.dst.mkdir(parents=True)
    for name in STATIC_FILES:
        if (args.src / name).is_file():
            shutil.copy2(args.src / name, args.dst / name)
    link_frames(args.src, args.dst, index)
    if args.gt:
        ping_pong_gt(args.src, args.dst, index)
    print(f"{args.dst}: {args.frames} frames from {n_source} ({'with' if args.gt else 'without'} ground truth)")


if __name__ == "__main__":
    main()
