"""benchmarks/bench_same_result.py: equal means same keys, dtypes, shapes and values, to the bit."""

import json

import numpy as np

from benchmark_module import load_benchmark

bench = load_benchmark("bench_same_result")


def test_one_ulp_a_dtype_a_shape_or_a_missing_key_is_a_difference():
    a = {"x": np.array([1.0, np.nan], np.float32), "n": np.arange(3), "s": np.array("anny"),
         "y": np.zeros(2), "z": np.zeros(2, np.float32), "w": np.zeros((2, 1)), "only": np.zeros(1)}
    b = {"x": a["x"].copy(), "n": np.arange(3), "s": np.array("anny"),
         "y": np.array([0.0, np.nextafter(0.0, 1.0)]), "z": np.zeros(2), "w": np.zeros(2)}
    report = bench.compare_arrays(a, b)
    assert report["x"] == report["n"] == report["s"] == "equal"  # NaN in the same place is equal
    assert report["y"].startswith("values differ (max |diff| 4.94e-324")
    assert report["z"] == "dtype float32 != float64"
    assert report["w"] == "shape (2, 1) != (2,)"
    assert report["only"] == "only in first"


def test_main_compares_results_caches_and_run_json(tmp_path, capsys):
    for name, value in (("before", 1.0), ("after", 1.0), ("other", 2.0)):
        run = tmp_path / name
        (run / "cache").mkdir(parents=True)
        np.savez(run / "result.npz", pose=np.eye(4) * value)
        np.savez(run / "cache" / "scale.npz", a0=np.full(3, value))
        info = {"config": {"human_fit": {"steps": 20, "timings": {"total": value}}}, "metrics": {"cd": 1.0},
                "total_seconds": value}
        (run / "run.json").write_text(json.dumps(info))
    args = ["--cache", "--run-json"]
    assert bench.main([str(tmp_path / "before" / "result.npz"), str(tmp_path / "after" / "result.npz"), *args]) == 0
    assert "SAME bit for bit" in capsys.readouterr().out
    out = tmp_path / "report.json"
    code = bench.main([str(tmp_path / "before" / "result.npz"), str(tmp_path / "other" / "result.npz"), *args,
                       "--out", str(out)])
    report = json.loads(out.read_text())
    assert code == 1 and not report["equal"]
    assert report["arrays"]["pose"].startswith("values differ") and report["cache"]["scale/a0"] != "equal"
    assert report["run_json_differing"] == []  # timings and the human fit's phase seconds are not results
