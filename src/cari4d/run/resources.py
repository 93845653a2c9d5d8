"""Wall time and peak memory of a stage (Linux /proc; elsewhere peak memory is reported as None)."""

from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path

_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def peak_rss_mb() -> float | None:
    """Peak resident memory of this process since start or since the last `reset_peak`."""
    try:
        for line in _STATUS.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def reset_peak() -> None:
    # Writing 5 resets the kernel's high-water mark so that each stage reports its own peak.
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        pass


@contextmanager
def measure(record: dict):
    """Fill record['seconds'] (wall), record['cpu_seconds'] (this process, all threads) and
    record['peak_rss_mb'] for the enclosed block. CPU time is what a busy shared machine does not
    inflate: compare it with the wall time to see how much of a run was waiting for a core."""
    reset_peak()
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        yield record
    finally:
        record["seconds"] = round(time.perf_counter() - t0, 3)
        record["cpu_seconds"] = round(time.process_time() - c0, 3)
        record["peak_rss_mb"] = peak_rss_mb()
