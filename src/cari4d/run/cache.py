"""Per-stage result cache that makes runs resumable, in a format that cannot execute code.

Every stage output is stored as ``cache/<stage>.npz`` together with the key of its inputs (hash
of the stage config, the keys of the stages it depends on, and the input fingerprint). A rerun
loads outputs whose key matches; a changed config or upstream result recomputes that stage and
everything after it. Files are written to a temporary name and renamed, so a killed run leaves
either the old complete file or the new one, never half of one.

The file is a zip (an uncompressed ``.npz``): ``meta.json`` with the format version, the stage,
its key and the output's structure (`cache_codec`), then one ``.npy`` member per array. Output
folders are shared and downloaded, so a cache file is untrusted input: loading reads and checks
``meta.json`` before touching any array, never unpickles, and a file that fails any check is
ignored with one warning line and its stage recomputed (docs/formats.md).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import struct
import zipfile
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.lib import format as npy_format

from cari4d.core.files import atomic_write_bytes, atomic_writer
from cari4d.run import cache_codec

CACHE_FORMAT = 2  # 1: cache/<stage>.pkl (pickle), no longer read
log = logging.getLogger(__name__)


def _setting_value(obj: Any, f: dataclasses.Field) -> Any:
    """A field marked ``metadata={"output": True}`` is something a stage writes into its config
    (its timings), not a setting: keyed by its default value whatever it holds."""
    if f.metadata.get("output"):
        return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
    return getattr(obj, f.name)


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(_setting_value(obj, f)) for f in dataclasses.fields(obj)}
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


def input_fingerprint(folder: Path, extra_files=()) -> str:
    """Cheap identity of an input: names, sizes and modification times of the files of a folder
    (or of a video file), and of ``extra_files`` (a mask or a mesh named on the command line)."""
    h = hashlib.sha256()
    folder = Path(folder)
    files = [folder] if folder.is_file() else sorted(folder.rglob("*"))
    for p in files:
        if p.is_file() and (p == folder or "gt" not in p.relative_to(folder).parts[:1]):
            st = p.stat()
            h.update(f"{p.name if p == folder else p.relative_to(folder)}:{st.st_size}:{int(st.st_mtime)}".encode())
    for p in map(Path, extra_files):
        if p.is_file():
            st = p.stat()
            h.update(f"{p.resolve()}:{st.st_size}:{int(st.st_mtime)}".encode())
    return h.hexdigest()[:16]


class StaleCache(Exception):
    """A cache file that is unreadable or not for this stage, key or version (message: why)."""


def _write_npz(f: IO[bytes], meta: dict, arrays: dict[str, np.ndarray]) -> None:
    # Uncompressed: deflating a long run's person masks (~90 MB) would cost seconds per save, and
    # stored members can be read straight into numpy (see _read_stored_array).
    with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        zf.writestr("meta.json", json.dumps(meta))
        for name, arr in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                npy_format.write_array(member, arr, allow_pickle=False)


def _read_stored_array(f: IO[bytes], info: zipfile.ZipInfo) -> np.ndarray:
    """The array of a stored (uncompressed) ``.npy`` member, read directly from the file.

    Reading through zipfile (``np.load``) copies in small chunks and checks a CRC: up to 1.2x the
    time of unpickling the same masks, the most a resume may cost (benchmarks/bench_cache.py). Here
    the header is parsed with numpy's own safe parser and the data read with one ``np.fromfile``
    (0.4x pickle), after checking that the header's shape matches the member's size
    (so a forged header cannot make us allocate more than the file holds)."""
    f.seek(info.header_offset)
    local = f.read(30)
    if len(local) != 30 or local[:4] != b"PK\x03\x04":
        raise StaleCache(f"the zip entry of {info.filename} is damaged")
    name_len, extra_len = struct.unpack("<HH", local[26:30])
    start = info.header_offset + 30 + name_len + extra_len
    f.seek(start)
    version = npy_format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = npy_format.read_array_header_1_0(f)
    elif version == (2, 0):
        shape, fortran, dtype = npy_format.read_array_header_2_0(f)
    else:
        raise StaleCache(f"{info.filename} has .npy version {version}")
    if dtype.hasobject:
        raise StaleCache(f"{info.filename} holds Python objects")
    count = math.prod(shape)
    if f.tell() - start + count * dtype.itemsize != info.file_size:
        raise StaleCache(f"{info.filename} has a header that does not match its size")
    arr = np.fromfile(f, dtype=dtype, count=count) if count else np.zeros(0, dtype)
    if arr.size != count:
        raise StaleCache(f"{info.filename} is truncated")
    return arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)


def _read_npz(path: Path, stage: str, key: str | None) -> Any:
    """The stage output stored in ``path``; raises StaleCache naming what is wrong."""
    try:
        with open(path, "rb") as f, zipfile.ZipFile(f) as zf:
            meta = json.loads(zf.read("meta.json"))
            if not isinstance(meta, dict):
                raise StaleCache("its meta.json is not an object")
            fmt = meta.get("format")
            if fmt != CACHE_FORMAT:
                raise StaleCache(f"it has cache format {fmt!r} and this cari4d reads format {CACHE_FORMAT}")
            if meta.get("stage") != stage or (key is not None and meta.get("key") != key):
                raise StaleCache("it was computed with other settings, inputs or earlier stages")
            members = {i.filename: i for i in zf.infolist()}

            def array(name: str) -> np.ndarray:
                info = members.get(f"{name}.npy") if isinstance(name, str) else None
                if info is None:
                    raise StaleCache(f"its array {name!r} is missing")
                if info.compress_type == zipfile.ZIP_STORED:
                    return _read_stored_array(f, info)
                with zf.open(info) as member:  # not written by cari4d, but still a plain array
                    return npy_format.read_array(member, allow_pickle=False)

            return cache_codec.decode(meta.get("tree"), array)
    except StaleCache:
        raise
    except cache_codec.CacheDecodeError as exc:
        raise StaleCache(f"it does not match this version's {stage} output ({exc})") from None
    except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile, zipfile.LargeZipFile) as exc:
        # json, zip and npy errors of every kind (ValueError covers JSON and .npy headers)
        raise StaleCache(f"it cannot be read ({type(exc).__name__}: {exc})") from None


class StageCache:
    """Loads and stores stage outputs under ``root``."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self._warned_legacy = False

    def path(self, stage: str) -> Path:
        """The cache file of ``stage`` (its modification time says when the stage finished)."""
        return self.root / f"{stage}.npz"

    def load(self, stage: str, key: str) -> Any | None:
        """The cached output of ``stage`` for ``key``, or None (recompute). A file that exists but
        cannot be used is reported in one warning line."""
        path = self.path(stage)
        if not path.is_file():
            self._warn_legacy(stage)
            return None
        try:
            return _read_npz(path, stage, key)
        except StaleCache as why:
            log.warning("ignoring %s: %s; recomputing %s.", path, why, stage)
            return None

    def read(self, stage: str) -> Any:
        """The cached output of ``stage`` whatever its key, for tools that read a finished run
        (CoCoNet training data); an InputError naming the problem when there is none to read."""
        from cari4d.core.errors import InputError

        path = self.path(stage)
        if not path.is_file():
            raise InputError(f"{path} is missing: run `cari4d run` on this sequence (at least up to the "
                             f"{stage} stage) with this folder as --out first.")
        try:
            return _read_npz(path, stage, None)
        except StaleCache as why:
            raise InputError(f"{path} cannot be used ({why}); rerun `cari4d run` with this folder as "
                             "--out to recompute it.") from None

    def save(self, stage: str, key: str, value: Any) -> None:
        """Store ``value``; raises cache_codec.UncacheableType for a type the cache does not encode."""
        tree, arrays = cache_codec.encode(value)
        meta = {"format": CACHE_FORMAT, "stage": stage, "key": key, "tree": tree}
        with atomic_writer(self.path(stage)) as f:
            _write_npz(f, meta, arrays)

    def _warn_legacy(self, stage: str) -> None:
        legacy = self.root / f"{stage}.pkl"
        if not self._warned_legacy and legacy.is_file():
            self._warned_legacy = True
            log.warning("ignoring the pickle files in %s (an older cari4d's cache, never loaded because a "
                        "pickle can run code); the stages are recomputed, delete them to save space.",
                        self.root)

    def save_record(self, stage: str, record: dict) -> None:
        """Timing of the run that computed a stage, reported again when the stage is served from cache."""
        atomic_write_bytes(self.root / f"{stage}.json", json.dumps(record).encode())

    def load_record(self, stage: str) -> dict:
        try:
            record = json.loads((self.root / f"{stage}.json").read_text())
        except (OSError, ValueError):
            return {}
        return record if isinstance(record, dict) else {}
