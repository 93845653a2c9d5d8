"""`cari4d eval`: evaluate a result file against a ground-truth file, print a table, write JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path

from cari4d.core.errors import InputError
from cari4d.eval.metrics import UNITS, EvalConfig, evaluate

# Display order and names of the metrics in tables (paper names first).
DISPLAY: dict[str, str] = {
    "cd_h": "CD-h", "cd_o": "CD-o", "cd_c": "CD-c",
    "acc_h": "Acc-h", "acc_o": "Acc-o",
    "mpjpe": "MPJPE (root-relative)", "mpjpe_abs": "MPJPE (absolute)",
    "rot_err": "Obj rot err", "rot_err_rel": "Obj rot err since frame 0", "trans_err": "Obj trans err",
    "contact_acc_geom": "Contact acc (hand joint <= 1.5 cm)",
    "pen_max": "Penetration max", "pen_mean": "Penetration mean", "pen_inside": "Object inside body",
}
for _side in ("left", "right", "both"):
    for _m, _n in (("acc", "acc"), ("precision", "precision"), ("recall", "recall"), ("f1", "F1")):
        DISPLAY[f"contact_{_m}_{_side}"] = f"Contact {_n} ({_side})"
DISPLAY.update({f"camera_{k}": f"{v} camera" for k, v in list(DISPLAY.items())})


def evaluate_files(pred_path: str | Path, gt_path: str | Path, per_frame: bool = False,
                   cfg: EvalConfig | None = None) -> dict:
    """Metrics of the result file `pred_path` against the ground truth `gt_path` as a JSON-ready dict.

    Keys: ``means`` (metric -> value, NaN where undefined), ``units``, ``info`` (alignment used,
    shared joints, ...), ``num_frames``, ``pred``, ``gt``, ``config``; with ``per_frame`` also
    ``frames`` and ``per_frame`` (metric -> list, None where undefined).
    """
    from dataclasses import asdict

    from cari4d.io.results import load_result

    pred, gt = load_result(pred_path), load_result(gt_path)
    cfg = cfg or EvalConfig()
    try:
        result = evaluate(pred, gt, cfg)
    except ValueError as exc:
        raise InputError(f"cannot evaluate {pred_path} against {gt_path}: {exc}.") from None
    out = result.to_dict(per_frame=per_frame)
    out.update(pred=str(pred_path), gt=str(gt_path), config=asdict(cfg))
    return out


def _fmt(value) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return f"{value:.3f}" if abs(value) < 100 else f"{value:.1f}"


def metrics_table(metrics: dict, title: str | None = None):
    """A rich Table of ``metrics["means"]`` (the dict of `evaluate_files`) beside the camera-frame
    values of the metrics that depend on the alignment, with units."""
    from rich.table import Table

    means, camera = metrics["means"], metrics.get("camera_frame") or {}
    table = Table(title=title)
    table.add_column("metric")
    table.add_column(f"aligned ({metrics.get('info', {}).get('alignment', '?')})" if camera else "value",
                     justify="right")
    if camera:
        table.add_column("camera frame", justify="right")
    table.add_column("unit")
    keys = [k for k in DISPLAY if k in means] + sorted(k for k in means if k not in DISPLAY)
    for k in keys:
        cells = [DISPLAY.get(k, k), _fmt(means[k])] + ([_fmt(camera[k]) if k in camera else ""] if camera else [])
        table.add_row(*cells, UNITS.get(k, ""))
    return table


def alignment_footer(metrics: dict) -> str:
    """One sentence on the frames and the alignment that ran."""
    info = metrics.get("info", {})
    scale = info.get("scale")
    how = info.get("alignment", "?")
    if how != "none":
        how += f" ({info.get('procrustes', '?')} Procrustes on {info.get('aligned_on', '-')}"
        how += f", scale {scale:.3f})" if isinstance(scale, float) else ")"
    return (f"{metrics.get('num_frames', '?')} common frames; alignment {how}; chamfer on "
            f"{info.get('chamfer_frames', '?')} frames with {info.get('samples', '?')} samples per human and "
            f"per object mesh; object frame {info.get('object_frame', '?')}. Accelerations per frame^2 at the "
            "sequence's frame rate.")


def print_report(metrics: dict, console=None) -> None:
    """Print the table and a line on how the prediction was aligned."""
    from rich.console import Console

    console = console or Console()
    title = f"{Path(metrics.get('pred', 'prediction')).name} vs {Path(metrics.get('gt', 'ground truth')).name}"
    console.print(metrics_table(metrics, title=title))
    console.print(alignment_footer(metrics))


def _json_safe(x):
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if hasattr(x, "tolist"):
        return _json_safe(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(metrics: dict, path: str | Path) -> Path:
    """Write `metrics` as JSON (NaN and inf become null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_json_safe(metrics), indent=2) + "\n")
    return path


def run_eval_cli(pred: Path, gt: Path, out: Path | None = None, per_frame: bool = False,
                 cfg: EvalConfig | None = None) -> dict:
    """`cari4d eval PRED GT`: print the table and write the JSON (default: metrics.json beside PRED)."""
    from rich.console import Console

    metrics = evaluate_files(pred, gt, per_frame=per_frame, cfg=cfg)
    console = Console()
    print_report(metrics, console)
    path = write_json(metrics, out if out is not None else Path(pred).with_name("metrics.json"))
    console.print(f"metrics written to {path}")
    return metrics
