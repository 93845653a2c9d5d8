"""`result.npz` written array by array, each array in pieces: a long video's result is stitched
from its windows (run/windows.py) without ever holding a (T, V, 3) array in memory.

The file is what `numpy.savez_compressed` writes (one deflated ``KEY.npy`` member per key), so
`cari4d.io.results.load_result` and plain ``numpy.load`` read it; it is written to a temporary
name and renamed, like every result.
"""

from __future__ import annotations

import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from numpy.lib import format as npy


class ResultStream:
    """``with ResultStream(path) as out: out.write(key, array); with out.member(key, shape, dtype) as
    put: put(chunk) ...`` (chunks along the first axis, in order, filling ``shape`` exactly)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._writer = None
        self._zip: zipfile.ZipFile | None = None

    def __enter__(self) -> "ResultStream":
        from cari4d.core.files import atomic_writer

        self._writer = atomic_writer(self.path)
        self._zip = zipfile.ZipFile(self._writer.__enter__(), "w", zipfile.ZIP_DEFLATED, allowZip64=True)
        return self

    def __exit__(self, *exc):
        self._zip.close()
        return self._writer.__exit__(*exc)

    def write(self, key: str, array) -> None:
        array = np.asarray(array)
        with self.member(key, array.shape, array.dtype) as put:
            put(array.reshape((-1,) + array.shape[1:]) if array.ndim else array.reshape(1))

    @contextmanager
    def member(self, key: str, shape: tuple, dtype):
        dtype = np.dtype(dtype)
        shape = tuple(int(s) for s in shape)
        with self._zip.open(f"{key}.npy", "w", force_zip64=True) as f:
            npy.write_array_header_2_0(f, {"descr": npy.dtype_to_descr(dtype), "fortran_order": False,
                                           "shape": shape})
            rows, total = 0, shape[0] if shape else 1  # a 0-d array is one row of nothing

            def put(chunk) -> None:
                nonlocal rows
                chunk = np.ascontiguousarray(chunk, dtype=dtype)
                if chunk.shape[1:] != shape[1:] or rows + len(chunk) > total:
                    raise ValueError(f"{key}: a piece of shape {chunk.shape} does not fit {shape} after {rows} rows")
                f.write(chunk.tobytes())
                rows += len(chunk)

            yield put
            if rows != total:
                raise ValueError(f"{key}: {rows} of {total} rows written")
