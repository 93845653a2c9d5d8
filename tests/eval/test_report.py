"""`evaluate_files`, the table printer, the JSON writer and the benchmark aggregate."""

import json

import numpy as np
import pytest

from cari4d.core.errors import InputError
from cari4d.eval.benchmark import aggregate
from cari4d.eval.metrics import EvalConfig
from cari4d.eval.report import evaluate_files, run_eval_cli
from cari4d.io.results import save_result

from .test_metrics import make_track

FAST = EvalConfig(n_samples=1000, penetration=False)


@pytest.fixture()
def files(tmp_path):
    gt = make_track(T=5)
    pose = gt.object.pose.copy()
    pose[:, 2, 3] += 0.03  # object 3 cm off along the plane normal: CD-o = 6 cm
    pred = make_track(T=5, pose=pose, contacts=np.array([[1, 0]] * 5, float))
    return save_result(tmp_path / "out" / "result.npz", pred), save_result(tmp_path / "gt.npz", gt)


def test_evaluate_files_reports_known_values(files):
    pred, gt = files
    d = evaluate_files(pred, gt, cfg=FAST)
    assert d["means"]["trans_err"] == pytest.approx(3.0, abs=1e-6)
    assert 6.0 < d["means"]["cd_o"] < 7.0  # the offset each way plus the sampling floor
    assert d["camera_frame"]["trans_err"] == pytest.approx(3.0, abs=1e-6)
    assert d["means"]["contact_acc_left"] == 0.0  # predicted contact, none in the ground truth
    assert d["means"]["contact_acc_right"] == 1.0
    assert d["units"]["cd_o"] == "cm"
    assert "per_frame" not in d
    d = evaluate_files(pred, gt, per_frame=True, cfg=FAST)
    assert d["per_frame"]["trans_err"] == pytest.approx([3.0] * 5, abs=1e-6)
    assert d["per_frame"]["acc_o"] == pytest.approx([0.0] * 5, abs=1e-9)


def test_cli_prints_table_and_writes_json_beside_the_result(files, capsys):
    pred, gt = files
    run_eval_cli(pred, gt, cfg=FAST)
    text = capsys.readouterr().out
    assert "CD-o" in text and "3.000" in text and "cm/frame^2" in text
    assert "camera frame" in text and "reference Procrustes on vertices" in text
    data = json.loads(pred.with_name("metrics.json").read_text())
    assert data["means"]["trans_err"] == pytest.approx(3.0, abs=1e-6)
    assert data["means"]["acc_o"] == pytest.approx(0.0, abs=1e-9)


def test_missing_or_disjoint_files_are_input_errors(files, tmp_path):
    pred, gt = files
    with pytest.raises(InputError, match="does not exist"):
        evaluate_files(tmp_path / "nope.npz", gt)
    other = save_result(tmp_path / "late.npz", make_track(T=3, frames=[100, 101, 102]))
    with pytest.raises(InputError, match="share no frame"):
        evaluate_files(pred, other, cfg=FAST)


def test_aggregate_means_skip_missing_values():
    rows = [
        {"sequence": "a", "metrics": {"means": {"cd_h": 2.0, "cd_o": 4.0, "acc_h": float("nan")}},
         "timings": {"init": 10.0}, "peak_memory_mb": 100.0},
        {"sequence": "b", "means": {"cd_h": 4.0, "cd_o": 8.0, "acc_h": 1.0}, "timings": {"init": 20.0},
         "peak_memory_mb": 300.0},
    ]
    js, md = aggregate(rows)
    assert js["mean"]["cd_h"] == pytest.approx(3.0)
    assert js["mean"]["acc_h"] == pytest.approx(1.0)
    assert js["mean_count"]["acc_h"] == 1
    assert js["mean"]["time_init"] == pytest.approx(15.0)
    assert js["sequences"][0]["acc_h"] is None
    assert js["units"]["time_init"] == "s" and js["units"]["cd_o"] == "cm"
    lines = md.strip().splitlines()
    assert lines[0].startswith("| sequence | CD-h [cm] | CD-o [cm] | Acc-h [cm/frame^2]")
    assert "| a | 2.00 | 4.00 | n/a |" in md
    assert lines[-1].startswith("| mean of 2 sequences | 3.00 | 6.00 | 1.00 |")
    assert js["pooled"] == {}  # these rows carry no frame counts
    assert json.dumps(js)  # JSON-serialisable


def test_aggregate_pools_frames_and_contact_counts():
    # a: 10 frames at CD-c 2, b: 30 frames at CD-c 6 -> pooled 5, sequence mean 4.
    rows = [
        {"sequence": "a", "metrics": {"means": {"cd_c": 2.0, "contact_f1_both": 1.0},
                                      "camera_frame": {"cd_c": 1.0}, "counts": {"cd_c": 10},
                                      "contact_counts": {"both": [2, 0, 0, 18]}}},
        {"sequence": "b", "metrics": {"means": {"cd_c": 6.0, "contact_f1_both": 0.0},
                                      "camera_frame": {"cd_c": 3.0}, "counts": {"cd_c": 30},
                                      "contact_counts": {"both": [0, 0, 6, 54]}}},
    ]
    js, md = aggregate(rows)
    assert js["pooled"]["cd_c"] == pytest.approx(5.0)
    assert js["pooled"]["camera_cd_c"] == pytest.approx(2.5)
    assert js["mean"]["cd_c"] == pytest.approx(4.0)
    assert js["pooled_frames"]["cd_c"] == 40
    # Pooled confusion: tp 2, fn 6 -> recall 0.25, precision 1, F1 0.4; accuracy 74 / 80.
    assert js["pooled"]["contact_f1_both"] == pytest.approx(0.4)
    assert js["pooled"]["contact_acc_both"] == pytest.approx(74 / 80)
    assert "| **all frames** (40) | **5.00** | **2.50** |" in md
