"""The plotted sections of report.html: per-stage timings, the scale search, the hypothesis
selection, the optimisation losses and the contact timeline. Each function returns a section's
HTML body; a section without its data says "not available (why)" once."""

from __future__ import annotations

import html
import math

import numpy as np

from cari4d.core.types import HOITrack
from cari4d.viz.report_html import figure, na, plot, table

# Entries of the joint optimisation's loss log that are not loss terms: the loop's step number and
# its learning rate (JointOptResult.loss_log); "total" is the sum of the weighted terms.
LOG_BOOKKEEPING = ("step", "lr")
TOTAL = "total"
GRID_COLUMNS = 4


# -- per-stage timings -----------------------------------------------------------------------------

def stage_rows(stages: dict) -> list[dict]:
    """run.json's stage records as rows; a record with nothing to show (not cached, no time) is left
    out (the ``outputs`` record is still empty while the report is being written)."""
    rows = []
    for name, rec in stages.items():
        if isinstance(rec, (int, float)) and not isinstance(rec, bool):
            rec = {"seconds": float(rec)}
        if not isinstance(rec, dict):
            continue
        row = {"stage": name, "seconds": rec.get("seconds"), "peak": rec.get("peak_rss_mb"),
               "cached": bool(rec.get("cached", False)), "computed": rec.get("computed_seconds")}
        if row["seconds"] is not None or row["cached"]:
            rows.append(row)
    return rows


def timings_section(run_info: dict) -> str:
    rows = stage_rows(run_info.get("stages") or {})
    if not any(r["seconds"] is not None for r in rows):
        return na("run.json has no per-stage times")
    fig = figure(7.5, 0.3 * len(rows) + 0.9)
    ax = fig.add_subplot()
    y = np.arange(len(rows))
    secs = [r["seconds"] or 0.0 for r in rows]
    ax.barh(y, secs, color=["#b9c2cf" if r["cached"] else "#3b6fb6" for r in rows])
    ax.set_yticks(y, [r["stage"] for r in rows])
    ax.invert_yaxis()
    ax.set_xlabel("wall time in this run [s]")
    for yi, s, r in zip(y, secs, rows):
        ax.text(s, yi, " cached" if r["cached"] and not s else f" {s:.2f} s", va="center", fontsize=8)
    ax.margins(x=0.15)
    header = ["stage", "wall time [s]", "peak memory [MB]", "cached"]
    with_computed = any(r["computed"] is not None for r in rows)
    if with_computed:
        header.append("computed in [s] (cached stages)")
    cells = [[r["stage"], r["seconds"], r["peak"], "yes" if r["cached"] else "no"]
             + ([r["computed"]] if with_computed else []) for r in rows]
    return plot(fig, "timings", "per-stage timings") + table(header, cells)


# -- scale search ----------------------------------------------------------------------------------

def scale_section(curve, chosen, note: str | None = None) -> str:
    c = np.asarray(curve if curve else [], np.float64).reshape(-1, 2)
    c = c[np.isfinite(c).all(1)]
    if not len(c):
        return na(note or "no scale-search curve")
    c = c[np.argsort(c[:, 0])]
    best = float(chosen) if chosen is not None else float(c[np.argmin(c[:, 1]), 0])
    score = float(np.interp(best, c[:, 0], c[:, 1]))
    fig = figure(7.5, 2.8)
    ax = fig.add_subplot()
    ax.plot(c[:, 0], c[:, 1], "o-", ms=3, color="#3b6fb6", label="score per evaluated scale")
    ax.axvline(best, color="#e07020", ls="--", label=f"chosen scale {best:.4g}")
    ax.plot([best], [score], marker="*", ms=12, color="#e07020", ls="none", label="chosen")
    ax.set_xlabel("object scale")
    ax.set_ylabel("score (lower is better)")
    ax.legend(fontsize=8)
    return (plot(fig, "scale-curve", "scale-search curve")
            + f"<p>{len(c)} scales evaluated from {c[0, 0]:.4g} to {c[-1, 0]:.4g}; chosen {best:.4g} "
              f"(score {score:.4g}).</p>")


# -- hypothesis selection --------------------------------------------------------------------------

_SPAN_KEYS = (("gap_start", "target"), ("start", "end"), ("frame_start", "frame_end"), ("from", "to"))


def _span(jump: dict) -> tuple[float, float] | None:
    for a, b in _SPAN_KEYS:
        if a in jump:
            lo = jump[a]
            hi = jump.get(b)
            if lo is None:
                return None
            return float(lo), float(hi) if hi is not None else math.inf
    return None


def selection_section(track: HOITrack, jumps) -> str:
    o = track.object
    if jumps is None and o.visibility is None and o.reliable is None:
        return na("no hypothesis-selection record")
    frames = np.asarray(track.frames)
    fig = figure()
    ax = fig.add_subplot()
    if o.visibility is not None:
        ax.plot(frames, o.visibility, color="#3b6fb6", label="object visibility")
    if o.reliable is not None and not np.asarray(o.reliable, bool).all():
        bad = ~np.asarray(o.reliable, bool)
        ax.fill_between(frames, 0, 1, where=bad, step="mid", color="#d62728", alpha=0.15, label="unreliable pose")
    for k, jump in enumerate(jumps or []):
        s = _span(jump)
        if s is not None:
            hi = min(s[1], float(frames[-1]))
            ax.axvspan(s[0], hi, color="#ff9f1c", alpha=0.35, label="jump (gap -> target)" if k == 0 else None)
    ax.set_ylim(-0.02, 1.05)
    ax.set_xlabel("frame")
    ax.legend(fontsize=8, loc="lower left")
    parts = [plot(fig, "selection", "hypothesis selection")]
    if jumps:
        keys = list(dict.fromkeys(k for j in jumps for k in j))
        parts.append(table(keys, [[j.get(k) for k in keys] for j in jumps]))
    elif jumps is not None:
        parts.append("<p>No jumps: every frame was tracked forwards.</p>")
    else:
        parts.append(na("no jump list"))
    return "".join(parts)


# -- optimisation losses ---------------------------------------------------------------------------

def split_loss_log(loss_log: dict) -> tuple[np.ndarray, np.ndarray | None, dict, np.ndarray | None]:
    """(steps, total, {term: values}, learning rate) of a loss log; ``step`` and ``lr`` are the
    loop's bookkeeping, never loss terms. The steps are the log's ``step`` where it has one per
    value (the loop may skip ahead to its penetration phase), else 0, 1, ..."""
    log = {k: np.asarray(v, np.float64).reshape(-1) for k, v in loss_log.items()}
    terms = {k: v for k, v in log.items() if k not in (*LOG_BOOKKEEPING, TOTAL) and v.size}
    n = max([v.size for v in log.values()] + [0])
    steps = log.get("step")
    if steps is None or steps.size != n:
        steps = np.arange(n, dtype=np.float64)
    total = log.get(TOTAL)
    if (total is None or not total.size) and terms and len({v.size for v in terms.values()}) == 1:
        total = np.sum(list(terms.values()), axis=0)
    lr = log.get("lr")
    return steps, (total if total is not None and total.size else None), terms, \
        (lr if lr is not None and lr.size else None)


def _log_if_wide(ax, v: np.ndarray) -> None:
    """A log y axis where the values are positive and span more than two decades."""
    pos = v[np.isfinite(v)]
    if pos.size and (pos > 0).all() and pos.max() > 100 * pos.min():
        ax.set_yscale("log")


def _total_plot(steps, total) -> str:
    fig = figure(7.5, 2.6)
    ax = fig.add_subplot()
    ax.plot(steps[:total.size], total, color="#23324a", lw=1.4, label=TOTAL)
    _log_if_wide(ax, total)
    ax.set_xlabel("step")
    ax.set_ylabel("total loss")
    return plot(fig, "loss-total", "total optimisation loss",
                f"Total loss: the sum of the weighted terms; {total[0]:.4g} at the first step, {total[-1]:.4g} "
                "at the last.")


def _terms_plot(steps, terms: dict) -> str:
    names = list(terms)
    cols = min(GRID_COLUMNS, len(names))
    rows = math.ceil(len(names) / cols)
    height = 1.75 * rows + 0.35
    # Placed by hand: the constrained layout of a grid of a dozen axes took longer than drawing it
    # (1.7 of 2.0 s on a 300-frame run).
    fig = figure(10.0, height, layout=None)
    fig.subplots_adjust(left=0.05, right=0.99, top=1.0 - 0.3 / height, bottom=0.45 / height, wspace=0.3,
                        hspace=0.55)
    axes = fig.subplots(rows, cols, squeeze=False, sharex=True)
    for k, ax in enumerate(axes.flat):
        if k >= len(names):
            ax.set_visible(False)
            continue
        v = terms[names[k]]
        x = steps[:v.size] if steps.size >= v.size else np.arange(v.size)
        ax.plot(x, v, lw=1.1, color="#3b6fb6", label=names[k])
        _log_if_wide(ax, v)
        ax.set_title(names[k], fontsize=9)
        ax.tick_params(labelsize=7)
        if k + cols >= len(names):  # the lowest plot of its column: its steps are labelled
            ax.tick_params(labelbottom=True)
            ax.set_xlabel("step", fontsize=8)
    return plot(fig, "loss-terms", "optimisation loss terms",
                "Each weighted term on its own y axis (logarithmic where it spans more than two decades).")


def _lr_plot(steps, lr) -> str:
    fig = figure(7.5, 1.6)
    ax = fig.add_subplot()
    ax.plot(steps[:lr.size], lr, color="#6a6a6a", lw=1.1, label="learning rate")
    ax.set_xlabel("step", fontsize=8)
    ax.set_ylabel("learning rate", fontsize=8)
    ax.tick_params(labelsize=7)
    return plot(fig, "learning-rate", "learning rate")


def loss_section(loss_log) -> str:
    if not loss_log:
        return na("no optimisation loss log")
    steps, total, terms, lr = split_loss_log(loss_log)
    if total is None and not terms:
        return na("the loss log has no values")
    drawn = {k: v for k, v in terms.items() if np.any(v[np.isfinite(v)] != 0)}
    parts = [] if total is None else [_total_plot(steps, total)]
    if drawn:
        parts.append(_terms_plot(steps, drawn))
    zero = [k for k in terms if k not in drawn]
    if zero:
        parts.append(f'<p class="note">Zero at every step (not plotted): {html.escape(", ".join(zero))}.</p>')
    if lr is not None:
        parts.append(_lr_plot(steps, lr))
    rows = [[name, int(v.size), float(v[0]), float(v[-1])] for name, v in terms.items()]
    if total is not None:
        rows.append([TOTAL, int(total.size), float(total[0]), float(total[-1])])
    return "".join(parts) + table(["term", "iterations", "first", "last"], rows)


# -- contacts --------------------------------------------------------------------------------------

def contact_section(track: HOITrack, gt) -> str:
    c = np.asarray(track.contacts, np.float64)
    if c.size == 0:
        return na("no contacts")
    frames = np.asarray(track.frames)
    fig = figure(7.5, 3.0)
    axes = fig.subplots(2, 1, sharex=True)
    gt = None if gt is None else np.asarray(gt, np.float64).reshape(-1, 2)
    for s, (ax, side) in enumerate(zip(axes, ("left", "right"))):
        ax.plot(frames, c[:, s], color="#3b6fb6", label="estimated P(contact)")
        if gt is not None and len(gt) == len(frames):
            ax.fill_between(frames, 0, gt[:, s], step="mid", color="#2ca02c", alpha=0.25, label="ground truth")
        ax.axhline(0.5, color="#888", lw=0.8, ls=":")
        ax.set_ylim(-0.05, 1.05)
        ax.set_ylabel(f"{side} hand")
    axes[0].legend(fontsize=7, loc="upper right")
    axes[1].set_xlabel("frame")
    note = "" if gt is not None else "<p>No ground-truth contacts given.</p>"
    return plot(fig, "contacts", "contact timeline") + note
