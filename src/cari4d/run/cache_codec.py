"""Stage outputs <-> a JSON tree plus named numpy arrays: the stage cache's encoding.

Nothing in a cache file can name code to run: the tree holds JSON values and a few tagged
objects, arrays are plain (never object-dtype) numpy arrays, and the only classes a file can
name are the dataclasses in `CACHEABLE_DATACLASSES`, looked up in that list (a file cannot add
to it). Encoded types:

- ``None``, ``bool``, ``int``, ``float`` (NaN and infinities included), ``str``: JSON values;
- ``list``: a JSON list; ``tuple``: ``{"$": "tuple", "items": [...]}``;
- ``dict`` with ``str`` / ``int`` keys: ``{"$": "dict", "items": [[key, value], ...]}``;
- numpy arrays: ``{"$": "array", "name": "a0"}``, the array stored as ``a0.npy``; object arrays
  holding only strings are stored as unicode arrays with ``"object_str": true``;
- numpy scalars (bool, int, uint, float, str): ``{"$": "scalar", "dtype": ..., "value": ...}``;
- torch tensors: stored as numpy, ``{"$": "tensor", "name": ..., "requires_grad": ...}``,
  decoded on the CPU (the stages move tensors to their device themselves);
- allow-listed dataclasses: ``{"$": "dataclass", "type": "module:Class", "fields": {...}}``.

Any other type fails at save time with `UncacheableType`, so a stage that starts returning a
new type is noticed in the tests instead of being cached in some lossy or unsafe form.
"""

from __future__ import annotations

import dataclasses
import importlib
import sys
from typing import Any, Callable

import numpy as np

# Every dataclass a stage returns (directly or nested). Add a new stage output type here.
CACHEABLE_DATACLASSES = (
    "cari4d.perception.human_pose:HumanObservations",
    "cari4d.perception.object_mesh:ObjectMesh",
    "cari4d.object.selection:SelectionResult",
    "cari4d.run.stages:DepthOutput",
    "cari4d.run.stages:ScaleOutput",
    "cari4d.run.stages:MetricObject",
    "cari4d.run.stages:HumanOutput",
    "cari4d.run.stages:RefineOutput",
    "cari4d.run.stages:JointOutput",
    "cari4d.run.object_masks:ObjectMasks",
    "cari4d.perception.camera_motion:CameraMotion",
)
_SCALAR_KINDS = "biufU"  # numpy scalar kinds whose .item() is a JSON value
# Plain float lists this long (the joint optimisation's loss log: one value per step) travel as
# float64 arrays: exact, and much faster to write and read than JSON number text.
_FLOAT_LIST_MIN = 64


class UncacheableType(TypeError):
    """A stage output holds a type the cache does not encode (a programming error, not a user's)."""


class CacheDecodeError(ValueError):
    """A cache tree that this version cannot turn back into a stage output."""


def type_name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _dataclass_type(name: str) -> type:
    if name not in CACHEABLE_DATACLASSES:
        raise CacheDecodeError(f"type {name!r} is not a cacheable stage output")
    module, _, qualname = name.partition(":")
    try:
        cls = getattr(importlib.import_module(module), qualname)
    except (ImportError, AttributeError) as exc:
        raise CacheDecodeError(f"type {name!r} no longer exists ({exc})") from None
    if not dataclasses.is_dataclass(cls):
        raise CacheDecodeError(f"type {name!r} is not a dataclass")
    return cls


class Encoder:
    """Turns one value into a JSON tree; the arrays it meets collect in ``arrays``."""

    def __init__(self) -> None:
        self.arrays: dict[str, np.ndarray] = {}

    def _array_ref(self, arr: np.ndarray, tag: str = "array", **extra) -> dict:
        name = f"a{len(self.arrays)}"
        self.arrays[name] = arr
        return {"$": tag, "name": name, **extra}

    def encode(self, v: Any, where: str = "output") -> Any:
        t = type(v)
        if v is None or t in (bool, int, float, str):
            return v
        if t is list:
            if len(v) >= _FLOAT_LIST_MIN and all(type(x) is float for x in v):
                return self._array_ref(np.asarray(v, np.float64), tag="float_list")
            return [self.encode(x, f"{where}[{i}]") for i, x in enumerate(v)]
        if t is tuple:
            return {"$": "tuple", "items": [self.encode(x, f"{where}[{i}]") for i, x in enumerate(v)]}
        if t is dict:
            items = []
            for k, x in v.items():
                if type(k) not in (str, int):
                    raise UncacheableType(f"{where} has a key of type {type(k).__name__}; the stage cache "
                                          "encodes dict keys of type str or int only.")
                items.append([k, self.encode(x, f"{where}[{k!r}]")])
            return {"$": "dict", "items": items}
        if isinstance(v, np.ndarray):
            return self._encode_array(v, where)
        if isinstance(v, np.generic) and v.dtype.kind in _SCALAR_KINDS:
            return {"$": "scalar", "dtype": v.dtype.str, "value": v.item()}
        if dataclasses.is_dataclass(v) and not isinstance(v, type) and type_name(t) in CACHEABLE_DATACLASSES:
            fields = {f.name: self.encode(getattr(v, f.name), f"{where}.{f.name}") for f in dataclasses.fields(v)}
            return {"$": "dataclass", "type": type_name(t), "fields": fields}
        torch = sys.modules.get("torch")  # a tensor can only exist once torch is imported
        if torch is not None and isinstance(v, torch.Tensor):
            return self._encode_tensor(v, where)
        raise UncacheableType(f"{where} is a {type_name(t)}, which the stage cache does not encode; add the "
                              "dataclass to CACHEABLE_DATACLASSES in cari4d/run/cache_codec.py or return "
                              "arrays, numbers, strings, lists or dicts.")

    def _encode_array(self, v: np.ndarray, where: str) -> dict:
        if v.dtype.hasobject:
            if v.dtype != object or not all(type(x) is str for x in v.flat):
                raise UncacheableType(f"{where} is a numpy array of {v.dtype} with non-string objects; "
                                      "the stage cache stores object arrays of strings only.")
            return self._array_ref(v.astype(str) if v.size else np.zeros(v.shape, "U1"), object_str=True)
        return self._array_ref(v)

    def _encode_tensor(self, v, where: str) -> dict:
        try:
            arr = v.detach().cpu().numpy()
        except TypeError as exc:  # dtypes numpy lacks (bfloat16, ...)
            raise UncacheableType(f"{where} is a torch tensor of {v.dtype}, which numpy cannot hold ({exc}); "
                                  "convert it to float32 before returning it.") from None
        return self._array_ref(arr, tag="tensor", requires_grad=bool(v.requires_grad))


def encode(value: Any) -> tuple[Any, dict[str, np.ndarray]]:
    """(JSON tree, arrays by name) of a stage output; raises `UncacheableType`."""
    enc = Encoder()
    tree = enc.encode(value)
    return tree, enc.arrays


def decode(tree: Any, array: Callable[[str], np.ndarray]) -> Any:
    """The stage output of ``tree``; ``array(name)`` reads one stored array (called only when needed).

    Raises `CacheDecodeError` for anything this version did not write (unknown tags or types,
    dataclasses whose fields have changed since the file was written)."""
    if tree is None or type(tree) in (bool, int, float, str):
        return tree
    if type(tree) is list:
        return [decode(x, array) for x in tree]
    if type(tree) is not dict:
        raise CacheDecodeError(f"unexpected JSON value of type {type(tree).__name__}")
    try:
        return _decode_tagged(tree, array)
    except (KeyError, TypeError) as exc:
        raise CacheDecodeError(f"malformed {tree.get('$')!r} entry ({type(exc).__name__}: {exc})") from None


def _decode_tagged(tree: dict, array: Callable[[str], np.ndarray]) -> Any:
    tag = tree["$"]
    if tag == "tuple":
        return tuple(decode(x, array) for x in tree["items"])
    if tag == "dict":
        out = {}
        for k, x in tree["items"]:
            if type(k) not in (str, int):
                raise CacheDecodeError(f"dict key of type {type(k).__name__}")
            out[k] = decode(x, array)
        return out
    if tag == "array":
        arr = array(tree["name"])
        return arr.astype(object) if tree.get("object_str") else arr
    if tag == "float_list":
        values = array(tree["name"])
        if values.dtype != np.float64 or values.ndim != 1:
            raise CacheDecodeError(f"float list stored as {values.dtype} {values.shape}")
        return values.tolist()
    if tag == "scalar":
        dtype = np.dtype(tree["dtype"])
        if dtype.kind not in _SCALAR_KINDS:
            raise CacheDecodeError(f"scalar of dtype {dtype}")
        return dtype.type(tree["value"])
    if tag == "tensor":
        import torch

        return torch.from_numpy(array(tree["name"])).requires_grad_(bool(tree["requires_grad"]))
    if tag == "dataclass":
        return _decode_dataclass(tree, array)
    raise CacheDecodeError(f"unknown tag {tag!r}")


def _decode_dataclass(tree: dict, array: Callable[[str], np.ndarray]) -> Any:
    cls = _dataclass_type(tree["type"])
    stored = tree["fields"]
    fields = dataclasses.fields(cls)
    if set(stored) != {f.name for f in fields}:
        raise CacheDecodeError(f"{cls.__name__} has fields {sorted(f.name for f in fields)}, the file "
                               f"{sorted(stored)}")
    values = {f.name: decode(stored[f.name], array) for f in fields}
    obj = cls(**{f.name: values[f.name] for f in fields if f.init})
    for f in fields:
        if not f.init:
            object.__setattr__(obj, f.name, values[f.name])
    return obj
