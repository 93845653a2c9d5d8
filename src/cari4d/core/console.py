"""What third-party native code writes to the console, and ``cari4d -v`` to see it.

mediapipe (glog/absl, TensorFlow Lite) and warp's native layer write their notices with C++ code
straight to file descriptor 2, some before logging is initialised and some from the graphs'
own threads: neither Python's ``sys.stderr`` nor ``GLOG_minloglevel`` reaches them.
`quiet_native_stderr` points fd 2 at /dev/null for a block and gives Python's ``sys.stderr`` a
stream on the real stderr for that block, so our own messages, Python warnings and log records
still show; a traceback raised in the block is printed after fd 2 is back (docs/decisions.md).

The verbose switch is the environment variable ``CARI4D_VERBOSE`` (``cari4d -v`` sets it), so
that the processes a command starts inherit it.
"""

from __future__ import annotations

import io
import os
import sys
from contextlib import contextmanager

VERBOSE_ENV = "CARI4D_VERBOSE"


def set_verbose(on: bool = True) -> None:
    """Show (True) or hide (False) the native libraries' console output in this process and the
    processes it starts."""
    if on:
        os.environ[VERBOSE_ENV] = "1"
    else:
        os.environ.pop(VERBOSE_ENV, None)


def verbose() -> bool:
    return os.environ.get(VERBOSE_ENV, "").strip().lower() not in ("", "0", "false", "no")


def _python_stream_on(fd: int):
    """A text stream writing to ``fd`` like ``sys.stderr`` (line-buffered, same encoding), or None
    when ``sys.stderr`` is not the process's fd 2 (pytest's capture, rich's proxy, a notebook):
    then Python's writes do not go through fd 2 and need no detour."""
    current = sys.stderr
    if not isinstance(current, io.TextIOWrapper):
        return None
    try:
        if current.fileno() != 2:
            return None
    except (OSError, ValueError):
        return None
    # its own descriptor, closed with the stream: a writer that kept it past the block gets an
    # error, never a write into whatever file reuses the number
    raw = io.FileIO(os.dup(fd), "w", closefd=True)
    return io.TextIOWrapper(raw, encoding=current.encoding, errors=current.errors or "backslashreplace",
                            line_buffering=True, write_through=True)


@contextmanager
def quiet_native_stderr(enabled: bool | None = None):
    """Discard what native code writes to fd 2 during the block (``enabled`` None: unless
    `verbose`); Python's ``sys.stderr`` keeps writing to the real stderr. fd 2 and ``sys.stderr``
    are restored when the block ends, by an exception too. Nested blocks are fine."""
    if enabled is None:
        enabled = not verbose()
    if not enabled:
        yield
        return
    for stream in (sys.stderr, sys.__stderr__):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):
            pass
    try:
        saved = os.dup(2)
    except OSError:  # no fd 2 at all (a daemon): nothing to quiet
        saved = None
    if saved is None:
        yield
        return
    before, python_stream = sys.stderr, None
    try:
        python_stream = _python_stream_on(saved)
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, 2)
        finally:
            os.close(null)
        if python_stream is not None:
            sys.stderr = python_stream
        yield
    finally:
        if python_stream is not None:
            if sys.stderr is python_stream:
                sys.stderr = before
            python_stream.close()
        os.dup2(saved, 2)
        os.close(saved)
