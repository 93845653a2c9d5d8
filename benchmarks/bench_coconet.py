"""CoCoNet inference speed on CPU (issue target: <= 0.2 s per frame).

    PYTHONPATH=src python benchmarks/bench_coconet.py --seq OUT/heldout/train_0200 \
        --out benchmarks/results/coconet_speed.json

Runs `cari4d.coconet.refine.refine_sequence` (input crops, rendering, network, applying deltas;
one torch thread) with the packaged checkpoint (or --checkpoint) on a synthetic sequence, starting
from its ground-truth poses, and writes wall and CPU seconds per frame with the machine's load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seq", required=True, type=Path, help="a synthetic sequence folder (with gt/gt.npz)")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/coconet_speed.json"))
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from cari4d.body import load_body_model
    from cari4d.coconet.refine import (RefineConfig, SequenceState, load_coconet, refine_sequence,
                                       resolve_checkpoint)
    from cari4d.io.results import load_result
    from cari4d.io.sequence import open_sequence

    cfg = RefineConfig(checkpoint=a.checkpoint, apply_object=True, apply_body_pose=True, apply_body_transl=True)
    ckpt = resolve_checkpoint(cfg)
    model, _ = load_coconet(ckpt)
    reader = open_sequence(a.seq)
    gt = load_result(a.seq / "gt" / "gt.npz")
    body = load_body_model("anny")
    frames = [reader[t] for t in range(len(reader))]  # decoded up front: the stage, not I/O, is timed
    masks = [f.human_mask for f in frames]
    state = SequenceState({k: v for k, v in gt.human.params.items()}, gt.object.pose)
    runs = []
    for _ in range(a.repeats):
        w, c = time.perf_counter(), time.process_time()
        refine_sequence(model, frames, reader.camera, body, state, gt.object.vertices, gt.object.faces, masks, cfg)
        runs.append({"wall_s": time.perf_counter() - w, "cpu_s": time.process_time() - c})
    T = len(frames)
    best = min(runs, key=lambda r: r["wall_s"])
    res = {"frames": T, "checkpoint": str(ckpt), "window": cfg.window, "crop": model.cfg.crop,
           "runs": runs, "wall_s_per_frame": best["wall_s"] / T, "cpu_s_per_frame": best["cpu_s"] / T,
           "target_s_per_frame": 0.2, "meets_target": best["wall_s"] / T <= 0.2,
           "load_average": os.getloadavg(), "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine()}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=2))
    print(json.dumps({k: res[k] for k in ("frames", "wall_s_per_frame", "cpu_s_per_frame", "meets_target")}))


if __name__ == "__main__":
    main()
