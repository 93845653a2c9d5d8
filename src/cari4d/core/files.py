"""Files that appear whole or not at all: written to a temporary name beside the target and
renamed into place, so a killed run or a full disk leaves the previous file, never half of one.

Every output of cari4d goes through these (stage cache, result.npz, run.json, scene.glb,
report.html, checkpoints, batch records): a folder on shared storage may be read by another
process at any moment.
"""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Iterator


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def publish(tmp: str, path: Path) -> None:
    """Give a temporary file the permissions of a normally created one and rename it into place."""
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600 files: outputs must stay readable by others
    os.replace(tmp, path)


@contextmanager
def atomic_writer(path: Path) -> Iterator[IO[bytes]]:
    """A binary file that replaces ``path`` when the block ends without an error; on any error
    (a full disk included) the temporary file is removed and ``path`` keeps its old contents."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
        publish(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_writer(path) as f:
        f.write(data)
