"""`cari4d batch` on a fresh local Ray cluster and on the local engine, with tiny sequences.

One synthetic sequence (8 frames, 160x120) is generated once and copied: copies give identical
results, so every successful run in this file is compared with one `run_sequence` reference.
The Ray batch runs once (module fixture): two good sequences (one of whose workers the test kills
with SIGKILL after its first stage is cached), and two broken ones.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cari4d.apps.batch import (BatchConfig, BatchItem, is_finished, parse_inputs, run_batch, run_batch_cli,
                                      run_key)
from cari4d.run.recipes import recipe_overrides
from cari4d.core.errors import InputError

# Light settings (about 25 s of stages for the 8-frame sequence on one thread): the reference and
# every batch run share them.
OV = recipe_overrides("smoke")


def _cfg(**kw) -> BatchConfig:
    kw.setdefault("fast", True)
    kw.setdefault("overrides", OV)
    kw.setdefault("outputs", False)
    kw.setdefault("workers", 2)
    return BatchConfig(**kw)


def _console():
    from rich.console import Console

    buf = io.StringIO()
    return Console(file=buf, width=160, force_terminal=False), buf


def _children(pid: int) -> list[int]:
    """Descendant processes of `pid` (from /proc; no psutil in the venv)."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            parent[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        frontier += kids
    return out


def _seed_cache(ref_out: Path, out_dir: Path, stages) -> None:
    """Copy the reference run's cached `stages` into `out_dir/cache` (valid there: the sequence
    copies have the same input fingerprint), so that a test run computes only the later stages."""
    (out_dir / "cache").mkdir(parents=True)
    for s in stages:
        for ext in (".npz", ".json"):
            shutil.copy2(ref_out / "cache" / f"{s}{ext}", out_dir / "cache" / f"{s}{ext}")


def _ray_processes_of_this_session() -> list[int]:
    """Ray daemons whose session this process started (Ray names it session_<date>_<pid of the starter>)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if f"_{os.getpid()}/" in cmd and "session_" in cmd:
                out.append(int(d.name))
    return out


def _assert_same_result(a: Path, b: Path) -> None:
    with np.load(a, allow_pickle=False) as x, np.load(b, allow_pickle=False) as y:
        assert sorted(x.files) == sorted(y.files)
        for k in x.files:
            assert np.array_equal(x[k], y[k]), f"{k} differs between {a} and {b}"


@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
    import torch

    from cari4d.run.recipes import load_config
    from cari4d.io.images import write_mask
    from cari4d.run.runner import run_sequence
    from cari4d.synth import generate_sequence

    root = tmp_path_factory.mktemp("batch")
    src = root / "seqs"
    generate_sequence(src / "seq_a", frames=8, seed=1, width=160, height=120)
    shutil.copytree(src / "seq_a", src / "seq_b")
    shutil.copytree(src / "seq_a", src / "empty_mask")
    write_mask(src / "empty_mask" / "masks" / "object" / "000000.png", np.zeros((120, 160), bool))
    (src / "no_frames").mkdir()
    shutil.copy(src / "seq_a" / "camera.json", src / "no_frames" / "camera.json")
    # The reference uses the thread count of a 1-CPU task, as the batch does (BatchConfig.num_cpus).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        run_sequence(src / "seq_a", root / "ref", load_config(fast=True, overrides=OV), show_progress=False,
                     outputs=False)
    finally:
        torch.set_num_threads(threads)
    return {"root": root, "src": src, "ref": root / "ref" / "result.npz", "ref_out": root / "ref"}


def _kill_after_first_stage(out_dir: Path, seeded, timeout_s: float = 180.0):
    """SIGKILL the worker running `out_dir`'s sequence as soon as it has computed (and cached) a
    stage that was not `seeded`, i.e. in the middle of the next one."""
    info: dict = {}

    def watch():
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            new = sorted(set(p.stem for p in (out_dir / "cache").glob("*.npz")) - set(seeded))
            try:
                pid = int((out_dir / "worker.pid").read_text())
            except (OSError, ValueError):
                pid = None
            if new and pid is not None:
                assert pid != os.getpid()
                os.kill(pid, signal.SIGKILL)
                info.update(pid=pid, cached=new)
                return
            time.sleep(0.02)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread, info


@pytest.fixture(scope="module")
def ray_batch(seqs):
    import ray

    out = seqs["root"] / "out_ray"
    src = seqs["src"]
    # seq_b starts with the object stages and human_observe cached (their keys do not depend on
    # the body fit with sensor depth), then computes human_fit and is killed in the next stage.
    seeded = ("depth", "human_observe", "object_masks", "object_shape", "scale", "object_track", "object_metric")
    _seed_cache(seqs["ref_out"], out / "seq_b", seeded)
    watcher, killed = _kill_after_first_stage(out / "seq_b", seeded)
    console, buf = _console()
    t0 = time.perf_counter()
    rows = run_batch([str(src / n) for n in ("empty_mask", "no_frames", "seq_a", "seq_b")], out,
                     _cfg(engine="ray", retries=1), console=console)
    watcher.join(timeout=1)
    seconds = time.perf_counter() - t0
    workers = {json.loads(line)["pid"] for n in ("seq_a", "seq_b", "empty_mask", "no_frames")
               for line in (out / n / "attempts.jsonl").read_text().splitlines()}
    for _ in range(50):  # the cluster's processes exit within moments of ray.shutdown()
        left = _ray_processes_of_this_session() + sorted(p for p in workers if Path(f"/proc/{p}").exists())
        if not left and not _children(os.getpid()):
            break
        time.sleep(0.1)
    return {"rows": {r["name"]: r for r in rows}, "order": [r["name"] for r in rows], "out": out,
            "killed": killed, "console": buf.getvalue(), "seconds": seconds, "ray_left": ray.is_initialized(),
            "children": _children(os.getpid()), "left": left, "workers": workers}


def test_ray_batch_results_identical_to_run_sequence(seqs, ray_batch):
    rows = ray_batch["rows"]
    assert ray_batch["order"] == ["empty_mask", "no_frames", "seq_a", "seq_b"]
    assert rows["seq_a"]["status"] == "done" and rows["seq_b"]["status"] == "done"
    for name in ("seq_a", "seq_b"):
        _assert_same_result(ray_batch["out"] / name / "result.npz", seqs["ref"])
        row = rows[name]
        assert set(row["stage_seconds"]) >= {"human_observe", "object_track", "joint_opt"}
        assert row["metrics"]  # synthetic sequences have ground truth
    summary = json.loads((ray_batch["out"] / "batch.json").read_text())["sequences"]
    assert [r["status"] for r in summary] == ["failed", "failed", "done", "done"]
    md = (ray_batch["out"] / "batch.md").read_text().splitlines()
    assert md[0].startswith("| name | status | attempts | seconds | human_observe s | human_fit s | depth s |") and "| CD-o (cm) |" in md[0]
    assert md[5].startswith("| seq_b | done | 2 | ") and " (c) | " in md[5]  # cached stages marked
    assert not any(json.loads((ray_batch["out"] / "seq_a" / "run.json").read_text())["stages"][s]["cached"]
                   for s in ("human_observe", "object_track", "joint_opt"))  # seq_a ran in full on Ray


def test_broken_inputs_fail_with_one_sentence_and_are_not_retried(ray_batch):
    rows, out = ray_batch["rows"], ray_batch["out"]
    mask = rows["empty_mask"]
    assert mask["status"] == "failed"
    assert mask["error"].endswith("000000.png is empty; the object must be visible and masked in frame 0.")
    frames = rows["no_frames"]
    assert frames["status"] == "failed"
    assert frames["error"].endswith("no_frames has no colour frames; add rgb.mp4 or a folder rgb/ with "
                                    "000000.png, 000001.png, ...")
    for r in (mask, frames):
        assert "\n" not in r["error"] and r["attempts"] == 1  # deterministic errors: no retry
        assert "InputError" in (out / r["name"] / "error.txt").read_text()  # full traceback kept
    md = (out / "batch.md").read_text()
    assert "Failures:" in md and "- no_frames: " in md and "- empty_mask: " in md


def test_killed_worker_is_retried_and_keeps_finished_stages(ray_batch):
    killed, out = ray_batch["killed"], ray_batch["out"]
    assert killed, "the watcher never saw seq_b compute a stage"
    assert killed["cached"] == ["human_fit"]
    row = ray_batch["rows"]["seq_b"]
    assert row["status"] == "done" and row["attempts"] == 2
    pids = [json.loads(line)["pid"] for line in (out / "seq_b" / "attempts.jsonl").read_text().splitlines()]
    assert pids[0] == killed["pid"] and pids[1] != killed["pid"] and len(pids) == 2
    # Stages finished before the kill were served from the cache by the second attempt.
    stages = json.loads((out / "seq_b" / "run.json").read_text())["stages"]
    assert all(stages[s]["cached"] for s in killed["cached"])
    assert not all(s["cached"] for s in stages.values())
    assert ray_batch["rows"]["seq_a"]["attempts"] == 1


def test_ray_is_shut_down_and_leaves_no_processes(ray_batch):
    assert not ray_batch["ray_left"]
    assert ray_batch["children"] == [] and ray_batch["left"] == []
    assert len(ray_batch["workers"]) >= 2  # the killed worker and at least one other ran tasks


def test_console_reports_progress_across_the_batch(ray_batch):
    text = ray_batch["console"]
    assert "batch: 4 sequences, 0 already finished, 4 to run (ray engine, local cluster, 2 workers)" in text
    for name, status in (("seq_a", "done"), ("seq_b", "done"), ("empty_mask", "failed"), ("no_frames", "failed")):
        assert f"{status} {name} (" in text
    assert "2 attempts" in text
    assert "batch finished: 2 done, 0 skipped, 2 failed" in text


def test_second_invocation_does_no_work(seqs, ray_batch, tmp_path):
    import ray

    out = ray_batch["out"]
    before = {n: (out / n / "result.npz").stat().st_mtime_ns for n in ("seq_a", "seq_b")}
    # The same configuration given another way (per-line overrides instead of batch-wide ones) is the same run.
    manifest = tmp_path / "again.txt"
    manifest.write_text("".join(f"{seqs['src'] / n} {json.dumps(OV)}\n" for n in ("seq_a", "seq_b")))
    console, buf = _console()
    t0 = time.perf_counter()
    rows = run_batch([str(manifest)], out, _cfg(engine="ray", overrides={}), console=console)
    assert time.perf_counter() - t0 < 5.0
    assert [r["status"] for r in rows] == ["skipped", "skipped"]
    assert not ray.is_initialized()  # nothing to run: no cluster started
    assert {n: (out / n / "result.npz").stat().st_mtime_ns for n in before} == before
    assert "2 already finished, 0 to run" in buf.getvalue()
    assert rows[0]["stage_seconds"]["joint_opt"] > 0  # the summary still reports the finished run
    # A changed configuration is not the finished run.
    item = BatchItem("seq_a", seqs["src"] / "seq_a", {"joint_opt": {"n_steps": 21}})
    assert not is_finished(out / "seq_a", run_key(item, _cfg(overrides={})))
    assert is_finished(out / "seq_a", run_key(BatchItem("seq_a", seqs["src"] / "seq_a"), _cfg()))


def test_local_engine_matches_run_sequence(seqs, tmp_path):
    # Everything but the last stage comes from the reference's cache: the local engine computes
    # joint_opt (which makes the poses and meshes of result.npz) in this process.
    from cari4d.run.registry import NAMES as STAGES

    _seed_cache(seqs["ref_out"], tmp_path / "out" / "seq_a", STAGES[:-1])
    manifest = tmp_path / "one.txt"
    manifest.write_text(f"# one sequence, overrides on its line\n{seqs['src'] / 'seq_a'} {json.dumps(OV)}\n")
    run_batch_cli([str(manifest)], tmp_path / "out", engine="local", fast=True, outputs=False)
    _assert_same_result(tmp_path / "out" / "seq_a" / "result.npz", seqs["ref"])
    summary = json.loads((tmp_path / "out" / "batch.json").read_text())["sequences"]
    assert [(r["name"], r["status"], r["attempts"]) for r in summary] == [("seq_a", "done", 1)]
    assert summary[0]["cached"] == list(STAGES[:-1])


def test_local_engine_reports_failure_and_exits_nonzero(seqs, tmp_path):
    with pytest.raises(SystemExit) as exc:
        run_batch_cli([str(seqs["src"] / "no_frames")], tmp_path / "out", engine="local", retries=2)
    assert exc.value.code == 1
    (row,) = json.loads((tmp_path / "out" / "batch.json").read_text())["sequences"]
    assert row["status"] == "failed" and row["attempts"] == 1 and "has no colour frames" in row["error"]


# ------------------------------------------------------------------------------ input parsing
def _fake_seq(path: Path) -> Path:
    path.mkdir(parents=True)
    (path / "camera.json").write_text("{}")
    return path


def test_manifest_lines_paths_overrides_and_comments(tmp_path):
    a = _fake_seq(tmp_path / "data" / "a")
    _fake_seq(tmp_path / "data" / "b c")
    m = tmp_path / "lists" / "m.txt"
    m.parent.mkdir()
    m.write_text(
        "# header comment\n"
        "\n"
        f"{a}   # absolute, trailing comment\n"
        '../data/b c {"joint_opt": {"n_steps": 5}, "object_template": "x#y.obj"}  # spaces in the path\n'
        '  ../data/missing {"refine": {"enabled": false}}\n'
    )
    items = parse_inputs([str(m)])
    assert [(i.name, i.path, i.overrides) for i in items] == [
        ("a", a.resolve(), {}),
        ("b c", (tmp_path / "data" / "b c").resolve(), {"joint_opt": {"n_steps": 5}, "object_template": "x#y.obj"}),
        ("missing", (tmp_path / "data" / "missing").resolve(), {"refine": {"enabled": False}}),
    ]
    assert items[1].source == f"{m}:4"


def test_manifest_errors_name_the_line(tmp_path):
    _fake_seq(tmp_path / "a")
    m = tmp_path / "m.txt"
    m.write_text('a\na {"joint_opt": {"n_steps": 5}\n')
    with pytest.raises(InputError, match=r"m\.txt:2: the overrides after the path are not one JSON object"):
        parse_inputs([str(m)])
    m.write_text('a {"joint_opt": {"n_stepz": 5}}\n')
    with pytest.raises(InputError, match=r"m\.txt:1\.joint_opt: unknown setting 'n_stepz'"):
        run_batch([str(m)], tmp_path / "out", _cfg(engine="local"), console=_console()[0])
    assert not (tmp_path / "out" / "a").exists()  # rejected before anything ran


def test_folders_globs_and_duplicate_names(tmp_path):
    for n in ("s1", "s2", "s3"):
        _fake_seq(tmp_path / "all" / n)
    (tmp_path / "all" / "notes").mkdir()  # not a sequence: ignored inside a folder of sequences
    assert [i.name for i in parse_inputs([str(tmp_path / "all")])] == ["s1", "s2", "s3"]
    assert [i.name for i in parse_inputs([str(tmp_path / "all" / "s[12]")])] == ["s1", "s2"]
    assert [i.name for i in parse_inputs([str(tmp_path / "all" / "s3")])] == ["s3"]
    # An empty folder named explicitly is kept, so that the batch reports it instead of stopping.
    assert [i.name for i in parse_inputs([str(tmp_path / "all" / "notes")])] == ["notes"]
    with pytest.raises(InputError, match="matching sequence folders"):
        parse_inputs([str(tmp_path / "nothing*")])
    _fake_seq(tmp_path / "other" / "s1")
    with pytest.raises(InputError, match="Several inputs are named s1"):
        parse_inputs([str(tmp_path / "all"), str(tmp_path / "other" / "s1")])


def test_unknown_engine_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="Unknown engine 'spark'"):
        run_batch([], tmp_path, BatchConfig(engine="spark"))


def test_local_engine_retries_crashes_but_not_input_errors(tmp_path, monkeypatch):
    from cari4d.apps import batch

    calls = []

    def flaky(item, out_root, cfg):
        batch._start_attempt(Path(out_root) / item.name)
        calls.append(item.name)
        if item.name == "bad":
            raise InputError("The input is bad.")
        if calls.count(item.name) == 1 or item.name == "bug":
            raise RuntimeError("first line\nsecond line")
        return batch.summary_row(item, Path(out_root) / item.name, "done", 0.1)

    monkeypatch.setattr(batch, "process_item", flaky)
    for n in ("ok", "bad", "bug"):
        _fake_seq(tmp_path / "in" / n)
    console, buf = _console()
    rows = run_batch([str(tmp_path / "in")], tmp_path / "out", _cfg(engine="local", retries=2), console=console)
    assert calls == ["bad", "bug", "bug", "bug", "ok", "ok"]
    got = {r["name"]: (r["status"], r["attempts"], r.get("error")) for r in rows}
    assert got == {"ok": ("done", 2, None), "bad": ("failed", 1, "The input is bad."),
                   "bug": ("failed", 3, "RuntimeError: first line (a bug: full traceback in error.txt)")}
    assert "RuntimeError: first line\nsecond line" in (tmp_path / "out" / "bug" / "error.txt").read_text()
    assert "[3/3] done ok (" in buf.getvalue() and "2 attempts" in buf.getvalue()


def test_error_sentences_for_ray_failures():
    import ray.exceptions as rex

    from cari4d.apps.batch import _error_text

    assert _error_text(rex.WorkerCrashedError(), 2).startswith("The worker process died in each of 2 attempt(s)")
    wrapped = rex.RayTaskError("fn", "Traceback ...\nInputError: x", InputError("Frame 3 is missing."))
    assert _error_text(wrapped, 1) == "Frame 3 is missing."
    bug = rex.RayTaskError("fn", "Traceback ...", ZeroDivisionError("division by zero"))
    assert _error_text(bug, 2) == "ZeroDivisionError: division by zero (a bug: full traceback in error.txt)"
