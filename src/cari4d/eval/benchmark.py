"""Tables of a benchmark: one row per sequence, the frame-pooled figures (the reference pools all
frames of all sequences) and the mean of the sequences, as JSON and Markdown."""

from __future__ import annotations

import math

from cari4d.eval.measures import contact_metrics_from_counts
from cari4d.eval.metrics import UNITS
from cari4d.eval.report import DISPLAY

# Columns shown in the Markdown table by default: the paper's metrics, then the diagnostics.
TABLE_COLUMNS = ("cd_h", "cd_o", "cd_c", "camera_cd_c", "acc_h", "acc_o", "contact_acc_both", "contact_f1_both",
                 "contact_acc_geom", "mpjpe", "rot_err", "rot_err_rel", "trans_err", "pen_max")


def flatten_row(row: dict) -> dict:
    """One benchmark row as ``{"sequence": name, column: number, ...}``.

    Accepts flat rows or rows that nest the output of `evaluate_files` under ``"metrics"`` (its
    ``means``; its ``camera_frame`` means become ``camera_<metric>``), stage runtimes under
    ``"timings"`` (seconds -> ``time_<stage>``) and any other numbers at the top level (e.g.
    ``peak_memory_mb``).
    """
    out: dict = {"sequence": str(row.get("sequence", row.get("name", "?")))}
    metrics = row.get("metrics") or {}
    out.update(metrics.get("means", {} if "counts" in metrics else metrics))
    out.update({f"camera_{k}": v for k, v in (metrics.get("camera_frame") or {}).items()})
    if "means" in row:
        out.update(row["means"])
    for stage, seconds in (row.get("timings") or {}).items():
        out[f"time_{stage}"] = seconds
    for k, v in row.items():
        if k not in ("sequence", "name", "metrics", "means", "timings") and isinstance(v, (int, float, type(None))):
            out[k] = v
    return out


def _frame_counts(row: dict) -> dict[str, int]:
    """Frames behind each of a row's means (aligned and ``camera_`` columns); empty if unknown."""
    counts = dict((row.get("metrics") or {}).get("counts") or {})
    counts.update({f"camera_{k}": v for k, v in list(counts.items())})
    return counts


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


def pooled(rows: list[dict]) -> tuple[dict, dict]:
    """Frame-pooled means over the rows that carry frame counts (`evaluate`'s ``counts``) and the
    pooled contact scores from the summed confusion matrices: ``(values, frames per column)``.
    Columns without counts (runtimes, memory) are absent."""
    sums: dict[str, float] = {}
    frames: dict[str, int] = {}
    confusion: dict[str, list[int]] = {}
    for row in rows:
        flat, counts = flatten_row(row), _frame_counts(row)
        for col, n in counts.items():
            if n and _is_num(flat.get(col)):
                sums[col] = sums.get(col, 0.0) + float(flat[col]) * n
                frames[col] = frames.get(col, 0) + int(n)
        for side, c in ((row.get("metrics") or {}).get("contact_counts") or {}).items():
            confusion[side] = [a + b for a, b in zip(confusion.get(side, [0, 0, 0, 0]), c)]
    values = {col: sums[col] / frames[col] for col in sums}
    if confusion:
        values.update(contact_metrics_from_counts(confusion))
        n = sum(confusion.get("both", [0]))
        frames.update({k: n // 2 for k in contact_metrics_from_counts(confusion)})
    return values, frames


def aggregate(rows: list[dict], columns: list[str] | None = None) -> tuple[dict, str]:
    """Per-sequence rows -> (JSON dict, Markdown table) with the frame-pooled row and the mean of
    the sequences.

    Pooled figures weight each sequence by its frames (the reference's aggregation) and exist for
    rows that carry `evaluate`'s frame counts; sequence means skip values that are missing, None or
    NaN (e.g. Acc on 1 fps key frames) and report how many sequences entered each mean.
    ``columns`` picks the Markdown columns (default: the paper's metrics present in the rows, then
    runtimes and memory); the JSON keeps everything.
    """
    flat = [flatten_row(r) for r in rows]
    all_cols: list[str] = []
    for r in flat:
        all_cols += [k for k in r if k != "sequence" and k not in all_cols]
    mean = {c: _mean(r.get(c) for r in flat) for c in all_cols}
    counts = {c: sum(_is_num(r.get(c)) for r in flat) for c in all_cols}
    pool, pool_frames = pooled(rows)
    if columns is None:
        extra = [c for c in all_cols if c.startswith("time_") or c.endswith("_mb")]
        columns = [c for c in TABLE_COLUMNS if c in all_cols] + extra
    json_dict = {
        "num_sequences": len(flat),
        "columns": all_cols,
        "units": {c: _unit(c) for c in all_cols},
        "sequences": [{k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in r.items()}
                      for r in flat],
        "pooled": pool,
        "pooled_frames": pool_frames,
        "mean": mean,
        "mean_count": counts,
    }
    head = ["sequence"] + [f"{DISPLAY.get(c, c)} [{_unit(c)}]" if _unit(c) else DISPLAY.get(c, c) for c in columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in flat:
        lines.append("| " + " | ".join([r["sequence"]] + [_cell(r.get(c)) for c in columns]) + " |")
    if pool:
        n = max(pool_frames.values())
        lines.append("| " + " | ".join([f"**all frames** ({n})"]
                                       + [f"**{_cell(pool.get(c))}**" if c in pool else "" for c in columns]) + " |")
    lines.append("| " + " | ".join([f"mean of {len(flat)} sequences"] + [_cell(mean.get(c)) for c in columns]) + " |")
    return json_dict, "\n".join(lines) + "\n"
