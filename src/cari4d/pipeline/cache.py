"""Per-stage result cache that makes runs resumable.

Every stage output is stored as ``cache/<stage>.pkl`` together with the key of its inputs (hash
of the stage config, the keys of the stages it depends on, and the input fingerprint). A rerun
loads outputs whose key matches; a changed config or upstream result recomputes that stage and
everything after it. Files are written to a temporary name and renamed, so a killed run leaves
either the old complete file or the new one, never half of one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any

CACHE_FORMAT = 1


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return repr(obj)


def stage_key(stage: str, config: Any, upstream: list[str], fingerprint: str) -> str:
    """Hash identifying a stage's inputs."""
    payload = json.dumps([CACHE_FORMAT, stage, _jsonable(config), upstream, fingerprint], sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def input_fingerprint(folder: Path) -> str:
    """Cheap identity of an input folder: names, sizes and modification times of its files."""
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file() and "gt" not in p.relative_to(folder).parts[:1]:
            st = p.stat()
            h.update(f"{p.relative_to(folder)}:{st.st_size}:{int(st.st_mtime)}".encode())
    return h.hexdigest()[:16]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def publish(tmp: str, path: Path) -> None:
    """Give a temporary file the permissions of a normally created one and rename it into place."""
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600 files: outputs must stay readable by others
    os.replace(tmp, path)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        publish(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


class StageCache:
    """Loads and stores stage outputs under ``root``."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def _path(self, stage: str) -> Path:
        return self.root / f"{stage}.pkl"

    def load(self, stage: str, key: str) -> Any | None:
        path = self._path(stage)
        if not path.is_file():
            return None
        try:
            with open(path, "rb") as f:
                stored_key, value = pickle.load(f)
        except Exception:  # a cache file from an older version or a foreign write: recompute
            return None
        return value if stored_key == key else None

    def save(self, stage: str, key: str, value: Any) -> None:
        atomic_write_bytes(self._path(stage), pickle.dumps((key, value), protocol=pickle.HIGHEST_PROTOCOL))

    def save_record(self, stage: str, record: dict) -> None:
        """Timing of the run that computed a stage, reported again when the stage is served from cache."""
        atomic_write_bytes(self.root / f"{stage}.json", json.dumps(record).encode())

    def load_record(self, stage: str) -> dict:
        try:
            return json.loads((self.root / f"{stage}.json").read_text())
        except (OSError, json.JSONDecodeError):
            return {}

    def invalidate(self, stage: str) -> None:
        self._path(stage).unlink(missing_ok=True)
