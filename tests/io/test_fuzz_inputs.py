"""Broken, hostile and odd inputs through the `cari4d` command, in process.

Every case is a small sequence, result file or run folder with one thing wrong. An invalid input
must give exactly one ``error:`` line (one sentence naming the problem and the fix) and exit code
1; a valid one (unicode and spaces in paths, a damaged cache, a stale lock) must run correctly.
Never a traceback; a hang is cut by faulthandler. The counts and outcomes are in docs/robustness.md.
"""

import errno
import faulthandler
import json
import logging
import os
import pickle
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cari4d.cli import app
from cari4d.run.recipes import recipe_overrides
from cari4d.io.images import write_depth, write_mask, write_png
from cari4d.io.results import SCHEMA_VERSION, load_result, save_result, track_to_arrays
from cari4d.run.cache import CACHE_FORMAT, StageCache
from cari4d.run.output_folder import LOCK_NAME, claim_output_folder

from fixtures_io import tiny_track

T, W, H = 4, 160, 120
HANG_S = 120  # far above any case here (the longest, a whole run, takes ~30 s)
as_root = os.geteuid() == 0
skip_root = pytest.mark.skipif(as_root, reason="root reads files whatever their permissions")


@pytest.fixture(autouse=True)
def no_hang():
    faulthandler.dump_traceback_later(HANG_S, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


def cli(*args) -> tuple[int, str]:
    res = CliRunner().invoke(app, [str(a) for a in args])
    assert not isinstance(res.exception, Exception) or isinstance(res.exception, SystemExit), (
        f"uncaught {type(res.exception).__name__}: {res.exception}\n{res.output}")
    assert "Traceback" not in res.output, res.output
    return res.exit_code, res.output


def assert_one_sentence(code: int, output: str, pattern: str) -> str:
    errors = [line for line in output.splitlines() if line.startswith("error: ")]
    assert code == 1, output
    assert len(errors) == 1, output
    msg = errors[0][len("error: "):]
    assert msg.endswith("."), msg
    import re

    assert re.search(pattern, msg), f"{pattern!r} not in {msg!r}"
    return msg


@pytest.fixture(scope="module")
def config(tmp_path_factory) -> Path:
    """The cheapest settings that run every stage (the machinery, not the method's accuracy)."""
    cfg = {**recipe_overrides("smoke"), "joint_opt": {**recipe_overrides("smoke")["joint_opt"], "n_steps": 5}}
    path = tmp_path_factory.mktemp("cfg") / "smoke.json"
    path.write_text(json.dumps(cfg))
    return path


@pytest.fixture(scope="module")
def base_seq(tmp_path_factory) -> Path:
    from cari4d.synth import generate_sequence

    return generate_sequence(tmp_path_factory.mktemp("base") / "seq", frames=T, seed=1, width=W, height=H,
                             template="metric")


# ------------------------------------------------------------------------- sequence variants
def _cam(seq, **change):
    d = json.loads((seq / "camera.json").read_text())
    (seq / "camera.json").write_text(json.dumps({**d, **change}))


def _remove_frame(seq, t):
    for folder in ("rgb", "depth", "masks/object", "masks/human"):
        (seq / folder / f"{t:06d}.png").unlink(missing_ok=True)


def _renumber_from_one(seq):
    for folder in ("rgb", "depth", "masks/object", "masks/human"):
        for p in sorted((seq / folder).glob("*.png"), reverse=True):
            p.rename(p.with_name(f"{int(p.stem) + 1:06d}.png"))


def _truncate(p, keep=0.3):
    data = p.read_bytes()
    p.write_bytes(data[: int(len(data) * keep)])


def _nan_depth_tiff(seq):
    from PIL import Image

    Image.fromarray(np.full((H, W), np.nan, np.float32)).save(seq / "depth" / "000000.png", format="TIFF")


def _rgb_to_video_zero_bytes(seq):
    shutil.rmtree(seq / "rgb")
    (seq / "rgb.mp4").write_bytes(b"")


def _unreadable(p):
    p.chmod(0)


SEQUENCE_CASES = {
    # camera.json
    "camera zero bytes": (lambda s: (s / "camera.json").write_bytes(b""), r"camera.json is invalid \(JSONDecodeError"),
    "camera truncated": (lambda s: _truncate(s / "camera.json", 0.5), "camera.json is invalid"),
    "camera a JSON list": (lambda s: (s / "camera.json").write_text("[1, 2, 3]"), "camera.json is invalid"),
    "camera text values": (lambda s: _cam(s, fx="wide"), "camera.json is invalid .*could not convert"),
    "camera negative focal": (lambda s: _cam(s, fx=-200.0), "fx = -200.0; focal lengths must be positive"),
    "camera NaN focal": (lambda s: _cam(s, fy=float("nan")), "fy = nan; focal lengths must be positive"),
    "camera huge focal": (lambda s: _cam(s, fx=1e9), "fx = 1e\\+09 px, over 100 times the image size"),
    "camera principal point outside": (lambda s: _cam(s, cx=5 * W), "cx = 800, outside the 160x120 image"),
    "camera size mismatch": (lambda s: _cam(s, width=2 * W), "says 320x120 but the frames are 160x120"),
    "camera infinite fps": (lambda s: _cam(s, fps=float("inf")), "fps = inf; give the video's positive frame rate"),
    "camera is a folder": (lambda s: ((s / "camera.json").unlink(), (s / "camera.json").mkdir()),
                           "camera.json is not a file"),
    "camera unreadable": (lambda s: _unreadable(s / "camera.json"), "camera.json cannot be read \\(permission denied"),
    # colour frames
    "rgb zero bytes": (lambda s: (s / "rgb/000000.png").write_bytes(b""), r"000000.png cannot be read .*corrupt"),
    "rgb truncated (a later frame)": (lambda s: _truncate(s / "rgb/000002.png"), "000002.png cannot be read .*corrupt"),
    "rgb a text file": (lambda s: (s / "rgb/000001.png").write_text("not an image"), "000001.png cannot be read"),
    "rgb wrong size": (lambda s: write_png(s / "rgb/000003.png", np.zeros((H // 2, W, 3), np.uint8)),
                       "000003.png is 160x60 but the frames are 160x120"),
    "rgb hole in the numbering": (lambda s: _remove_frame(s, 2), r"no frame 2 \(000002.png\) although later frames"),
    "rgb numbered from 1": (_renumber_from_one, "starts at frame 1 .*numbered from 000000"),
    "rgb two files for one frame": (lambda s: shutil.copy(s / "rgb/000001.png", s / "rgb/000001.jpg"),
                                    "two images for frame 1"),
    "rgb not named by index": (lambda s: (s / "rgb/000003.png").rename(s / "rgb/frame3.png"),
                               "frame3.png is not named by its frame index"),
    "rgb folder empty": (lambda s: [p.unlink() for p in (s / "rgb").iterdir()], "holds no .png/.jpg frames"),
    "rgb.mp4 zero bytes": (_rgb_to_video_zero_bytes, "rgb.mp4 cannot be opened"),
    "rgb unreadable": (lambda s: _unreadable(s / "rgb/000001.png"), "cannot be read \\(permission denied"),
    # depth
    "depth missing a frame": (lambda s: (s / "depth/000001.png").unlink(),
                              r"depth has no image for frame 1 \(000001.png; 3 images for 4 frames\)"),
    "depth 8-bit": (lambda s: write_png(s / "depth/000000.png", np.full((H, W), 200, np.uint8)),
                    "is a PNG file in mode L; depth must be a 16-bit PNG"),
    "depth three channels": (lambda s: write_png(s / "depth/000002.png", np.zeros((H, W, 3), np.uint8)),
                             "is a PNG file in mode RGB; depth must be a 16-bit PNG"),
    "depth NaN (float TIFF)": (_nan_depth_tiff, "is a TIFF file in mode F; depth must be a 16-bit PNG"),
    "depth in metres": (lambda s: write_png(s / "depth/000000.png", np.full((H, W), 2, np.uint16)),
                        "median of 2 mm, which looks like metres"),
    "depth huge (saturated)": (lambda s: write_png(s / "depth/000000.png", np.full((H, W), 65535, np.uint16)),
                               "median of 65.5 m, beyond any scene"),
    "depth wrong size": (lambda s: write_depth(s / "depth/000001.png", np.ones((H, W + 8), np.float32)),
                         "000001.png is 168x120 but the frames are 160x120"),
    "depth truncated (a later frame)": (lambda s: _truncate(s / "depth/000001.png"), "000001.png cannot be read"),
    # masks
    "object mask 0 empty": (lambda s: write_mask(s / "masks/object/000000.png", np.zeros((H, W), bool)), "is empty"),
    "object mask beyond the frames": (lambda s: shutil.copy(s / "masks/object/000000.png", s / "masks/object/000009.png"),
                                      "has frame index 9 but the video has only 4 frames"),
    "object mask wrong size": (lambda s: write_mask(s / "masks/object/000002.png", np.ones((10, 10), bool)),
                               "000002.png is 10x10 but the frames are 160x120"),
    "human mask zero bytes": (lambda s: (s / "masks/human/000001.png").write_bytes(b""), "000001.png cannot be read"),
}


@pytest.mark.parametrize("name", list(SEQUENCE_CASES))
def test_a_broken_sequence_is_one_sentence(base_seq, config, tmp_path, name):
    corrupt, pattern = SEQUENCE_CASES[name]
    if "unreadable" in name and as_root:
        pytest.skip("root reads files whatever their permissions")
    seq = tmp_path / "seq"
    shutil.copytree(base_seq, seq)
    corrupt(seq)
    try:
        assert_one_sentence(*cli("run", seq, "--out", tmp_path / "out", "--config", config, "--no-outputs"), pattern)
    finally:
        for p in seq.rglob("*"):
            p.chmod(0o755)  # let pytest clean up
    assert not (tmp_path / "out" / "result.npz").exists()


def test_a_missing_sequence_and_a_file_as_sequence(tmp_path, config):
    assert_one_sentence(*cli("run", tmp_path / "nope", "--out", tmp_path / "out", "--config", config),
                        "Sequence folder .*nope does not exist")
    (tmp_path / "file").write_text("x")
    assert_one_sentence(*cli("run", tmp_path / "file", "--out", tmp_path / "out", "--config", config),
                        "file is a file, not a sequence folder")


def test_out_that_is_a_file(base_seq, tmp_path, config):
    (tmp_path / "out").write_text("not a folder")
    assert_one_sentence(*cli("run", base_seq, "--out", tmp_path / "out", "--config", config),
                        "--out .*out is an existing file, not a folder")
    assert (tmp_path / "out").read_text() == "not a folder"


# ------------------------------------------------------------ a valid run, and its run folder
@pytest.fixture(scope="module")
def unicode_run(base_seq, config, tmp_path_factory):
    """The base sequence under a path with spaces and non-ASCII letters, run with every output."""
    root = tmp_path_factory.mktemp("unicode")
    seq = root / "séquence à 2 mots" / "données 1"
    shutil.copytree(base_seq, seq)
    out = root / "résultats ü" / "run 1"
    code, output = cli("run", seq, "--out", out, "--config", config)
    assert code == 0, output
    return seq, out


def test_unicode_and_spaces_in_paths_run_correctly(unicode_run):
    seq, out = unicode_run
    track = load_result(out / "result.npz")
    assert track.num_frames == T and np.isfinite(track.human.vertices).all() and np.isfinite(track.object.pose).all()
    assert json.loads((out / "run.json").read_text())["sequence"] == str(seq)
    for name in ("object.obj", "scene.glb", "overlay.mp4", "report.html"):
        assert (out / name).stat().st_size > 0, name
    assert not (out / LOCK_NAME).exists()  # released
    assert sorted(p.name for p in (out / "cache").glob("*.npz")) == sorted(
        f"{s}.npz" for s in json.loads((out / "run.json").read_text())["stages"] if s != "outputs")


@pytest.fixture
def run_copy(unicode_run, tmp_path):
    seq, out = unicode_run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    return seq, copy


def _rerun(seq, out, config):
    return cli("run", seq, "--out", out, "--config", config, "--no-outputs")


def _recomputed(out) -> list[str]:
    return [s for s, r in json.loads((out / "run.json").read_text())["stages"].items() if not r["cached"]]


class _RunsCode:
    marker = None

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def _plant_pickle(out, marker):
    _RunsCode.marker = marker
    (out / "cache" / "joint_opt.npz").unlink()
    (out / "cache" / "joint_opt.pkl").write_bytes(pickle.dumps(("key", _RunsCode())))


def _newer_cache_format(out):
    path = out / "cache" / "joint_opt.npz"
    with zipfile.ZipFile(path) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    meta = json.loads(members.pop("meta.json"))
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("meta.json", json.dumps({**meta, "format": CACHE_FORMAT + 1}))
        for n, data in members.items():
            zf.writestr(n, data)


RUN_FOLDER_CASES = {
    "cache file truncated": (lambda out, marker: _truncate(out / "cache" / "joint_opt.npz", 0.5), "cannot be read"),
    "cache file zero bytes": (lambda out, marker: (out / "cache" / "joint_opt.npz").write_bytes(b""), "cannot be read"),
    "cache file of a newer format": (lambda out, marker: _newer_cache_format(out), f"cache format {CACHE_FORMAT + 1}"),
    "a planted pickle in the cache": (_plant_pickle, "never loaded because a pickle can run code"),
}


@pytest.mark.parametrize("name", list(RUN_FOLDER_CASES))
def test_a_damaged_run_folder_is_recomputed_with_one_warning(run_copy, config, tmp_path, caplog, name):
    seq, out = run_copy
    corrupt, warning = RUN_FOLDER_CASES[name]
    marker = tmp_path / "CODE_RAN"
    corrupt(out, marker)
    with caplog.at_level(logging.WARNING, logger="cari4d.run.cache"):
        code, output = _rerun(seq, out, config)
    assert code == 0, output
    cache_warnings = [r.getMessage() for r in caplog.records if r.name == "cari4d.run.cache"]
    assert len(cache_warnings) == 1 and warning in cache_warnings[0], cache_warnings
    assert _recomputed(out) == ["joint_opt"]
    assert not marker.exists()
    assert StageCache(out / "cache").load("joint_opt", "") is None  # rewritten (in the current format) ...
    assert StageCache(out / "cache").read("joint_opt").steps_run == 5  # ... and readable


def test_a_run_on_a_folder_in_use_is_one_sentence(run_copy, config):
    seq, out = run_copy
    with claim_output_folder(out):
        msg = assert_one_sentence(*_rerun(seq, out, config), "is in use by another cari4d run .*wait for it to finish")
    assert f"pid {os.getpid()}" in msg


def test_the_lock_of_a_killed_run_is_taken_over(run_copy, config, caplog):
    seq, out = run_copy
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / LOCK_NAME).write_text(json.dumps({"host": "h", "pid": dead.pid, "started": "before"}))
    with caplog.at_level(logging.WARNING, logger="cari4d.run.output_folder"):
        code, output = _rerun(seq, out, config)
    assert code == 0, output
    assert any(f"pid {dead.pid} on h" in m and "taking it over" in m for m in caplog.messages), caplog.messages
    assert not (out / LOCK_NAME).exists()


def test_a_full_disk_while_writing_the_result_keeps_the_previous_one(run_copy, config, monkeypatch):
    seq, out = run_copy
    before = (out / "result.npz").read_bytes()

    def disk_fills_up(file, **arrays):
        file.write(b"PK\x03\x04 half an archive")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(np, "savez_compressed", disk_fills_up)
    assert_one_sentence(*_rerun(seq, out, config), "failed because the disk is full; free space or choose another --out")
    assert (out / "result.npz").read_bytes() == before
    assert not [p.name for p in out.iterdir() if ".tmp" in p.name]
    assert not (out / LOCK_NAME).exists()


# ------------------------------------------------------------------------ result variants
@pytest.fixture(scope="module")
def good_result(tmp_path_factory) -> Path:
    return save_result(tmp_path_factory.mktemp("res") / "result.npz", tiny_track(T=5))


def _arrays(path, **change):
    d = {**track_to_arrays(load_result(path)), **change}
    return {k: v for k, v in d.items() if v is not None}


def _write_npz(p, arrays):
    np.savez(p, **arrays)  # np.savez pickles object arrays: the hostile form of the file


def _drop_key(p, key):
    d = _arrays(p)
    d.pop(key)
    _write_npz(p, d)


RESULT_CASES = {
    "zero bytes": (lambda p: p.write_bytes(b""), "is not a readable .npz file"),
    "truncated": (lambda p: _truncate(p, 0.6), "is not a readable .npz file"),
    "a text file": (lambda p: p.write_text("frames,pose\n"), "is not a readable .npz file"),
    "a single array (.npy)": (lambda p: p.write_bytes(_npy_bytes(np.ones(3))), "is not a readable .npz file"),
    "a pickled object array": (lambda p: _write_npz(p, _arrays(p, contacts=np.array([object()], dtype=object))),
                               "is not a readable .npz file"),
    "a key missing": (lambda p: _drop_key(p, "human_joints"), r"missing the keys \['human_joints'\]"),
    "mismatched counts": (lambda p: _write_npz(p, _arrays(p, contacts=np.zeros((4, 2)))),
                          "'contacts' has shape \\(4, 2\\), expected 5x2 for 5 frames"),
    "poses as strings": (lambda p: _write_npz(p, _arrays(p, object_pose=np.full((5, 4, 4), "x"))),
                         "'object_pose' holds <U1 values, not numbers"),
    "frames a scalar": (lambda p: _write_npz(p, _arrays(p, frames=np.asarray(5))), "'frames' has shape \\(\\)"),
    "newer schema_version": (lambda p: _write_npz(p, _arrays(p, schema_version=np.asarray(SCHEMA_VERSION + 1))),
                             f"schema version {SCHEMA_VERSION + 1}, newer than this cari4d"),
    "schema_version a string": (lambda p: _write_npz(p, _arrays(p, schema_version=np.asarray("2.0"))),
                                "schema_version of <U3 \\(\\), not an integer"),
    "a folder named result.npz": (lambda p: (p.unlink(), p.mkdir()), "is a folder, not a result file"),
    "missing": (lambda p: p.unlink(), "does not exist; check the path"),
    "unreadable": (lambda p: _unreadable(p), "cannot be read \\(permission denied"),
}


def _npy_bytes(arr) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


@pytest.mark.parametrize("name", list(RESULT_CASES))
def test_a_broken_result_is_one_sentence(good_result, tmp_path, name):
    corrupt, pattern = RESULT_CASES[name]
    if name == "unreadable" and as_root:
        pytest.skip("root reads files whatever their permissions")
    res = tmp_path / "result.npz"
    shutil.copy(good_result, res)
    corrupt(res)
    try:
        assert_one_sentence(*cli("export", res, "--out", tmp_path / "ply", "--format", "ply"), pattern)
    finally:
        if res.exists():
            res.chmod(0o755)
    assert not list((tmp_path / "ply").rglob("*.ply")) if (tmp_path / "ply").exists() else True


def test_a_result_under_a_unicode_path_exports(good_result, tmp_path):
    res = tmp_path / "résultat final" / "result.npz"
    res.parent.mkdir()
    shutil.copy(good_result, res)
    code, output = cli("export", res, "--out", tmp_path / "sortie ü", "--format", "ply")
    assert code == 0, output
    assert len(list((tmp_path / "sortie ü" / "body").glob("*.ply"))) == 5


def test_eval_reads_results_through_the_same_checks(good_result, tmp_path):
    bad = tmp_path / "pred.npz"
    _write_npz(bad, _arrays(good_result, schema_version=np.asarray(SCHEMA_VERSION + 1)))
    assert_one_sentence(*cli("eval", bad, good_result), "newer than this cari4d")
    assert_one_sentence(*cli("eval", good_result, tmp_path / "gt.npz"), "does not exist")

