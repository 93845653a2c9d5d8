"""Tables of a benchmark: one row per sequence plus the mean, as JSON and Markdown."""

from __future__ import annotations

import math

from cari4d.eval.metrics import UNITS
from cari4d.eval.report import DISPLAY

# Columns shown in the Markdown table by default: the paper's metrics, then the diagnostics.
TABLE_COLUMNS = ("cd_h", "cd_o", "cd_c", "acc_h", "acc_o", "contact_acc_both", "contact_f1_both",
                 "mpjpe", "rot_err", "trans_err", "pen_max")


def flatten_row(row: dict) -> dict:
    """One benchmark row as ``{"sequence": name, column: number, ...}``.

    Accepts flat rows or rows that nest the output of `evaluate_files` under ``"metrics"`` (its
    ``means`` are used), stage runtimes under ``"timings"`` (seconds -> ``time_<stage>``) and any
    other numbers at the top level (e.g. ``peak_memory_mb``).
    """
    out: dict = {"sequence": str(row.get("sequence", row.get("name", "?")))}
    metrics = row.get("metrics", {})
    out.update(metrics.get("means", metrics))
    if "means" in row:
        out.update(row["means"])
    for stage, seconds in (row.get("timings") or {}).items():
        out[f"time_{stage}"] = seconds
    for k, v in row.items():
        if k not in ("sequence", "name", "metrics", "means", "timings") and isinstance(v, (int, float, type(None))):
            out[k] = v
    return out


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _mean(values) -> float | None:
    nums = [float(v) for v in values if _is_num(v)]
    return sum(nums) / len(nums) if nums else None


def _unit(col: str) -> str:
    if col.startswith("time_"):
        return "s"
    if col.endswith("_mb"):
        return "MB"
    return UNITS.get(col, "")


def _cell(v) -> str:
    if not _is_num(v):
        return "n/a" if not isinstance(v, str) else v
    return f"{v:.2f}" if abs(v) < 1000 else f"{v:.0f}"


def aggregate(rows: list[dict], columns: list[str] | None = None) -> tuple[dict, str]:
    """Per-sequence rows -> (JSON dict, Markdown table) with a mean row.

    Means skip values that are missing, None or NaN (e.g. Acc on 1 fps key frames), and report
    how many sequences entered each mean. ``columns`` picks the Markdown columns (default: the
    paper's metrics present in the rows, then runtimes and memory); the JSON keeps everything.
    """
    flat = [flatten_row(r) for r in rows]
    all_cols: list[str] = []
    for r in flat:
        all_cols += [k for k in r if k != "sequence" and k not in all_cols]
    mean = {c: _mean(r.get(c) for r in flat) for c in all_cols}
    counts = {c: sum(_is_num(r.get(c)) for r in flat) for c in all_cols}
    if columns is None:
        extra = [c for c in all_cols if c.startswith("time_") or c.endswith("_mb")]
        columns = [c for c in TABLE_COLUMNS if c in all_cols] + extra
    json_dict = {
        "num_sequences": len(flat),
        "columns": all_cols,
        "units": {c: _unit(c) for c in all_cols},
        "sequences": [{k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in r.items()}
                      for r in flat],
        "mean": mean,
        "mean_count": counts,
    }
    head = ["sequence"] + [f"{DISPLAY.get(c, c)} [{_unit(c)}]" if _unit(c) else DISPLAY.get(c, c) for c in columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in flat:
        lines.append("| " + " | ".join([r["sequence"]] + [_cell(r.get(c)) for c in columns]) + " |")
    lines.append("| " + " | ".join([f"**mean** ({len(flat)})"] + [f"**{_cell(mean.get(c))}**" for c in columns]) + " |")
    return json_dict, "\n".join(lines) + "\n"
