"""Are two runs' results the same bit for bit? Compares every array of two result.npz files.

    PYTHONPATH=src python benchmarks/bench_same_result.py BEFORE/result.npz AFTER/result.npz
        [--run-json] [--out benchmarks/results/same_result.json]

Equal means the same keys, and for each key the same dtype, the same shape and `np.array_equal`
values (NaN where the other has NaN counts as equal: a NaN is a value the run produced, and
`array_equal(equal_nan=True)` only accepts it in the same place). This is how a refactoring
(moving code, splitting a function) shows that it did not change what the method computes: the
floating-point operations must run in the same order, so even a 1-ulp change is a difference.

With ``--cache`` the arrays of every stage cache file beside them (``cache/<stage>.npz``) are
compared the same way: they hold what each stage returned (the joint optimisation's per-step loss
log among them), so a difference shows up at the stage that made it. Only the arrays are
compared, not ``meta.json``, which names the code's module paths and the cache keys.

With ``--run-json`` the two run.json files beside the results are compared too, leaving out the
keys that record the run rather than its result (timings, memory, paths, versions); those are
listed in the report as not compared. Exit status 0 when everything compared is equal, 1 if not.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

# run.json entries that describe how the run went (its machine, its folders, its clock), not what
# it computed: they differ between two runs of the same code.
RUN_KEYS_NOT_COMPARED = ("sequence", "versions", "stages", "total_seconds")
# ... and nested ones: the human fit writes its phases' seconds into its config (HumanFitConfig.timings)
RUN_PATHS_NOT_COMPARED = (("config", "human_fit", "timings"),)


def compare_arrays(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict:
    """Per-key verdicts of two name -> array mappings: equal, or why not."""
    report: dict[str, str] = {}
    for key in sorted(set(a) | set(b)):
        if key not in a or key not in b:
            report[key] = f"only in {'first' if key in a else 'second'}"
            continue
        x, y = a[key], b[key]
        if x.dtype != y.dtype:
            report[key] = f"dtype {x.dtype} != {y.dtype}"
        elif x.shape != y.shape:
            report[key] = f"shape {x.shape} != {y.shape}"
        elif not np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"):
            diff = np.abs(x.astype(np.float64) - y.astype(np.float64)) if x.dtype.kind in "biufc" else None
            report[key] = "values differ" + ("" if diff is None else f" (max |diff| {np.nanmax(diff):.3g})")
        else:
            report[key] = "equal"
    return report


def load_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def load_cache_arrays(folder: Path) -> dict[str, np.ndarray]:
    """``stage/array`` -> array for every ``.npy`` member of ``folder/cache/*.npz``."""
    import zipfile

    out = {}
    for path in sorted((folder / "cache").glob("*.npz")):
        with zipfile.ZipFile(path) as z:
            for name in z.namelist():
                if name.endswith(".npy"):
                    with z.open(name) as f:
                        out[f"{path.stem}/{name[:-4]}"] = np.lib.format.read_array(f, allow_pickle=False)
    return out


def _without_run_keys(info: dict) -> dict:
    out = {k: v for k, v in info.items() if k not in RUN_KEYS_NOT_COMPARED}
    for *parents, leaf in RUN_PATHS_NOT_COMPARED:
        node = out
        for key in parents:
            node = node.get(key, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict):
            node.pop(leaf, None)
    return out


def compare_run_json(a: Path, b: Path) -> list[str]:
    """Top-level run.json keys (outside RUN_KEYS_NOT_COMPARED) whose values differ."""
    x = _without_run_keys(json.loads(a.read_text()))
    y = _without_run_keys(json.loads(b.read_text()))
    return sorted(k for k in set(x) | set(y) if x.get(k) != y.get(k))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--run-json", action="store_true", help="also compare the run.json files beside them")
    ap.add_argument("--cache", action="store_true", help="also compare the stage caches beside them")
    ap.add_argument("--out", type=Path, help="write the report as JSON")
    args = ap.parse_args(argv)
    arrays = compare_arrays(load_npz(args.before), load_npz(args.after))
    report = {"before": str(args.before), "after": str(args.after), "arrays": arrays,
              "equal": all(v == "equal" for v in arrays.values())}
    if args.cache:
        cache = compare_arrays(load_cache_arrays(args.before.parent), load_cache_arrays(args.after.parent))
        report["cache"] = cache
        report["equal"] = report["equal"] and all(v == "equal" for v in cache.values())
        bad = {k: v for k, v in cache.items() if v != "equal"}
        print(f"cache: {len(cache)} arrays, {len(cache) - len(bad)} equal")
        for key, verdict in bad.items():
            print(f"  {key:<40} {verdict}")
    if args.run_json:
        differing = compare_run_json(args.before.with_name("run.json"), args.after.with_name("run.json"))
        report.update(run_json_differing=differing, run_json_not_compared=[
            *RUN_KEYS_NOT_COMPARED, *(".".join(p) for p in RUN_PATHS_NOT_COMPARED)])
        report["equal"] = report["equal"] and not differing
    for key, verdict in arrays.items():
        print(f"{key:<28} {verdict}")
    if args.run_json:
        print(f"run.json differing keys: {differing or 'none'} (not compared: "
              f"{', '.join(report['run_json_not_compared'])})")
    print("SAME bit for bit" if report["equal"] else "DIFFERENT")
    if args.out:
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    return 0 if report["equal"] else 1


if __name__ == "__main__":
    sys.exit(main())
