"""CD-c of the same results under the evaluation protocol before 2026-12-17 and under today's.

    PYTHONPATH=src python benchmarks/bench_protocol_change.py PRED.npz:GT.npz [...] \
        [--out benchmarks/results/protocol_change.json]

The previous protocol is the evaluator of commit 507117f (`git show` into a temporary module):
10 000 samples split by area for CD-c, prediction and ground truth sampled with the same draw,
Umeyama similarity. Today's protocol is reported twice, with the Umeyama fit and with the
reference's fit (the default), so the change splits into its sampling/CD-c part and its
alignment part. Penetration is off (it does not enter CD-c).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
PREVIOUS = "507117f"


def _previous_metrics():
    root = Path(__file__).resolve().parents[1]
    src = subprocess.run(["git", "show", f"{PREVIOUS}:src/cari4d/eval/metrics.py"], cwd=root, check=True,
                         capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "previous_metrics.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("previous_metrics", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while it executes
    spec.loader.exec_module(module)
    return module


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pairs", nargs="+", help="PRED.npz:GT.npz")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/protocol_change.json"))
    a = ap.parse_args()

    from cari4d.eval import metrics as now
    from cari4d.io.results import load_result

    before = _previous_metrics()
    rows = {}
    for pair in a.pairs:
        pred_path, gt_path = pair.split(":")
        pred, gt = load_result(pred_path), load_result(gt_path)
        cfg = now.EvalConfig(penetration=False, camera_frame=False)
        seq = Path(gt_path).parents[1]
        name = seq.parent.name if seq.name == "sequence" else seq.name  # `cari4d demo` puts it in OUT/sequence
        rows[name] = {
            "previous": before.evaluate(pred, gt, before.EvalConfig(penetration=False)).means["cd_c"],
            "now_umeyama": now.evaluate(pred, gt, now.EvalConfig(penetration=False, camera_frame=False,
                                                                 procrustes="umeyama")).means["cd_c"],
            "now_reference": now.evaluate(pred, gt, cfg).means["cd_c"],
        }
        print(name, {k: round(v, 2) for k, v in rows[name].items()})
    a.out.write_text(json.dumps({"benchmark": "protocol_change", "date": time.strftime("%Y-%m-%d %H:%M"),
                                 "previous_commit": PREVIOUS, "metric": "cd_c (cm), first-frame aligned",
                                 "sequences": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
