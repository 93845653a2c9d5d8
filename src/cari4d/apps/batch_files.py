"""The files a batch task writes beside the runner's in each sequence's folder (docs/batch.md), and
how the driver reads them: it knows what the tasks do only from these files.
"""

from __future__ import annotations

import json
from pathlib import Path

DONE_FILE = "batch_done.json"
ATTEMPTS_FILE = "attempts.jsonl"
PID_FILE = "worker.pid"
ERROR_FILE = "error.txt"


def read_attempts(out_dir: Path, since: float) -> list[dict]:
    """The attempts recorded in ``out_dir`` that started at or after ``since``."""
    try:
        lines = (out_dir / ATTEMPTS_FILE).read_text().splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        try:
            a = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by a killed worker
            continue
        if a.get("started", 0) >= since:
            out.append(a)
    return out


def mtime(p: Path) -> float:
    try:
        return p.stat().st_mtime
    except OSError:
        return -1.0
