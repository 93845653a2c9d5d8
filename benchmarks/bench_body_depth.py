"""CPU cost of the ``body`` depth source per frame, from a finished run's stage cache.

The body fit itself runs for every depth source (it is the human stage); what the ``body`` source
adds is skinning the fitted track once, the hand centres (the depth stage), and rendering the
body's depth inside the person mask for every frame that CoCoNet reads. CPU seconds
(``time.process_time``), so the figure holds on a loaded machine too.

    python benchmarks/bench_body_depth.py OUT/runs/SEQ_body [--out benchmarks/results/body_depth.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
from datetime import date
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path, help="a `cari4d run` output folder run with --depth body")
    ap.add_argument("--out", type=Path, default=Path("out/bench_body_depth.json"))
    args = ap.parse_args()

    import numpy as np

    from cari4d.body import load_body_model
    from cari4d.core.threads import torch_threads
    from cari4d.core.types import Camera
    from cari4d.human.body_depth import BodyDepth, hand_centres
    from cari4d.human.fit import make_track
    from cari4d.run.cache import StageCache

    info = json.loads((args.run / "run.json").read_text())
    camera = Camera(**info["camera"])
    cache = StageCache(args.run / "cache")
    fit, obs = cache.read("human_fit"), cache.read("human_observe")
    body = load_body_model(info["config"]["body_model"])
    with torch_threads(1):
        t0 = time.process_time()
        track = make_track(body.params_from_numpy(fit.params), body, detected=fit.detected)
        hand_centres(track, body)
        t1 = time.process_time()
        source = BodyDepth(track, camera, obs.person_mask)
        maps = [source.depth(t) for t in range(track.num_frames)]
        t2 = time.process_time()
    T = track.num_frames
    valid = float(np.mean([np.count_nonzero(m) for m in maps]))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    res = {"benchmark": "body_depth", "commit": commit, "date": str(date.today()), "machine": platform.machine(),
           "run": args.run.name, "frames": T, "image": [camera.width, camera.height],
           "skin_and_hands_cpu_s_per_frame": (t1 - t0) / T, "render_cpu_s_per_frame": (t2 - t1) / T,
           "total_cpu_s_per_frame": (t2 - t0) / T, "mean_valid_pixels": valid, "target_s_per_frame": 0.1}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
