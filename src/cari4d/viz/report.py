"""report.html: one self-contained page (plots and stills embedded as base64 PNG, no network).

Sections, each shown as "not available" when its data is absent: Run, Overlay, Per-stage timings,
Scale search, Hypothesis selection, Optimisation losses, Contact timeline, Metrics.
Plots are drawn with matplotlib's Agg canvas directly (no pyplot, no global backend change).
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
from pathlib import Path

import numpy as np

from cari4d.core.files import atomic_write_bytes
from cari4d.core.types import HOITrack

SECTIONS = ("Run", "Overlay", "Object mask", "Per-stage timings", "Scale search", "Hypothesis selection",
            "Optimisation losses", "Contact timeline", "Metrics")
EMBED_VIDEO_MAX_BYTES = 20 * 1024 * 1024
N_STILLS = 4

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:0;background:#f6f7f9;color:#222}
header{background:#23324a;color:#fff;padding:18px 28px}header h1{margin:0;font-size:22px}
header p{margin:4px 0 0;opacity:.8;font-size:13px}main{padding:8px 28px 40px;max-width:1150px}
section{background:#fff;border:1px solid #dde1e6;border-radius:6px;margin:16px 0;padding:12px 18px}
h2{font-size:17px;margin:4px 0 10px;color:#23324a}.na{color:#888;font-style:italic}
table{border-collapse:collapse;font-size:13px;margin:6px 0}td,th{border:1px solid #dde1e6;padding:3px 9px;text-align:left}
th{background:#eef1f5}td.num{text-align:right;font-variant-numeric:tabular-nums}
img{max-width:100%}.stills{display:flex;gap:6px;flex-wrap:wrap}.stills figure{margin:0;font-size:12px;color:#555}
video{max-width:100%;width:720px;margin-top:8px}code{font-size:12px}
"""


def _figure(width=7.5, height=2.8):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png_b64(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return base64.b64encode(buf.getvalue()).decode()


def _img(b64: str, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}">'


def _na(what: str) -> str:
    return f'<p class="na">not available ({html.escape(what)})</p>'


def _fmt(v) -> str:
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if not math.isfinite(v):
            return str(v)
        return f"{v:.4g}"
    if v is None:
        return "-"
    return html.escape(str(v))


def _table(header: list[str] | None, rows: list[list]) -> str:
    head = "" if header is None else "<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in header) + "</tr>"
    body = "".join(
        "<tr>" + "".join(f'<td class="num">{_fmt(c)}</td>' if isinstance(c, (int, float, np.number)) and not isinstance(c, bool)
                         else f"<td>{_fmt(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table>{head}{body}</table>"


# -- sections --------------------------------------------------------------------------------------

def _run_section(track: HOITrack, run_info: dict) -> str:
    rows = [["frames in the result", int(track.num_frames)], ["body model", track.human.body_model],
            ["body vertices", int(track.human.vertices.shape[1])], ["object vertices", int(len(track.object.vertices))]]
    for key in ("sequence", "frames", "total_seconds"):
        if key in run_info:
            rows.append([key.replace("_", " "), run_info[key]])
    parts = [_table(None, rows)]
    for key in ("backends", "versions"):
        d = run_info.get(key)
        if isinstance(d, dict) and d:
            parts.append(f"<h3>{key}</h3>" + _table(["name", "value"], [[k, v] for k, v in d.items()]))
    return "".join(parts)


def _overlay_section(out_dir: Path, video: Path | None) -> str:
    if video is None or not video.is_file():
        return _na("overlay.mp4 was not written")
    parts = []
    try:
        parts.append(_stills(video))
    except Exception as exc:  # a broken video must not take the whole report down
        parts.append(_na(f"could not decode {video.name}: {type(exc).__name__}"))
    size = video.stat().st_size
    if size <= EMBED_VIDEO_MAX_BYTES:
        b64 = base64.b64encode(video.read_bytes()).decode()
        parts.append(f'<video controls loop muted src="data:video/mp4;base64,{b64}"></video>')
    try:
        rel = os.path.relpath(video, out_dir)
    except ValueError:
        rel = str(video)
    parts.append(f'<p>Full video: <a href="{html.escape(rel)}">{html.escape(rel)}</a> ({size / 1e6:.1f} MB; '
                 "left: input with the reconstruction, right: side view, green dots: hands in contact)</p>")
    return "".join(parts)


def _image_b64(rgb: np.ndarray, side: int) -> str:
    """An (H, W, 3) uint8 image as base64 PNG, shrunk to fit ``side`` x ``side``."""
    from PIL import Image

    img = Image.fromarray(rgb)
    img.thumbnail((side, side))
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def _stills(video: Path) -> str:
    from cari4d.io.video import VideoReader

    reader = VideoReader(video, cache_frames=1)
    try:
        n = len(reader)
        picks = np.unique(np.linspace(0, n - 1, min(N_STILLS, n)).round().astype(int))
        figs = []
        for t in picks:
            figs.append(f"<figure>{_img(_image_b64(reader[int(t)], 520), f'frame {t}')}"
                        f"<figcaption>video frame {t}</figcaption></figure>")
    finally:
        reader.close()
    return f'<div class="stills">{"".join(figs)}</div>'


def _mask_section(first) -> str:
    """The frame the object's masks start from, the mask tinted and outlined, and where it came from."""
    if first is None:
        return _na("no object mask information")
    import cv2

    rgb, mask, caption = first
    img = np.array(rgb, np.uint8)
    mask = np.asarray(mask, bool)
    img[mask] = (0.5 * img[mask] + [0, 110, 0]).astype(np.uint8)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, (40, 255, 40), max(1, img.shape[1] // 320))
    return (f"<figure>{_img(_image_b64(img, 640), 'object mask')}"
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _stage_rows(stages: dict) -> list[tuple[str, float | None, float | None, bool]]:
    rows = []
    for name, rec in stages.items():
        if isinstance(rec, dict):
            rows.append((name, rec.get("seconds"), rec.get("peak_rss_mb"), bool(rec.get("cached", False))))
        elif isinstance(rec, (int, float)):
            rows.append((name, float(rec), None, False))
    return rows


def _timings_section(run_info: dict) -> str:
    rows = _stage_rows(run_info.get("stages") or {})
    if not any(r[1] is not None for r in rows):
        return _na("run.json has no per-stage times")
    fig = _figure(7.5, 0.35 * len(rows) + 0.9)
    ax = fig.add_subplot()
    y = np.arange(len(rows))
    secs = [r[1] or 0.0 for r in rows]
    ax.barh(y, secs, color=["#b9c2cf" if r[3] else "#3b6fb6" for r in rows])
    ax.set_yticks(y, [r[0] + (" (cached)" if r[3] else "") for r in rows])
    ax.invert_yaxis()
    ax.set_xlabel("wall time [s]")
    for yi, s in zip(y, secs):
        ax.text(s, yi, f" {s:.2f} s", va="center", fontsize=8)
    ax.margins(x=0.15)
    table = _table(["stage", "wall time [s]", "peak memory [MB]", "cached"],
                   [[r[0], r[1], r[2], "yes" if r[3] else "no"] for r in rows])
    return _img(_png_b64(fig), "per-stage timings") + table


def _scale_section(curve, chosen) -> str:
    if not curve:
        return _na("no scale-search curve")
    c = np.asarray(curve, np.float64).reshape(-1, 2)
    c = c[np.argsort(c[:, 0])]
    best = float(chosen) if chosen is not None else float(c[np.argmin(c[:, 1]), 0])
    fig = _figure()
    ax = fig.add_subplot()
    ax.plot(c[:, 0], c[:, 1], "o-", ms=3, color="#3b6fb6")
    ax.axvline(best, color="#e07020", ls="--", label=f"chosen scale {best:.4g}")
    ax.set_xlabel("object scale")
    ax.set_ylabel("score (lower is better)")
    ax.legend(fontsize=8)
    return _img(_png_b64(fig), "scale-search curve") + f"<p>{len(c)} scales evaluated; chosen {best:.4g}.</p>"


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


def _selection_section(track: HOITrack, jumps) -> str:
    o = track.object
    if jumps is None and o.visibility is None and o.reliable is None:
        return _na("no hypothesis-selection record")
    frames = np.asarray(track.frames)
    fig = _figure()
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
    parts = [_img(_png_b64(fig), "hypothesis selection")]
    if jumps:
        keys = list(dict.fromkeys(k for j in jumps for k in j))
        parts.append(_table(keys, [[j.get(k) for k in keys] for j in jumps]))
    elif jumps is not None:
        parts.append("<p>No jumps: every frame was tracked forwards.</p>")
    else:
        parts.append(_na("no jump list"))
    return "".join(parts)


def _loss_section(loss_log) -> str:
    if not loss_log:
        return _na("no optimisation loss log")
    fig = _figure(7.5, 3.2)
    ax = fig.add_subplot()
    rows = []
    for name, values in loss_log.items():
        v = np.asarray(values, np.float64).reshape(-1)
        if v.size == 0:
            continue
        ax.plot(np.arange(v.size), np.where(v > 0, v, np.nan), label=name, lw=1.2)
        rows.append([name, int(v.size), float(v[0]), float(v[-1])])
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss (log)")
    ax.legend(fontsize=7, ncol=3)
    return _img(_png_b64(fig), "optimisation losses") + _table(["term", "iterations", "first", "last"], rows)


def _contact_section(track: HOITrack, gt) -> str:
    c = np.asarray(track.contacts, np.float64)
    if c.size == 0:
        return _na("no contacts")
    frames = np.asarray(track.frames)
    fig = _figure(7.5, 3.0)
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
    return _img(_png_b64(fig), "contact timeline") + note


def _evaluation_table(metrics: dict) -> str:
    """`evaluate_if_gt`'s dict as one row per metric: aligned, camera frame, unit; then the alignment."""
    aligned, camera = metrics["summary"], metrics.get("camera_frame") or {}
    units, info = metrics.get("units") or {}, metrics.get("info") or {}
    rows = [[k, v, camera.get(k, ""), units.get(k, "")] for k, v in aligned.items()]
    how = f"{info.get('alignment', '?')} ({info.get('procrustes', '-')} Procrustes on {info.get('aligned_on', '-')})"
    return (_table(["metric", f"aligned: {how}", "camera frame", "unit"], rows)
            + f"<p>{html.escape(str(metrics.get('num_frames', '?')))} frames; {html.escape(how)}; "
              "docs/evaluation.md defines every metric.</p>")


def _metrics_section(metrics) -> str:
    if not metrics:
        return _na("no ground truth")
    if isinstance(metrics.get("summary"), dict):
        return _evaluation_table(metrics)
    nested = {k: v for k, v in metrics.items() if isinstance(v, dict)}
    flat = [[k, v] for k, v in metrics.items() if not isinstance(v, dict)]
    parts = []
    if flat:
        parts.append(_table(["metric", "value"], flat))
    if nested:
        cols = list(dict.fromkeys(c for v in nested.values() for c in v))
        parts.append(_table([""] + cols, [[k] + [v.get(c) for c in cols] for k, v in nested.items()]))
    return "".join(parts)


# -- page ------------------------------------------------------------------------------------------

def render_report(out_dir: str | Path, track: HOITrack, run_info: dict | None = None, metrics: dict | None = None,
                  extra_plots: dict | None = None) -> str:
    """The report page as an HTML string (see `write_report` for the inputs)."""
    out_dir = Path(out_dir)
    run_info = run_info or {}
    extra = extra_plots or {}
    video = extra.get("overlay_video", out_dir / "overlay.mp4")
    bodies = {
        "Run": _run_section(track, run_info),
        "Overlay": _overlay_section(out_dir, None if video is None else Path(video)),
        "Object mask": _mask_section(extra.get("object_mask")),
        "Per-stage timings": _timings_section(run_info),
        "Scale search": _scale_section(extra.get("scale_curve"), extra.get("scale")),
        "Hypothesis selection": _selection_section(track, extra.get("selection_jumps")),
        "Optimisation losses": _loss_section(extra.get("loss_log")),
        "Contact timeline": _contact_section(track, extra.get("gt_contacts")),
        "Metrics": _metrics_section(metrics if metrics is not None else run_info.get("metrics")),
    }
    name = Path(str(run_info.get("sequence", out_dir.name))).name
    sections = "".join(f'<section id="{t.lower().replace(" ", "-")}"><h2>{t}</h2>{bodies[t]}</section>'
                       for t in SECTIONS)
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>cari4d report: {html.escape(name)}</title>'
            f"<style>{_CSS}</style></head><body><header><h1>cari4d report: {html.escape(name)}</h1>"
            f"<p>{track.num_frames} frames, body model {html.escape(track.human.body_model)}</p></header>"
            f"<main>{sections}</main></body></html>")


def write_report(out_dir: str | Path, track: HOITrack, run_info: dict | None = None, metrics: dict | None = None,
                 extra_plots: dict | None = None) -> Path:
    """Write ``out_dir/report.html`` atomically and return its path.

    run_info: run.json's dict; uses ``sequence``, ``frames``, ``total_seconds``, ``backends``,
        ``versions`` and ``stages`` (stage -> {"seconds", "peak_rss_mb", "cached"} or seconds).
    metrics: metric name -> value, or row -> {metric -> value}; None = run_info["metrics"].
    extra_plots (all optional): ``scale_curve`` [(scale, score)], ``scale`` the chosen scale,
        ``object_mask`` (rgb (H, W, 3), mask (H, W), caption) of the frame the masks start from,
        ``selection_jumps`` [dict] (frame spans ``gap_start`` -> ``target``), ``loss_log``
        {term: [values]}, ``gt_contacts`` (T, 2), ``overlay_video`` path (default out_dir/overlay.mp4;
        embedded when at most 20 MB, linked always).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    page = render_report(out_dir, track, run_info, metrics, extra_plots)
    path = out_dir / "report.html"
    atomic_write_bytes(path, page.encode("utf-8"))
    return path
