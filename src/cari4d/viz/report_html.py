"""The building blocks of report.html: its style sheet, tables, embedded images and plots.

Every table is wrapped in ``<div class="tbl">`` (at most the section's width; a wider table
scrolls inside that box) and every image is at most its container's width, so that the page
never gets wider than the window (checked at 1280 px in tests/viz/test_report.py).
Plots are drawn with matplotlib's Agg canvas directly (no pyplot, no global backend change); each
is a ``<figure class="plot" data-plot="NAME" data-series="A|B">``, the series being the labels of
the lines and areas drawn, read back from the figure.
"""

from __future__ import annotations

import base64
import html
import io
import math

import numpy as np

CSS = """
*,*::before,*::after{box-sizing:border-box}
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:0;background:#f6f7f9;color:#222}
header{background:#23324a;color:#fff;padding:18px 28px}header h1{margin:0;font-size:22px;overflow-wrap:anywhere}
header p{margin:4px 0 0;opacity:.8;font-size:13px}
main{padding:8px 28px 40px;max-width:1150px;margin:0 auto}
section{background:#fff;border:1px solid #dde1e6;border-radius:6px;margin:16px 0;padding:12px 18px;max-width:100%}
h2{font-size:17px;margin:4px 0 10px;color:#23324a}h3{font-size:14px;margin:10px 0 4px;color:#23324a}
p{overflow-wrap:anywhere}.na{color:#888;font-style:italic}.note{color:#555;font-size:13px}
.tbl{max-width:100%;overflow-x:auto}
table{border-collapse:collapse;font-size:13px;margin:6px 0}td,th{border:1px solid #dde1e6;padding:3px 9px;text-align:left}
th{background:#eef1f5}td.num{text-align:right;font-variant-numeric:tabular-nums}
.cols{display:flex;flex-wrap:wrap;gap:0 28px;align-items:flex-start;max-width:100%}.cols>div{min-width:0;max-width:100%}
figure{margin:6px 0;max-width:100%}figcaption{font-size:12px;color:#555}
img{max-width:100%;height:auto}.stills{display:flex;gap:6px;flex-wrap:wrap;max-width:100%}
.stills figure{margin:0;font-size:12px;color:#555}
video{max-width:100%;width:720px;height:auto;margin-top:8px}code{font-size:12px}
"""


def figure(width: float = 7.5, height: float = 2.8, layout: str | None = "constrained"):
    """A figure for the report (``layout=None``: the caller places the axes)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def png_b64(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return base64.b64encode(buf.getvalue()).decode()


def img(b64: str, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}">'


def series(fig) -> list[str]:
    """The labels of what is drawn in ``fig`` (lines, areas, bars), in drawing order, without the
    unlabelled ones (matplotlib names those ``_child0``, ...)."""
    out = []
    for ax in fig.axes:
        for artist in (*ax.lines, *ax.collections, *ax.containers):
            label = artist.get_label()
            if label and not label.startswith("_") and label not in out:
                out.append(label)
    return out


def plot(fig, name: str, alt: str, caption: str = "") -> str:
    """``fig`` as an embedded PNG inside its ``<figure class="plot">`` (see the module's doc)."""
    fig.set_label(name)
    cap = f"<figcaption>{caption}</figcaption>" if caption else ""
    return (f'<figure class="plot" data-plot="{html.escape(name)}" '
            f'data-series="{html.escape("|".join(series(fig)))}">{img(png_b64(fig), alt)}{cap}</figure>')


def image_b64(rgb: np.ndarray, side: int) -> str:
    """An (H, W, 3) uint8 image as base64 PNG, shrunk to fit ``side`` x ``side``."""
    from PIL import Image

    im = Image.fromarray(rgb)
    im.thumbnail((side, side))
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def na(what: str) -> str:
    return f'<p class="na">not available ({html.escape(what)})</p>'


def missing(value) -> bool:
    """No value to show: None, an empty string or container, or a float that is not finite."""
    if value is None:
        return True
    if isinstance(value, (float, np.floating)):
        return not math.isfinite(float(value))
    if isinstance(value, (str, list, tuple, dict)):
        return len(value) == 0
    return False


def fmt(v) -> str:
    """A table cell's text: floats to 4 significant digits, a missing value as an empty cell."""
    if v is None:
        return ""
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return f"{v:.4g}" if math.isfinite(v) else ""
    return html.escape(str(v))


def _cell(c) -> str:
    if isinstance(c, (int, float, np.number)) and not isinstance(c, (bool, np.bool_)):
        return f'<td class="num">{fmt(c)}</td>'
    return f"<td>{fmt(c)}</td>"


def table(header: list[str] | None, rows: list[list]) -> str:
    """A table in its scrolling box; ``header`` None: no header row."""
    head = "" if header is None else "<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in header) + "</tr>"
    body = "".join("<tr>" + "".join(_cell(c) for c in r) + "</tr>" for r in rows)
    return f'<div class="tbl"><table>{head}{body}</table></div>'
