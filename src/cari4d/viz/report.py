"""report.html: one self-contained page (plots and stills embedded as base64 PNG, no network),
readable in a window 1280 px wide (nothing wider than the window; wide tables scroll in their box).

Sections, each saying "not available (why)" once when its data is absent: Run, Overlay, Object
mask, Per-stage timings, Scale search, Hypothesis selection, Optimisation losses (the total, each
term on its own axis, the learning rate apart), Contact timeline, Metrics (one row per metric).
The building blocks are `cari4d.viz.report_html`, the plotted sections `cari4d.viz.report_plots`.
"""

from __future__ import annotations

import base64
import html
import os
from pathlib import Path

import numpy as np

from cari4d.core.files import atomic_write_bytes
from cari4d.core.types import HOITrack
from cari4d.viz.report_html import CSS, image_b64, img, missing, na, table
from cari4d.viz.report_plots import (contact_section, loss_section, scale_section, selection_section,
                                     timings_section)

SECTIONS = ("Run", "Overlay", "Object mask", "Per-stage timings", "Scale search", "Hypothesis selection",
            "Optimisation losses", "Contact timeline", "Metrics")
EMBED_VIDEO_MAX_BYTES = 20 * 1024 * 1024
N_STILLS = 4
# run.json's keys shown in the Run section, with their labels
RUN_KEYS = (("sequence", "sequence"), ("frames", "input frames"), ("camera_source", "intrinsics from"),
            ("total_seconds", "total time [s]"))


# -- sections --------------------------------------------------------------------------------------

def _run_section(track: HOITrack, run_info: dict) -> str:
    """The result and run.json's facts as name/value rows; what run.json lacks is named once."""
    rows = [["frames in the result", int(track.num_frames)], ["body model", track.human.body_model],
            ["body vertices", int(track.human.vertices.shape[1])], ["object vertices", int(len(track.object.vertices))]]
    absent = []
    for key, label in RUN_KEYS:
        value = run_info.get(key)
        if missing(value):
            absent.append(label)
        else:
            rows.append([label, value])
    scale = (run_info.get("object_metric") or {}).get("scale")
    if not missing(scale):
        rows.append(["object scale", float(scale)])
    parts = [f"<div><h3>result</h3>{table(None, rows)}</div>"]
    for key in ("backends", "versions"):
        d = run_info.get(key)
        if not isinstance(d, dict) or not d:
            absent.append(key)
            continue
        shown = [[k, v] for k, v in d.items() if not missing(v) and v != "not installed"]
        lacking = [k for k, v in d.items() if v == "not installed"]
        if lacking:
            shown.append(["not installed", ", ".join(lacking)])
        parts.append(f"<div><h3>{key}</h3>{table(['name', 'value'], shown)}</div>")
    note = f'<p class="na">not available: {html.escape(", ".join(absent))}</p>' if absent else ""
    return f'<div class="cols">{"".join(parts)}</div>{note}'


def still_positions(n: int) -> np.ndarray:
    """Which of a video's ``n`` frames the report shows as stills."""
    return np.unique(np.linspace(0, n - 1, min(N_STILLS, n)).round().astype(int)) if n else np.zeros(0, int)


def _overlay_section(out_dir: Path, video: Path | None, stills: dict | None = None) -> str:
    if video is None or not video.is_file():
        return na("overlay.mp4 was not written")
    parts = []
    try:
        parts.append(_stills_html(stills if stills is not None else _decode_stills(video)))
    except Exception as exc:  # a broken video must not take the whole report down
        parts.append(na(f"could not decode {video.name}: {type(exc).__name__}"))
    size = video.stat().st_size
    if size <= EMBED_VIDEO_MAX_BYTES:
        b64 = base64.b64encode(video.read_bytes()).decode()
        parts.append(f'<video controls loop muted src="data:video/mp4;base64,{b64}"></video>')
    try:
        rel = os.path.relpath(video, out_dir)
    except ValueError:
        rel = str(video)
    parts.append(f'<p>Full video: <a href="{html.escape(rel)}">{html.escape(rel)}</a> ({size / 1e6:.1f} MB; '
                 "left: input with the reconstruction, right: side view, green rings: hands in contact)</p>")
    return "".join(parts)


def _decode_stills(video: Path) -> dict:
    """{video frame index: (H, W, 3) image} at `still_positions`, decoded from the video."""
    from cari4d.io.video import VideoReader

    reader = VideoReader(video, cache_frames=1)
    try:
        return {int(t): reader[int(t)] for t in still_positions(len(reader))}
    finally:
        reader.close()


def _stills_html(stills: dict) -> str:
    figs = [f"<figure>{img(image_b64(image, 520), f'frame {t}')}<figcaption>video frame {t}</figcaption></figure>"
            for t, image in sorted(stills.items())]
    return f'<div class="stills">{"".join(figs)}</div>'


def mask_facts(mask: np.ndarray) -> str:
    """The mask's area and bounding box in words (pixels of the image shown)."""
    mask = np.asarray(mask, bool)
    n = int(mask.sum())
    if not n:
        return "the mask is empty"
    ys, xs = np.nonzero(mask)
    return (f"{n} pixels ({100.0 * n / mask.size:.1f} % of the {mask.shape[1]} x {mask.shape[0]} frame), "
            f"box x {xs.min()}-{xs.max()}, y {ys.min()}-{ys.max()}")


def _mask_section(first) -> str:
    """The frame the object's masks start from, the mask tinted and outlined, and where it came from."""
    if first is None:
        return na("no object mask information")
    import cv2

    rgb, mask, caption = first
    im = np.array(rgb, np.uint8)
    mask = np.asarray(mask, bool)
    im[mask] = (0.5 * im[mask] + [0, 110, 0]).astype(np.uint8)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(im, contours, -1, (40, 255, 40), max(1, im.shape[1] // 320))
    return (f'<figure class="mask">{img(image_b64(im, 640), "object mask")}'
            f"<figcaption>{html.escape(caption)}; {html.escape(mask_facts(mask))}</figcaption></figure>")


def _metric_name(key: str) -> str:
    from cari4d.eval.report import DISPLAY

    return DISPLAY.get(key, key)


def _evaluation_table(metrics: dict) -> str:
    """`evaluate_if_gt`'s dict as one row per metric: aligned, camera frame, unit; then the alignment.
    A metric without a value in either frame is named once below the table."""
    aligned, camera = metrics["summary"], metrics.get("camera_frame") or {}
    units, info = metrics.get("units") or {}, metrics.get("info") or {}
    rows, undefined = [], []
    for k, v in aligned.items():
        if missing(v) and missing(camera.get(k)):
            undefined.append(k)
        else:
            rows.append([_metric_name(k), k, v, camera.get(k), units.get(k, "")])
    how = info.get("alignment", "")
    if info.get("procrustes") and info.get("aligned_on"):
        how += f" ({info['procrustes']} Procrustes on {info['aligned_on']})"
    facts = [f"{metrics['num_frames']} frames" if "num_frames" in metrics else "",
             f"aligned: {how}" if how else "", "camera frame: no alignment (the metric camera frame)" if camera else "",
             "docs/evaluation.md defines every metric"]
    note = (f'<p class="na">not available for this sequence: {html.escape(", ".join(undefined))}</p>'
            if undefined else "")
    return (table(["metric", "run.json key", "aligned", "camera frame", "unit"], rows) + note
            + f"<p>{html.escape('; '.join(f for f in facts if f))}.</p>")


def _metrics_section(metrics) -> str:
    if not metrics:
        return na("no ground truth")
    if isinstance(metrics.get("summary"), dict):
        return _evaluation_table(metrics)
    # {metric: value} or {column: {metric: value}}: one row per metric either way
    nested = {k: v for k, v in metrics.items() if isinstance(v, dict)}
    flat = [[k, v] for k, v in metrics.items() if not isinstance(v, dict) and not missing(v)]
    parts = []
    if flat:
        parts.append(table(["metric", "value"], flat))
    if nested:
        names = list(dict.fromkeys(m for v in nested.values() for m in v))
        parts.append(table(["metric", *nested], [[m, *(v.get(m) for v in nested.values())] for m in names]))
    return "".join(parts) or na("no metric has a value")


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
        "Overlay": _overlay_section(out_dir, None if video is None else Path(video), extra.get("overlay_stills")),
        "Object mask": _mask_section(extra.get("object_mask")),
        "Per-stage timings": timings_section(run_info),
        "Scale search": scale_section(extra.get("scale_curve"), extra.get("scale"), extra.get("scale_note")),
        "Hypothesis selection": selection_section(track, extra.get("selection_jumps")),
        "Optimisation losses": loss_section(extra.get("loss_log")),
        "Contact timeline": contact_section(track, extra.get("gt_contacts")),
        "Metrics": _metrics_section(metrics if metrics is not None else run_info.get("metrics")),
    }
    name = Path(str(run_info.get("sequence", out_dir.name))).name
    sections = "".join(f'<section id="{t.lower().replace(" ", "-")}"><h2>{t}</h2>{bodies[t]}</section>'
                       for t in SECTIONS)
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>cari4d report: {html.escape(name)}</title>"
            f"<style>{CSS}</style></head><body><header><h1>cari4d report: {html.escape(name)}</h1>"
            f"<p>{track.num_frames} frames, body model {html.escape(track.human.body_model)}</p></header>"
            f"<main>{sections}</main></body></html>")


def write_report(out_dir: str | Path, track: HOITrack, run_info: dict | None = None, metrics: dict | None = None,
                 extra_plots: dict | None = None) -> Path:
    """Write ``out_dir/report.html`` atomically and return its path.

    run_info: run.json's dict; uses ``sequence``, ``frames``, ``camera_source``, ``total_seconds``,
        ``object_metric["scale"]``, ``backends``, ``versions`` and ``stages`` (stage -> {"seconds",
        "peak_rss_mb", "cached", "computed_seconds"} or seconds).
    metrics: `evaluate_if_gt`'s dict (``summary``, ``camera_frame``, ``units``, ``info``), or metric
        name -> value, or column -> {metric -> value}; None = run_info["metrics"].
    extra_plots (all optional): ``scale_curve`` [(scale, score)], ``scale`` the chosen scale,
        ``scale_note`` why there is no curve, ``object_mask`` (rgb (H, W, 3), mask (H, W), caption)
        of the frame the masks start from, ``selection_jumps`` [dict] (frame spans ``gap_start`` ->
        ``target``), ``loss_log`` {term: [values]} (with ``total``, and ``step`` and ``lr``, which
        are never plotted as losses), ``gt_contacts`` (T, 2), ``overlay_video`` path (default
        out_dir/overlay.mp4; embedded when at most 20 MB, linked always), ``overlay_stills``
        {video frame index: image} at `still_positions` (decoded from the video when absent).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    page = render_report(out_dir, track, run_info, metrics, extra_plots)
    path = out_dir / "report.html"
    atomic_write_bytes(path, page.encode("utf-8"))
    return path
