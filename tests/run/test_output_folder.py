"""The output folder: checked and created, locked against a second run, taken over from a killed
one, and a full disk reported in one sentence."""

import errno
import json
import logging
import os
import signal
import socket
import subprocess
import sys

import pytest

from cari4d.core.errors import InputError
from cari4d.run import output_folder as of
from cari4d.run.output_folder import LOCK_NAME, claim_output_folder, disk_full_is_reported, prepare_output_folder

HOLD = ("import sys, time\n"
        "from cari4d.run.output_folder import claim_output_folder\n"
        "with claim_output_folder(sys.argv[1]):\n"
        "    print('held', flush=True)\n"
        "    time.sleep(120)\n")


@pytest.fixture
def holder(tmp_path):
    """A separate process holding the lock of tmp_path/out; yields the Popen."""
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()


def test_a_missing_folder_is_created_with_its_parents(tmp_path):
    out = prepare_output_folder(tmp_path / "a" / "b c" / "ü")
    assert out.is_dir()


def test_an_existing_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(InputError, match=r"--out .*/f is an existing file, not a folder; give a folder path"):
        prepare_output_folder(tmp_path / "f")
    with pytest.raises(InputError, match="a part of its path is a file"):
        prepare_output_folder(tmp_path / "f" / "sub")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_folder_that_cannot_be_created_or_written(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(InputError, match="cannot be created .*choose a folder you can write to"):
            prepare_output_folder(ro / "out")
        with pytest.raises(InputError, match="is not writable"):
            prepare_output_folder(ro)
    finally:
        ro.chmod(0o755)


def test_a_second_claim_is_refused_naming_the_holder_and_released_after(tmp_path):
    out = tmp_path / "out"
    with claim_output_folder(out):
        record = json.loads((out / LOCK_NAME).read_text())
        assert record["pid"] == os.getpid() and record["host"] == socket.gethostname()
        with pytest.raises(InputError, match=rf"is in use by another cari4d run \(pid {os.getpid()} on "
                                             rf"{socket.gethostname()}, started .*\); wait for it to finish"):
            with claim_output_folder(out):
                pass
    assert not (out / LOCK_NAME).exists()
    with claim_output_folder(out):
        pass


def test_a_run_in_another_process_holds_the_folder(holder, tmp_path):
    with pytest.raises(InputError, match=f"in use by another cari4d run \\(pid {holder.pid} "):
        with claim_output_folder(tmp_path / "out"):
            pass


def test_the_lock_of_a_killed_run_is_taken_over(holder, tmp_path, caplog):
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    assert (tmp_path / "out" / LOCK_NAME).is_file()  # left behind, naming the dead run
    with caplog.at_level(logging.WARNING), claim_output_folder(tmp_path / "out"):
        assert json.loads((tmp_path / "out" / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert len(caplog.records) == 1
    assert f"left by cari4d run (pid {holder.pid} " in caplog.messages[0]
    assert "taking it over" in caplog.messages[0]


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.mark.parametrize("record, held", [
    ({"host": socket.gethostname(), "pid": os.getpid(), "started": "now"}, True),
    ({"host": "another-node", "pid": 12345, "started": "now"}, True),
    ({"host": socket.gethostname(), "pid": "dead", "started": "now"}, False),
    ({}, False),
])
def test_without_flock_the_record_decides(tmp_path, monkeypatch, record, held):
    """File systems without flock: a live pid on this host or any other host's record holds."""
    monkeypatch.setattr(of, "_flock", lambda fd: None)
    out = tmp_path / "out"
    out.mkdir()
    if record.get("pid") == "dead":
        record = {**record, "pid": _dead_pid()}
    (out / LOCK_NAME).write_text(json.dumps(record))
    if held:
        hint = "delete .*cari4d.lock" if record["host"] == "another-node" else "wait for it to finish or choose"
        with pytest.raises(InputError, match=f"in use by another cari4d run .*{hint}"):
            with claim_output_folder(out):
                pass
    else:
        with claim_output_folder(out):
            assert json.loads((out / LOCK_NAME).read_text())["pid"] == os.getpid()


@pytest.mark.parametrize("code, what", [(errno.ENOSPC, "the disk is full"),
                                        (errno.EDQUOT, "the disk quota is exceeded")])
def test_a_full_disk_is_one_sentence(tmp_path, code, what):
    with pytest.raises(InputError, match=f"Writing into .* failed because {what}; free space or choose another "
                                         "--out, then rerun"):
        with disk_full_is_reported(tmp_path):
            raise OSError(code, os.strerror(code))
    with pytest.raises(PermissionError):  # other errors are not disguised as a full disk
        with disk_full_is_reported(tmp_path):
            raise PermissionError(errno.EACCES, "denied")
