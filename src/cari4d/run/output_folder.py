"""The output folder of a run: checked, created, locked while a run writes into it, and a full
disk reported as such.

Two runs writing one folder would interleave their stage caches and outputs. `claim_output_folder`
holds an exclusive ``flock`` on ``OUT/.cari4d.lock`` for the whole run. The kernel releases that
lock when the process ends however it ends (``kill -9`` included), so a lock file left by a killed
run is simply taken over. The file also names the holder (host, pid, start time) for the message
a second run prints. Where the file system has no ``flock`` (some network and FUSE mounts) the
record alone decides: a holder on this host whose process is gone is taken over; a holder on
another host is assumed alive, and the message says to delete the file if it is not.

Every output is written to a temporary name and renamed (`core.files.atomic_writer`), so a disk that
fills up mid-write leaves the previous file intact; `disk_full_is_reported` turns that error into
one sentence naming the folder.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import socket
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from cari4d.core.errors import InputError

try:
    import fcntl
except ImportError:  # Windows: the record alone decides
    fcntl = None

LOCK_NAME = ".cari4d.lock"
log = logging.getLogger(__name__)


def prepare_output_folder(out: Path) -> Path:
    """``out`` as an existing folder (created with its parents when missing), or an InputError."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is an existing file, not a folder; give a folder path (it is created "
                         "when missing).")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):  # a parent is a file
        raise InputError(f"--out {out} cannot be created because a part of its path is a file; give a folder "
                         "path.") from None
    except OSError as exc:
        raise InputError(f"--out {out} cannot be created ({exc.strerror}); choose a folder you can write to."
                         ) from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise InputError(f"--out {out} is not writable; choose a folder you can write to.")
    return out


def _record() -> dict:
    return {"host": socket.gethostname(), "pid": os.getpid(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}


def _read_record(fd: int) -> dict:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        rec = json.loads(os.read(fd, 4096).decode() or "{}")
    except (OSError, ValueError):
        return {}
    return rec if isinstance(rec, dict) else {}


def _write_record(fd: int) -> None:
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, json.dumps(_record()).encode())


def _holder_text(rec: dict) -> str:
    if not rec.get("pid"):
        return "another cari4d run"
    return f"another cari4d run (pid {rec.get('pid')} on {rec.get('host')}, started {rec.get('started')})"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _record_holder_alive(rec: dict) -> bool:
    """Without flock: whether the run named in the lock file may still be running."""
    try:
        pid = int(rec.get("pid") or 0)
    except (TypeError, ValueError):
        return False
    if pid <= 0:
        return False
    if rec.get("host") != socket.gethostname():
        return True  # no way to look at another host's processes
    return _pid_alive(pid)


def _busy(out: Path, rec: dict, other_host: bool) -> InputError:
    fix = (f"wait for it to finish or choose another --out (if no run is active there, delete {out / LOCK_NAME})"
           if other_host else "wait for it to finish or choose another --out")
    return InputError(f"{out} is in use by {_holder_text(rec)}; {fix}.")


def _flock(fd: int) -> bool | None:
    """True: locked; False: someone holds it; None: this file system cannot flock."""
    if fcntl is None:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as exc:
        if exc.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
            return None
        raise
    return True


def _still_at(fd: int, path: Path) -> bool:
    try:
        return os.fstat(fd).st_ino == os.stat(path).st_ino
    except FileNotFoundError:
        return False


def _open_locked(path: Path, out: Path) -> int:
    """A descriptor of the lock file, holding its lock; the file's previous record is logged when
    it names a run that ended without releasing it."""
    for _ in range(10):  # retried only when a releasing run deletes the file between open and flock
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            got = _flock(fd)
            rec = _read_record(fd)
            if got is False or (got is None and _record_holder_alive(rec)):
                raise _busy(out, rec, other_host=got is None and rec.get("host") != socket.gethostname())
            if got and not _still_at(fd, path):
                os.close(fd)
                continue  # we locked a file that its holder removed on release; lock the new one
            if rec.get("pid"):
                log.warning("%s was left by %s that ended without releasing it; taking it over.", path,
                            _holder_text(rec).removeprefix("another "))
            _write_record(fd)
            return fd
        except BaseException:
            os.close(fd)
            raise
    raise InputError(f"{out} is being locked and released by other cari4d runs in quick succession; retry "
                     "or choose another --out.")


@contextmanager
def claim_output_folder(out: str | Path) -> Iterator[Path]:
    """Check/create ``out`` and hold its lock for the block; a second claim while one is held
    raises an InputError naming the holder."""
    out = prepare_output_folder(Path(out))
    path = out / LOCK_NAME
    try:
        fd = _open_locked(path, out)
    except InputError:
        raise
    except OSError as exc:
        raise InputError(f"The lock file {path} cannot be written ({exc.strerror}); choose a folder you can "
                         "write to as --out.") from None
    try:
        yield out
    finally:
        try:
            path.unlink(missing_ok=True)  # while still holding the lock: the next run creates a fresh file
        except OSError:
            pass
        os.close(fd)


_DISK_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}


@contextmanager
def disk_full_is_reported(out: Path) -> Iterator[None]:
    """Turn "no space left" / "quota exceeded" while writing into ``out`` into an InputError."""
    try:
        yield
    except OSError as exc:
        if exc.errno not in _DISK_FULL:
            raise
        what = "the disk quota is exceeded" if exc.errno != errno.ENOSPC else "the disk is full"
        raise InputError(f"Writing into {out} failed because {what}; free space or choose another --out, then "
                         "rerun (finished stages are cached and files written before are intact).") from None
