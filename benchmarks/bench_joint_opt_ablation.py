"""Before / after the contact-aware joint optimisation (issue 9, the paper's ablation row pair)
on cached pipeline runs.

For every ``RUNS/<sequence>/cache`` that holds the stages up to ``contacts`` (and whose sequence
folder ``DATA/<sequence>`` has ``gt/gt.npz``), the cached initialisation (the ``refine`` stage's
body parameters and object poses, the ``contacts`` stage's contacts) is optimised again with each
variant's `JointOptConfig` overrides, exactly as `run.stages.joint_opt` does, and evaluated
with `cari4d.eval.metrics.evaluate` against the ground truth. The cache is only read.

Besides the evaluator's metrics it reports the contacts the optimisation was given against the
ground-truth labels (``input_contact_f1``) and, per hand, whether the optimised hand is within
1.5 cm of the object (the ground-truth label's distance) where the ground truth says contact
(``geom_contact_f1``: contact made, not just predicted).

    PYTHONPATH=src python benchmarks/bench_joint_opt_ablation.py \\
        --runs OUT/runs --data OUT/data/synth-bench \\
        --variants before,fast300,full3000 --out benchmarks/results/joint_opt_ablation.json
    # term ablations at the fast preset's 300 steps:
    ... --variants before,fast300,no_mask,no_contact,no_j2d,no_pen,no_acc
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

# name -> JointOptConfig overrides (n_steps 0: the initialisation itself)
VARIANTS: dict[str, dict] = {
    "before": {"n_steps": 0},
    "fast300": {"n_steps": 300},
    "full3000": {"n_steps": 3000},
    "no_mask": {"n_steps": 300, "w_mask": 0.0},
    "no_contact": {"n_steps": 300, "w_contact": 0.0},
    "no_j2d": {"n_steps": 300, "w_j2d": 0.0},
    "no_pen": {"n_steps": 300, "w_pen": 0.0},
    "no_acc": {"n_steps": 300, "w_acc_body": 0.0, "w_acc_object": 0.0},
    "no_prior": {"n_steps": 300, "w_transl_prior": 0.0},
    # the paper's mask weight in our chamfer units (the default converts it, see JointOptConfig)
    "paper_mask": {"n_steps": 300, "w_mask": 0.002},
    "paper_mask3000": {"n_steps": 3000, "w_mask": 0.002},
    "no_gate": {"n_steps": 300, "contact_gate": None},
    "paper_j2d3000": {"n_steps": 3000, "w_j2d": 0.03},
    "paper_weights3000": {"n_steps": 3000, "w_j2d": 0.03, "w_mask": 0.002},
}
METRICS = ("cd_h", "cd_o", "cd_c", "acc_h", "acc_o", "contact_f1_both", "pen_mean", "pen_max", "pen_inside",
           "mpjpe", "trans_err", "rot_err")
NEEDED = ("human_observe", "human_fit", "depth", "object_masks", "object_shape", "scale", "object_track",
          "object_metric", "human_align", "refine", "contacts")
GT_CONTACT_DISTANCE = 0.015  # metres: the synthetic ground truth's contact label


def load_cache(cache: Path) -> dict | None:
    """Stage outputs of one cached run (read only), None if a needed stage is missing or stale."""
    from cari4d.core.errors import InputError
    from cari4d.run.cache import StageCache

    try:
        return {stage: StageCache(cache).read(stage) for stage in NEEDED}
    except InputError:
        return None


def f1(pred: np.ndarray, gt: np.ndarray) -> float:
    tp = float((pred & gt).sum())
    denom = float(pred.sum() + gt.sum())
    return 2.0 * tp / denom if denom else float("nan")


def run_variant(seq_dir: Path, outputs: dict, over: dict) -> dict:
    """Optimise one cached initialisation with ``over`` and evaluate it."""
    import torch

    from cari4d.run.recipes import load_config
    from cari4d.eval.metrics import evaluate
    from cari4d.io.results import load_result
    from cari4d.io.sequence import open_sequence
    from cari4d.run import outputs as run_outputs
    from cari4d.run import stages
    from cari4d.joint.contacts import hand_object_distance
    from cari4d.run.runner import RunContext

    cfg = load_config(fast=True)
    cfg = replace(cfg, joint_opt=replace(cfg.joint_opt, **over))
    ctx = RunContext(open_sequence(seq_dir), cfg, Path("/nonexistent"), lambda d, t: None, dict(outputs))
    threads = torch.get_num_threads()
    t0, c0 = time.perf_counter(), time.process_time()
    ctx.outputs["joint_opt"] = stages.joint_opt(ctx)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    torch.set_num_threads(threads)
    track = stages.assemble_result(ctx)
    ev = run_outputs.evaluate_if_gt(ctx, track)
    metrics, cam = ev["summary"], ev.get("camera_frame") or {}
    # One similarity over all frames' bodies: the paper's first-frame alignment rests on one frame's
    # body, whose change by the optimisation moves every frame (docs/joint_optimization.md).
    seq_cfg = replace(ctx.cfg.eval, alignment="window", window=len(ctx.reader), penetration=False)
    gt = load_result(ctx.reader.ground_truth_path())
    seq_al = evaluate(track, gt, seq_cfg).means
    gt_c = np.asarray(gt.contacts) > 0.5
    made = hand_object_distance(track.human, track.object, ctx.body) < GT_CONTACT_DISTANCE
    given = np.asarray(ctx.outputs["contacts"]) > 0.5
    jo = ctx.outputs["joint_opt"]
    log = jo.loss_log or {}
    return {
        "metrics": {k: float(metrics[k]) for k in METRICS if k in metrics},
        "metrics_camera_frame": {k: float(cam[k]) for k in METRICS if k in cam},
        "metrics_sequence_aligned": {k: float(seq_al[k]) for k in METRICS if k in seq_al},
        "input_contact_f1": f1(given, gt_c), "geom_contact_f1": f1(made, gt_c),
        "gt_contact_frames": int(gt_c.any(-1).sum()), "frames": int(len(gt_c)),
        "steps_run": int(jo.steps_run), "seconds_wall": wall, "seconds_cpu": cpu,
        "first_loss": {k: v[0] for k, v in log.items() if k not in ("step", "lr")} if log else {},
        "final_loss": {k: float(np.mean(v[-20:])) for k, v in log.items() if k not in ("step", "lr")} if log else {},
    }


def relative(rows: dict, base: str, metric: str) -> dict:
    """Per variant: mean over sequences of the metric and of its relative change against ``base``."""
    out = {}
    for name in next(iter(rows.values())):
        vals = [r[name]["metrics"].get(metric, np.nan) for r in rows.values()]
        ref = [r[base]["metrics"].get(metric, np.nan) for r in rows.values()]
        rel = [(v - b) / b for v, b in zip(vals, ref) if b]
        out[name] = {"mean": float(np.nanmean(vals)), "mean_rel_change": float(np.nanmean(rel)) if rel else None}
    return out


def table(rows: dict, variants: list[str]) -> str:
    """A markdown table: one row per (sequence, variant) and the means over sequences."""
    cols = ["cd_h", "cd_o", "cd_c", "acc_h", "acc_o", "contact_f1_both", "pen_mean", "pen_max", "pen_inside"]
    extra = [("metrics_camera_frame", "cd_c"), ("metrics_sequence_aligned", "cd_c")]
    head = ("| sequence | variant | " + " | ".join(cols)
            + " | made-contact F1 | CD-c camera frame | CD-c sequence-aligned |")
    lines = [head, "|" + "---|" * (len(cols) + 5)]

    def cells(r):
        return ([r["metrics"].get(c, np.nan) for c in cols] + [r["geom_contact_f1"]]
                + [r.get(group, {}).get(c, np.nan) for group, c in extra])

    for seq, r in rows.items():
        for v in variants:
            lines.append(f"| {seq} | {v} | " + " | ".join(f"{x:.2f}" for x in cells(r[v])) + " |")
    for v in variants:
        mean = np.nanmean([cells(r[v]) for r in rows.values()], axis=0)
        lines.append(f"| **mean** | {v} | " + " | ".join(f"{x:.2f}" for x in mean) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="out/bench/runs", help="folder of <sequence>/cache (cari4d benchmark ... --out out/bench)")
    ap.add_argument("--data", default="out/bench/data/synth-bench", help="folder of the sequences (with gt/)")
    ap.add_argument("--variants", default="before,fast300,full3000",
                    help=f"comma-separated, of: {', '.join(VARIANTS)}")
    ap.add_argument("--set", action="append", default=[], metavar="NAME:KEY=VALUE[,KEY=VALUE]",
                    help="an extra variant, e.g. 'w50:n_steps=300,w_contact=50'")
    ap.add_argument("--sequences", default=None, help="comma-separated subset of sequence names")
    ap.add_argument("--out", default="benchmarks/results/joint_opt_ablation.json")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    variants = dict(VARIANTS)
    names = [v for v in args.variants.split(",") if v]
    for spec in args.set:
        name, kv = spec.split(":", 1)
        variants[name] = {k: json.loads(v) for k, v in (p.split("=", 1) for p in kv.split(","))}
        names.append(name)
    unknown = [v for v in names if v not in variants]
    if unknown:
        raise SystemExit(f"unknown variant(s) {', '.join(unknown)}; known: {', '.join(variants)}")
    runs = sorted(p.parent for p in Path(args.runs).glob("*/cache"))
    if args.sequences:
        keep = set(args.sequences.split(","))
        runs = [r for r in runs if r.name in keep]
    rows: dict[str, dict] = {}
    for run in runs:
        seq_dir = Path(args.data) / run.name
        outputs = load_cache(run / "cache")
        if outputs is None or not (seq_dir / "gt" / "gt.npz").is_file():
            print(f"skip {run.name}: cache incomplete or no ground truth", flush=True)
            continue
        rows[run.name] = {}
        for v in names:
            r = run_variant(seq_dir, outputs, variants[v])
            rows[run.name][v] = r
            m = r["metrics"]
            print(f"{run.name:24s} {v:12s} " + " ".join(f"{k}={m[k]:.3f}" for k in METRICS if k in m)
                  + f" made_f1={r['geom_contact_f1']:.3f} cpu={r['seconds_cpu']:.0f}s", flush=True)
    if not rows:
        raise SystemExit(f"no complete cached run under {args.runs}")
    base = names[0]
    summary = {m: relative(rows, base, m) for m in METRICS}
    out = {"runs": str(args.runs), "variants": {v: variants[v] for v in names}, "baseline": base,
           "machine": platform.processor() or platform.machine(), "torch_threads": 1,
           "sequences": rows, "summary": summary, "table_md": table(rows, names)}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(out["table_md"])


if __name__ == "__main__":
    main()
