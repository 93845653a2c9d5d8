"""`result.npz`: the result / ground-truth file (schema in docs/formats.md).

Writes are atomic (temporary file + rename) so an interrupted run never leaves a half-written file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cari4d.core.errors import InputError
from cari4d.core.types import HOITrack, HumanTrack, ObjectTrack

SCHEMA_VERSION = 1

REQUIRED_KEYS = (
    "frames", "object_pose", "object_vertices", "object_faces", "human_vertices", "human_faces",
    "human_joints", "joint_names", "contacts", "body_model",
)
_NUMERIC_KEYS = ("frames", "object_pose", "object_vertices", "object_faces", "human_vertices", "human_faces",
                 "human_joints", "contacts")
_OPTIONAL_TRACK_KEYS = {
    "object_visibility": ("object", "visibility"),
    "object_reliable": ("object", "reliable"),
    "object_vertex_colors": ("object", "vertex_colors"),
    "human_detected": ("human", "detected"),
}


def track_to_arrays(track: HOITrack) -> dict[str, np.ndarray]:
    """The result schema as a dict of arrays (what `save_result` writes)."""
    o, h = track.object, track.human
    out: dict[str, np.ndarray] = {
        "schema_version": np.asarray(SCHEMA_VERSION),
        "frames": np.asarray(track.frames, dtype=np.int64),
        "object_pose": np.asarray(o.pose, dtype=np.float64),
        "object_vertices": np.asarray(o.vertices, dtype=np.float64),
        "object_faces": np.asarray(o.faces, dtype=np.int64),
        "object_symmetry": np.asarray(o.symmetry),
        "human_vertices": np.asarray(h.vertices, dtype=np.float32),
        "human_faces": np.asarray(h.faces, dtype=np.int64),
        "human_joints": np.asarray(h.joints, dtype=np.float64),
        "joint_names": np.asarray(list(h.joint_names), dtype=str),
        "contacts": np.asarray(track.contacts, dtype=np.float64),
        "body_model": np.asarray(h.body_model),
    }
    for key, (part, attr) in _OPTIONAL_TRACK_KEYS.items():
        value = getattr(o if part == "object" else h, attr)
        if value is not None:
            out[key] = np.asarray(value)
    for name, value in h.params.items():
        out[f"body_params_{name}"] = np.asarray(value)
    for name, value in track.extras.items():
        if name in out:
            raise ValueError(f"extra key {name!r} collides with a schema key")
        out[name] = np.asarray(value)
    return out


def validate_arrays(d: dict[str, np.ndarray], source: str = "result") -> None:
    """Raise InputError naming the first inconsistency in a result dict."""
    _check_schema_version(d, source)
    missing = [k for k in REQUIRED_KEYS if k not in d]
    if missing:
        raise InputError(f"{source} is missing the keys {missing}; it is not a cari4d result file "
                         "(write it with cari4d.io.results.save_result).")
    for key in _NUMERIC_KEYS:
        if d[key].dtype.kind not in "biuf":
            raise InputError(f"{source}: '{key}' holds {d[key].dtype} values, not numbers; the file is not a "
                             "valid result, regenerate it.")
    if d["frames"].ndim != 1:
        raise InputError(f"{source}: 'frames' has shape {d['frames'].shape}, expected one index per frame; "
                         "regenerate the file.")
    T = d["frames"].shape[0]
    expect = {
        "object_pose": (T, 4, 4), "human_vertices": (T, None, 3), "human_joints": (T, None, 3),
        "contacts": (T, 2), "object_vertices": (None, 3), "object_faces": (None, 3),
        "human_faces": (None, 3),
    }
    for key, shape in expect.items():
        got = d[key].shape
        if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got)):
            want = "x".join("N" if s is None else str(s) for s in shape)
            raise InputError(f"{source}: '{key}' has shape {got}, expected {want} for {T} frames; "
                             "the file is inconsistent, regenerate it.")
    if d["joint_names"].ndim != 1 or d["joint_names"].shape[0] != d["human_joints"].shape[1]:
        raise InputError(f"{source}: {d['joint_names'].shape} joint names for "
                         f"{d['human_joints'].shape[1]} joints; regenerate the file.")


def _check_schema_version(d: dict[str, np.ndarray], source: str) -> None:
    """First of all checks: a newer file may have changed any other key."""
    if "schema_version" not in d:
        return
    v = d["schema_version"]
    if v.shape != () or v.dtype.kind not in "iu":
        raise InputError(f"{source} has a schema_version of {v.dtype} {v.shape}, not an integer; it is not a "
                         "cari4d result file, regenerate it.")
    if int(v) > SCHEMA_VERSION:
        raise InputError(f"{source} has schema version {int(v)}, newer than this cari4d "
                         f"({SCHEMA_VERSION}); upgrade cari4d.")


def save_result(path: str | Path, track: HOITrack) -> Path:
    """Write `track` to `path` (.npz) atomically."""
    path = Path(path)
    arrays = track_to_arrays(track)
    validate_arrays(arrays, str(path))
    from cari4d.core.files import atomic_writer

    with atomic_writer(path) as f:
        np.savez_compressed(f, **arrays)
    return path


def load_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """The validated arrays of a result file."""
    path = Path(path)
    if path.is_dir() and (path / "result.npz").is_file():  # a run's output folder stands for its result
        path = path / "result.npz"
    if path.is_dir():
        raise InputError(f"{path} is a folder, not a result file, and holds no result.npz; give the output "
                         "folder of `cari4d run` or the result file inside it.")
    if not path.is_file():
        raise InputError(f"Result file {path} does not exist; check the path "
                         "(`cari4d run SEQ --out OUT` writes OUT/result.npz).")
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except PermissionError:
        raise InputError(f"{path} cannot be read (permission denied); make it readable (chmod a+r).") from None
    except Exception as exc:  # zip/npy errors of every kind mean the same thing to the user
        raise InputError(f"{path} is not a readable .npz file ({type(exc).__name__}); "
                         "regenerate it.") from None
    validate_arrays(d, str(path))
    return d


def arrays_to_track(d: dict[str, np.ndarray]) -> HOITrack:
    known = set(REQUIRED_KEYS) | set(_OPTIONAL_TRACK_KEYS) | {"schema_version", "object_symmetry"}
    opt = lambda k: d[k] if k in d else None  # noqa: E731
    obj = ObjectTrack(
        vertices=d["object_vertices"], faces=d["object_faces"], pose=d["object_pose"],
        visibility=opt("object_visibility"), reliable=opt("object_reliable"),
        vertex_colors=opt("object_vertex_colors"),
        symmetry=str(d["object_symmetry"]) if "object_symmetry" in d else "none",
    )
    params = {k[len("body_params_"):]: v for k, v in d.items() if k.startswith("body_params_")}
    human = HumanTrack(
        vertices=d["human_vertices"], faces=d["human_faces"], joints=d["human_joints"],
        joint_names=[str(n) for n in d["joint_names"]], body_model=str(d["body_model"]),
        params=params, detected=opt("human_detected"),
    )
    extras = {k: v for k, v in d.items() if k not in known and not k.startswith("body_params_")}
    return HOITrack(frames=d["frames"], object=obj, human=human, contacts=d["contacts"], extras=extras)


def load_result(path: str | Path) -> HOITrack:
    """Read and validate a result (or ground-truth) file."""
    return arrays_to_track(load_arrays(path))
