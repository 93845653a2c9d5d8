"""Real footage recorded by others (tests/data/real): a hand moving a cup, a hand lifting a box.

End to end as a user runs it, `cari4d run VIDEO --object-box ...`, with no depth, no camera file,
no mesh and no masks: the projected reconstruction's box against the colour-threshold reference
(benchmarks/bench_real_objects.py, checked by eye in docs/object_from_video.md).
"""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("bench_real_objects", ROOT / "benchmarks" / "bench_real_objects.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

TINY = {"human_fit": {"steps": 20, "init_iters": 30}, "joint_opt": {"n_steps": 10}, "refine": {"enabled": False}}


@pytest.mark.parametrize("clip", ["cup", "box"])
def test_a_real_hand_held_object_is_reconstructed_where_it_is(clip, tmp_path):
    from typer.testing import CliRunner

    from cari4d.cli import app
    from cari4d.io.sequence import open_sequence

    video = ROOT / "tests" / "data" / "real" / f"{clip}.mp4"
    with pytest.warns(UserWarning, match="no camera intrinsics"):
        box = bench.bbox(bench.reference_mask(clip, open_sequence(video).rgb(0)))
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["run", str(video), "--out", str(out), "--config", str(cfg), "--no-outputs",
                                   "--object-box", ",".join(map(str, box))])
    assert res.exit_code == 0, res.output
    scores = bench.score(video, out, clip)
    # the projected reconstruction's box on the object in every frame (measured: 0.92 cup, 0.97 box)
    assert scores["box_iou_min"] >= 0.5 and scores["box_iou_mean"] >= 0.8
    r = np.load(out / "result.npz")
    extent = np.sort(np.ptp(r["object_vertices"], 0))
    assert 0.05 < extent[-1] < 0.6  # a hand-held object's metric size, from the hand alone
    if clip == "box":  # only an arm in view: the result says that no frame has a body
        assert not r["human_detected"].any()
