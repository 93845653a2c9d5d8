import base64
import html.parser
import io
import json
import re
import shutil
import subprocess
import tempfile

import numpy as np
import pytest
from PIL import Image

from cari4d.viz.overlay import write_overlay_video
from cari4d.viz.report import SECTIONS, write_report

from viz.viz_scene import make_reader, make_track

RUN_INFO = {
    "sequence": "/data/seq_demo", "frames": 4, "total_seconds": 12.5, "camera_source": "camera.json",
    "backends": {"object_pose": "builtin", "human": "mediapipe"},
    "versions": {"python": "3.11.7", "torch": "2.13.0+cpu", "anny": "not installed", "embreex": "not installed"},
    "object_metric": {"scale": 1.1, "factor": 1.0},
    "stages": {"scale": {"seconds": 1.25, "peak_rss_mb": 512.0, "cached": False},
               "object_shape": {"cached": True, "computed_seconds": 0.75, "computed_peak_rss_mb": 300.0},
               "joint_opt": {"seconds": 7.5, "peak_rss_mb": 900.0},
               "outputs": {}},  # still empty while the report is written
}
# JointOptResult.loss_log's layout: the weighted terms (TERMS' order), "total", and the loop's
# "step" (which skips ahead to the penetration phase) and "lr"
STEPS = [0.0, 1.0, 2.0, 5.0, 6.0]
TERMS = {"contact": [1.0, 0.5, 0.25, 0.2, 0.1], "j2d": [300.0, 30.0, 3.0, 2.0, 1.0],
         "mask": [2.0e4, 1.5e4, 1.2e4, 1.1e4, 1.0e4], "acc_body": [4.0, 3.0, 2.5, 2.4, 2.3],
         "pen": [0.0] * 5, "hand_pen": [0.001, 0.002, 0.004, 0.004, 0.005]}
LOSS_LOG = {**TERMS, "total": list(np.sum(list(TERMS.values()), axis=0)), "step": STEPS,
            "lr": [1e-3, 1e-3, 8e-4, 5e-4, 1e-4]}


def _full_inputs(tmp_path):
    track, reader = make_track(T=4), make_reader(T=4)
    write_overlay_video(track, reader, tmp_path / "overlay.mp4")
    s = np.linspace(0.5, 1.5, 11)
    extra = {"scale_curve": list(zip(s, (s - 1.1) ** 2)), "scale": 1.1,
             "selection_jumps": [{"gap_start": 1, "target": 3, "chain": 1, "backward_frames": 2}],
             "loss_log": LOSS_LOG, "gt_contacts": (track.contacts > 0.5).astype(float)}
    mask = np.zeros((24, 32), bool)
    mask[5:15, 8:20] = True
    extra["object_mask"] = (np.full((24, 32, 3), 90, np.uint8), mask, "frame 0, from the --object-box prompt")
    return track, extra


class _Node:
    def __init__(self, tag, attrs, parent):
        self.tag, self.attrs, self.parent, self.children, self.text = tag, dict(attrs), parent, [], ""

    def ancestors(self):
        node = self.parent
        while node is not None:
            yield node
            node = node.parent

    def find(self, tag):
        for c in self.children:
            if c.tag == tag:
                yield c
            yield from c.find(tag)

    def all_text(self):
        return self.text + "".join(c.all_text() for c in self.children)


class _Tree(html.parser.HTMLParser):
    """The page as a tree of elements (the standard library's parser; void elements closed at once)."""
    VOID = {"img", "meta", "br", "source", "link", "input", "hr"}

    def __init__(self, page):
        super().__init__()
        self.root = self.node = _Node("#root", {}, None)
        self.style = ""
        self.feed(page)

    def handle_starttag(self, tag, attrs):
        node = _Node(tag, attrs, self.node)
        self.node.children.append(node)
        if tag not in self.VOID:
            self.node = node

    def handle_endtag(self, tag):
        if tag in self.VOID:
            return
        while self.node.tag != tag:  # a tag closed implicitly
            self.node = self.node.parent
        self.node = self.node.parent

    def handle_data(self, data):
        self.node.text += data
        if self.node.tag == "style":
            self.style += data


def _css_rules(style):
    """{simple selector: {property: value}} of a style sheet of plain rules."""
    rules = {}
    for selectors, body in re.findall(r"([^{}]+)\{([^{}]*)\}", style):
        props = dict(p.split(":", 1) for p in body.split(";") if ":" in p)
        for sel in selectors.split(","):
            rules.setdefault(sel.strip(), {}).update({k.strip(): v.strip() for k, v in props.items()})
    return rules


def _rules_of(node, rules):
    """The properties of the rules whose simple selector (tag, .class, tag.class) picks ``node``."""
    classes = node.attrs.get("class", "").split()
    keys = [node.tag] + [f".{c}" for c in classes] + [f"{node.tag}.{c}" for c in classes]
    out = {}
    for k in keys:
        out.update(rules.get(k, {}))
    return out


def _plots(page):
    """{data-plot: [series]} of the page's plots."""
    tree = _Tree(page)
    return {f.attrs["data-plot"]: [s for s in f.attrs["data-series"].split("|") if s]
            for f in tree.root.find("figure") if "plot" in f.attrs.get("class", "").split()}


@pytest.fixture
def drawn(monkeypatch):
    """{plot name: matplotlib Figure} of every plot the report draws (read back from the figures)."""
    from matplotlib.figure import Figure

    figs = {}
    savefig = Figure.savefig

    def record(self, *args, **kwargs):
        figs[self.get_label()] = self
        return savefig(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", record)
    return figs


def _section(page, title):
    m = re.search(rf"<h2>{re.escape(title)}</h2>(.*?)</section>", page, re.S)
    assert m, title
    return m.group(1)


def test_report_has_every_section_with_data(tmp_path):
    track, extra = _full_inputs(tmp_path)
    path = write_report(tmp_path, track, RUN_INFO, {"CD-h": 0.031, "CD-o": 0.012}, extra)
    page = path.read_text()
    for title in SECTIONS:
        assert "not available" not in _section(page, title), title
    # self-contained: the only reference that is not embedded is the link to the full video
    assert not re.search(r'src="(?!data:)', page)
    assert re.findall(r'href="([^"]+)"', page) == ["overlay.mp4"]
    # every embedded image is a valid PNG: 4 stills + the object mask + 7 plots
    assert list(_plots(page)) == ["timings", "scale-curve", "selection", "loss-total", "loss-terms",
                                  "learning-rate", "contacts"]
    pngs = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert len(pngs) == 4 + 1 + 7
    for b in pngs:
        Image.open(io.BytesIO(base64.b64decode(b))).verify()
    assert 'src="data:video/mp4;base64,' in page  # a tiny overlay video is embedded
    assert "1.1" in _section(page, "Scale search") and "chosen 1.1" in page
    mask = _section(page, "Object mask")
    assert "from the --object-box prompt" in mask
    assert "120 pixels (15.6 % of the 32 x 24 frame), box x 8-19, y 5-14" in mask
    timings = _section(page, "Per-stage timings")
    assert ">1.25<" in timings and ">512<" in timings and ">yes<" in timings
    assert "<td>object_shape</td><td></td><td></td><td>yes</td><td class=\"num\">0.75</td>" in timings
    assert "<td>outputs</td>" not in timings  # an empty record is no row of blanks
    assert ">0.031<" in _section(page, "Metrics")
    assert ">gap_start<" in _section(page, "Hypothesis selection")
    assert re.search(r"<td>contact</td><td class=\"num\">5</td><td class=\"num\">1</td><td class=\"num\">0.1</td>",
                     _section(page, "Optimisation losses"))


def test_report_marks_missing_sections(tmp_path):
    track = make_track(T=3)
    track.object.visibility = track.object.reliable = None
    page = write_report(tmp_path, track, {}, None, {}).read_text()
    for title in ("Overlay", "Per-stage timings", "Scale search", "Hypothesis selection", "Optimisation losses", "Metrics"):
        assert "not available" in _section(page, title), title
    assert "not available" not in _section(page, "Contact timeline")  # contacts are always in a result
    assert _section(page, "Run").count("not available") == 1  # run.json's facts: named once
    assert [p.name for p in tmp_path.iterdir()] == ["report.html"]


def test_report_is_readable_like_a_normal_file(tmp_path):
    import os

    old = os.umask(0o022)
    try:
        path = write_report(tmp_path, make_track(T=2), {}, None, {})
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o644  # not mkstemp's 0600: the page is shared and served


@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium not installed (apt-get install chromium)")
def test_report_renders_in_headless_chromium(tmp_path):
    track, extra = _full_inputs(tmp_path)
    path = write_report(tmp_path, track, RUN_INFO, {"CD-h": 0.031}, extra)
    shot = tmp_path / "shot.png"
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                        "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
                        f"--screenshot={shot}", "--window-size=1000,1400", path.as_uri()],
                       capture_output=True, timeout=90, check=True)
    img = np.asarray(Image.open(shot).convert("RGB"))
    assert img.shape == (1400, 1000, 3)
    # the dark header bar is drawn at the top and the embedded stills (orange object) below it
    np.testing.assert_allclose(img[20, 500], [0x23, 0x32, 0x4A], atol=3)
    r, g, b = (img[..., c].astype(int) for c in range(3))
    assert ((r > 150) & (r > g + 40) & (g > b + 20)).sum() > 20


def test_evaluation_metrics_are_one_row_per_metric_with_the_camera_frame_beside(tmp_path):
    track = make_track(T=3)
    metrics = {"summary": {"cd_c": 10.35, "contact_f1_both": 0.92}, "camera_frame": {"cd_c": 6.46},
               "units": {"cd_c": "cm"}, "num_frames": 3, "counts": {"cd_c": 3},
               "info": {"alignment": "first_frame", "procrustes": "reference", "aligned_on": "vertices"}}
    section = _section(write_report(tmp_path, track, {}, metrics, {}).read_text(), "Metrics")
    assert re.search(r"<td>cd_c</td><td class=\"num\">10.35</td><td class=\"num\">6.46</td><td>cm</td>", section)
    assert "<td>contact_f1_both</td>" in section and "first_frame (reference Procrustes on vertices)" in section
    assert "counts" not in section  # bookkeeping for benchmarks, not for the reader


# -- one concern per plot ------------------------------------------------------------------------

def test_losses_are_a_total_a_grid_of_terms_and_the_learning_rate_apart(tmp_path, drawn):
    page = write_report(tmp_path, make_track(T=3), {}, None, {"loss_log": LOSS_LOG}).read_text()
    plots = _plots(page)
    assert plots["loss-total"] == ["total"]
    assert plots["loss-terms"] == ["contact", "j2d", "mask", "acc_body", "hand_pen"]  # pen is zero throughout
    assert plots["learning-rate"] == ["learning rate"]
    for name, series in plots.items():  # the loop's bookkeeping is never drawn as a loss
        assert not {"step", "lr"} & set(series), name
    assert "Zero at every step (not plotted): pen." in _section(page, "Optimisation losses")
    # the figures themselves: the total's values against the logged steps (5 follows 2: the loop
    # skipped ahead), one axis per term with its own y range, the learning rate on its own plot
    (total,) = drawn["loss-total"].axes[0].get_lines()
    np.testing.assert_allclose(total.get_xdata(), STEPS)
    np.testing.assert_allclose(total.get_ydata(), LOSS_LOG["total"])
    grid = [ax for ax in drawn["loss-terms"].axes if ax.get_visible()]
    assert [ax.get_title() for ax in grid] == ["contact", "j2d", "mask", "acc_body", "hand_pen"]
    for ax in grid:
        (line,) = ax.get_lines()
        assert line.get_label() == ax.get_title()
        np.testing.assert_allclose(line.get_ydata(), TERMS[ax.get_title()])
        assert ax.get_shared_y_axes().get_siblings(ax) == [ax]  # its own y axis
        lo, hi = ax.get_ylim()
        assert lo <= min(TERMS[ax.get_title()]) and hi >= max(TERMS[ax.get_title()])
    assert [ax.get_yscale() for ax in grid] == ["linear", "log", "linear", "linear", "linear"]
    mask_ax = grid[2]
    assert mask_ax.get_ylim()[0] > 1000  # not squashed onto the axis of the small terms
    (lr,) = drawn["learning-rate"].axes[0].get_lines()
    np.testing.assert_allclose(lr.get_ydata(), LOSS_LOG["lr"])
    for name, fig in drawn.items():
        if name != "learning-rate":
            labels = {line.get_label() for ax in fig.axes for line in ax.get_lines()}
            assert not {"lr", "step", "learning rate"} & labels, name
    # the table: every term and the total, never step or lr
    rows = re.findall(r"<tr><td>(\w+)</td>", _section(page, "Optimisation losses"))
    assert rows == [*TERMS, "total"]


def test_loss_log_without_total_or_steps_sums_the_terms(tmp_path, drawn):
    write_report(tmp_path, make_track(T=3), {}, None, {"loss_log": {"a": [2.0, 1.0], "b": [1.0, 1.0]}})
    (total,) = drawn["loss-total"].axes[0].get_lines()
    np.testing.assert_allclose(total.get_xdata(), [0, 1])
    np.testing.assert_allclose(total.get_ydata(), [3.0, 2.0])
    assert "learning-rate" not in drawn


@pytest.mark.parametrize("chosen, score", [(1.1, 0.0), (1.13, 0.5 * (0.0 + 0.04))])
def test_scale_curve_marks_the_chosen_scale(tmp_path, drawn, chosen, score):
    s = np.linspace(0.5, 1.5, 11)
    curve = list(zip(s, np.abs(s - 1.1) * 0.4 / 0.2 * 0.1))  # 0 at 1.1, 0.04 at 1.3 ... (piecewise linear)
    curve = [(a, b) for a, b in curve] + [(2.0, float("inf"))]  # an implausible scale: not drawn
    page = write_report(tmp_path, make_track(T=3), {}, None, {"scale_curve": curve, "scale": chosen}).read_text()
    assert _plots(page)["scale-curve"] == ["score per evaluated scale", f"chosen scale {chosen:.4g}", "chosen"]
    ax = drawn["scale-curve"].axes[0]
    points, vline, star = ax.get_lines()
    np.testing.assert_allclose(points.get_xdata(), s)
    np.testing.assert_allclose(vline.get_xdata(), [chosen, chosen])
    np.testing.assert_allclose(star.get_xdata(), [chosen])
    np.testing.assert_allclose(star.get_ydata(), [np.interp(chosen, s, [c[1] for c in curve[:-1]])], atol=1e-12)
    assert star.get_marker() == "*"
    text = _section(page, "Scale search")
    assert f"11 scales evaluated from 0.5 to 1.5; chosen {chosen:.4g}" in text


def test_scale_without_a_curve_says_why_once(tmp_path):
    note = "not searched: the object mesh is metric; scale 1"
    page = write_report(tmp_path, make_track(T=3), {}, None, {"scale_curve": [], "scale": 1.0,
                                                            "scale_note": note}).read_text()
    section = _section(page, "Scale search")
    assert section.count("not available") == 1 and note in section and "<img" not in section


# -- information without rows of dashes ---------------------------------------------------------

def _cells(section):
    return re.findall(r"<td[^>]*>(.*?)</td>", section)


def test_run_section_omits_what_is_missing_and_says_so_once(tmp_path):
    track = make_track(T=3)
    page = write_report(tmp_path, track, RUN_INFO, None, {}).read_text()
    run = _section(page, "Run")
    assert "not available" not in run
    assert re.search(r"<td>not installed</td><td>anny, embreex</td>", run)
    assert "<td>intrinsics from</td><td>camera.json</td>" in run and "<td>object scale</td>" in run
    sparse = {"sequence": "/data/seq", "frames": None, "total_seconds": float("nan"), "backends": {}}
    run = _section(write_report(tmp_path, track, sparse, None, {}).read_text(), "Run")
    assert run.count("not available") == 1
    assert "not available: input frames, intrinsics from, total time [s], backends, versions" in run
    assert "<td>sequence</td><td>/data/seq</td>" in run
    assert all(c.strip() not in ("", "-", "nan", "None") for c in _cells(run))


def test_no_table_cell_is_a_dash(tmp_path):
    track, extra = _full_inputs(tmp_path)
    extra["selection_jumps"] = [{"gap_start": 1, "target": None, "chain": 0}]
    page = write_report(tmp_path, track, RUN_INFO, {"CD-h": 0.031}, extra).read_text()
    assert "<td>-</td>" not in page and ">None<" not in page and ">nan<" not in page


def test_nested_metrics_are_one_row_per_metric(tmp_path):
    metrics = {"aligned": {"CD-h": 1.5, "CD-o": 2.5}, "camera": {"CD-h": 3.5}}
    section = _section(write_report(tmp_path, make_track(T=3), {}, metrics, {}).read_text(), "Metrics")
    assert "<tr><th>metric</th><th>aligned</th><th>camera</th></tr>" in section
    assert re.search(r'<tr><td>CD-h</td><td class="num">1.5</td><td class="num">3.5</td></tr>', section)
    assert re.search(r'<tr><td>CD-o</td><td class="num">2.5</td><td></td></tr>', section)


def test_undefined_evaluation_metrics_are_named_once(tmp_path):
    metrics = {"summary": {"cd_h": 2.0, "contact_f1_left": float("nan"), "contact_f1_right": None},
               "units": {"cd_h": "cm"}, "num_frames": 3}
    section = _section(write_report(tmp_path, make_track(T=3), {}, metrics, {}).read_text(), "Metrics")
    assert section.count("not available") == 1
    assert "not available for this sequence: contact_f1_left, contact_f1_right" in section
    assert re.search(r'<td>CD-h</td><td>cd_h</td><td class="num">2</td><td></td><td>cm</td>', section)
    assert "?" not in section and "Procrustes" not in section  # no alignment info given: none invented


# -- the page fits 1280 px ------------------------------------------------------------------------

def test_every_image_and_table_is_held_to_its_container(tmp_path):
    track, extra = _full_inputs(tmp_path)
    page = write_report(tmp_path, track, RUN_INFO, {"CD-h": 0.031}, extra).read_text()
    tree = _Tree(page)
    rules = _css_rules(tree.style)
    main = _rules_of(next(tree.root.find("main")), rules)
    assert main["max-width"].endswith("px") and int(main["max-width"][:-2]) <= 1280 - 2 * 15  # scroll bar room
    tables, images = list(tree.root.find("table")), list(tree.root.find("img"))
    assert len(tables) >= 6 and len(images) == 12
    for t in tables:  # in a box at most the section's width, scrolling sideways when the table is wider
        box = t.parent
        assert box.tag == "div" and _rules_of(box, rules).get("max-width") == "100%", box.attrs
        assert _rules_of(box, rules).get("overflow-x") == "auto"
        assert any(a.tag == "main" for a in box.ancestors())
    for im in images:  # never wider than what holds it
        assert _rules_of(im, rules).get("max-width") == "100%"
        assert any(a.tag == "main" for a in im.ancestors())
    video = next(tree.root.find("video"))
    assert _rules_of(video, rules).get("max-width") == "100%"


def _wide_inputs(tmp_path):
    """Everything at once, with the things that push a page sideways: a long unbroken path, a
    selection table of many columns, versions with long values."""
    track, extra = _full_inputs(tmp_path)
    info = json.loads(json.dumps(RUN_INFO))
    info["sequence"] = "/data/" + "a_very_long_sequence_folder_name_without_any_break_" * 8
    info["versions"]["platform"] = "Linux-6.18.44-x86_64-with-glibc2.36" * 6
    extra["selection_jumps"] = [{f"a_long_column_name_{k}": 123456789.123 * k for k in range(24)}]
    return track, info, extra


@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium not installed (apt-get install chromium)")
def test_report_fits_1280_px_in_headless_chromium(tmp_path):
    """At 1280 px the page is no wider than the window: wide tables scroll inside their box."""
    track, info, extra = _wide_inputs(tmp_path)
    page = write_report(tmp_path, track, info, {"CD-h": 0.031}, extra).read_text()
    probe = ("<script>window.addEventListener('load', () => {const d = document.documentElement;"
             "const p = document.createElement('pre'); p.id = 'probe';"
             "p.textContent = JSON.stringify({scroll: d.scrollWidth, client: d.clientWidth,"
             " widest: Math.max(...[...document.querySelectorAll('img,video,figure,.tbl,section')]"
             ".map(e => e.getBoundingClientRect().right)), scrolling: [...document.querySelectorAll('.tbl')]"
             ".filter(e => e.scrollWidth > e.clientWidth).length}); document.body.appendChild(p);});</script>")
    probed = tmp_path / "probed.html"
    probed.write_text(page.replace("</body>", probe + "</body>"))
    with tempfile.TemporaryDirectory() as profile:
        res = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                              "--disable-background-networking", "--disable-component-update", "--disable-sync",
                              "--no-first-run", f"--user-data-dir={profile}", "--window-size=1280,1000",
                              "--virtual-time-budget=5000", "--dump-dom", probed.as_uri()],
                             capture_output=True, text=True, timeout=90, check=True)
    m = re.search(r'<pre id="probe">(.*?)</pre>', res.stdout)
    assert m, res.stdout[-2000:]
    got = json.loads(m.group(1).replace("&quot;", '"'))
    assert got["client"] == 1280
    assert got["scroll"] <= 1280 and got["widest"] <= 1280, got
    assert got["scrolling"] >= 1  # the wide selection table scrolls inside its box


def test_the_runner_gives_the_report_the_searched_scale_or_why_there_is_none():
    from types import SimpleNamespace

    from cari4d.run.outputs import _scale_extras
    from cari4d.run.stages import ScaleOutput

    def extras(sc, metric_scale):
        return _scale_extras(SimpleNamespace(outputs={"scale": sc, "object_metric": SimpleNamespace(scale=metric_scale)}))

    curve = [(0.1, 0.3), (0.2, 0.1), (0.3, 0.2)]
    assert extras(ScaleOutput(None, 0.2, curve, True), 0.2) == {"scale_curve": curve, "scale": 0.2}
    body = extras(ScaleOutput(None, 0.2, [], False, True, {"anchor": "hand"}), 0.25)
    assert body == {"scale_curve": [], "scale": 0.25,
                    "scale_note": "not searched: from the hand anchor and the hands; scale 0.25"}
    assert extras(ScaleOutput(None, 1.0, [], False), 1.0)["scale_note"] == \
        "not searched: the object mesh is metric; scale 1"
    assert extras(ScaleOutput(None, 0.5, [], True), 0.5)["scale_note"].startswith("no evaluated scale")
