import base64
import io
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
    "sequence": "/data/seq_demo", "frames": 4, "total_seconds": 12.5,
    "backends": {"object_pose": "builtin", "human": "mediapipe"},
    "stages": {"scale": {"seconds": 1.25, "peak_rss_mb": 512.0, "cached": False},
               "object_shape": {"cached": True}, "joint_opt": {"seconds": 7.5, "peak_rss_mb": 900.0}},
}


def _full_inputs(tmp_path):
    track, reader = make_track(T=4), make_reader(T=4)
    write_overlay_video(track, reader, tmp_path / "overlay.mp4")
    s = np.linspace(0.5, 1.5, 11)
    extra = {"scale_curve": list(zip(s, (s - 1.1) ** 2)), "scale": 1.1,
             "selection_jumps": [{"gap_start": 1, "target": 3, "chain": 1, "backward_frames": 2}],
             "loss_log": {"contact": [1.0, 0.5, 0.25], "j2d": [3.0, 2.0, 1.5]},
             "gt_contacts": (track.contacts > 0.5).astype(float)}
    mask = np.zeros((24, 32), bool)
    mask[5:15, 8:20] = True
    extra["object_mask"] = (np.full((24, 32, 3), 90, np.uint8), mask, "frame 0, from the --object-box prompt")
    return track, extra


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
    # every embedded image is a valid PNG: 4 stills + the object mask + 5 plots (timings, scale,
    # selection, losses, contacts)
    pngs = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert len(pngs) == 4 + 1 + 5
    for b in pngs:
        Image.open(io.BytesIO(base64.b64decode(b))).verify()
    assert 'src="data:video/mp4;base64,' in page  # a tiny overlay video is embedded
    assert "1.1" in _section(page, "Scale search") and "chosen 1.1" in page
    assert "from the --object-box prompt" in _section(page, "Object mask")
    timings = _section(page, "Per-stage timings")
    assert ">1.25<" in timings and ">512<" in timings and ">yes<" in timings
    assert ">0.031<" in _section(page, "Metrics")
    assert ">gap_start<" in _section(page, "Hypothesis selection")
    assert re.search(r"<td>contact</td><td class=\"num\">3</td><td class=\"num\">1</td><td class=\"num\">0.25</td>",
                     _section(page, "Optimisation losses"))


def test_report_marks_missing_sections(tmp_path):
    track = make_track(T=3)
    track.object.visibility = track.object.reliable = None
    page = write_report(tmp_path, track, {}, None, {}).read_text()
    for title in ("Overlay", "Per-stage timings", "Scale search", "Hypothesis selection", "Optimisation losses", "Metrics"):
        assert "not available" in _section(page, title), title
    assert "not available" not in _section(page, "Contact timeline")  # contacts are always in a result
    assert "not available" not in _section(page, "Run")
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
