"""Typed run configuration: one dataclass per stage (defined next to the stage), composed here.

A JSON file (``cari4d run --config cfg.json``), ``--set joint_opt.n_steps=500`` or a manifest line
overrides any field by nesting: ``{"joint_opt": {"n_steps": 500}, "selection": {"iou_threshold": 0.4}}``
(`apply_overrides`). The named configurations (default, fast, smoke), `load_config` and the
``--set`` parser are in `cari4d.run.recipes`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

from cari4d.coconet.refine import RefineConfig, resolve_checkpoint
from cari4d.core.errors import BackendUnavailable, InputError
from cari4d.eval.metrics import EvalConfig
from cari4d.perception.camera_motion import CameraMotionConfig
from cari4d.perception.depth import DepthConfig
from cari4d.perception.mediapipe_pose import MediapipeConfig
from cari4d.perception.builtin_pose import BuiltinPoseConfig
from cari4d.perception.object_shape import ObjectShapeConfig
from cari4d.joint.contacts import ContactConfig
from cari4d.human.alignment import HumanAlignmentConfig as AlignmentConfig
from cari4d.human.temporal import TemporalConfig
from cari4d.human.fit import HumanFitConfig
from cari4d.object.selection import SelectionConfig
from cari4d.joint.optimization import JointOptConfig
from cari4d.object.scale_search import ScaleSearchConfig
from cari4d.object.metric_anchor import MetricAnchorConfig
from cari4d.object.mask_track import MaskTrackConfig
from cari4d.object.prompt import PromptConfig
from cari4d.io.input_options import InputOptions
from cari4d.run.windows import WindowConfig


def checkpoint_digest(cfg: RefineConfig) -> str | None:
    """Content hash of the CoCoNet weights the refine stage would load: replacing the packaged
    checkpoint (a new release, a `cari4d train` copied over it) must invalidate cached refine stages."""
    if not cfg.enabled:
        return None
    try:
        path = resolve_checkpoint(cfg)
    except BackendUnavailable:  # a missing checkpoint is reported by the stage itself, with its fix
        return None
    if path is None:
        return None
    st = path.stat()
    return _file_sha256(str(path), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=8)
def _file_sha256(path: str, size: int, mtime_ns: int) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


@dataclass
class RunConfig:
    device: str = "cpu"
    body_model: Literal["anny", "smplh"] = "anny"
    human_backend: Literal["mediapipe", "nlf"] = "mediapipe"
    pose_backend: Literal["builtin", "foundationpose"] = "builtin"
    object_template: str | None = None  # path; default: SEQ/object_mesh.* when present, else rgbd
    overlay_stride: int = 1  # every n-th frame in overlay.mp4 and recording.rrd
    rrd_depth: bool = False  # recording.rrd also holds each frame's depth map (most of its size)
    # torch threads for a CPU run (None: torch's default, one per core). The stages' tensors are
    # small: on the 2-core machine one thread made the demo's human fit 3.4x and the depth
    # alignment 2.5x faster than two (docs/decisions.md).
    cpu_threads: int | None = 1
    input: InputOptions = field(default_factory=InputOptions)  # frame size, intrinsics, frame-0 mask
    depth: DepthConfig = field(default_factory=DepthConfig)
    metric: MetricAnchorConfig = field(default_factory=MetricAnchorConfig)
    prompt: PromptConfig = field(default_factory=PromptConfig)  # --object-box/--object-point, the proposal
    mask_track: MaskTrackConfig = field(default_factory=MaskTrackConfig)  # later frames' object masks
    human: MediapipeConfig = field(default_factory=MediapipeConfig)
    object_shape: ObjectShapeConfig = field(default_factory=ObjectShapeConfig)
    scale: ScaleSearchConfig = field(default_factory=ScaleSearchConfig)
    pose: BuiltinPoseConfig = field(default_factory=BuiltinPoseConfig)
    camera_motion: CameraMotionConfig = field(default_factory=CameraMotionConfig)  # the camera's own motion
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    human_fit: HumanFitConfig = field(default_factory=HumanFitConfig)
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    temporal: TemporalConfig = field(default_factory=TemporalConfig)  # the body's motion over time
    refine: RefineConfig = field(default_factory=RefineConfig)
    contacts: ContactConfig = field(default_factory=ContactConfig)
    joint_opt: JointOptConfig = field(default_factory=JointOptConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    windows: WindowConfig = field(default_factory=WindowConfig)  # long videos in windows (bounded memory)

    def backends(self) -> dict[str, str]:
        return {"body_model": self.body_model, "human": self.human_backend, "object_pose": self.pose_backend,
                "depth": self.depth.backend, "object_shape": self.object_shape.backend,
                "refine": "coconet" if self.refine.enabled else "off", "device": self.device}


def config_as_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def choices(cls: type, name: str) -> tuple | None:
    """The values a ``Literal[...]`` field of dataclass ``cls`` allows (None for other fields)."""
    hint = get_type_hints(cls).get(name)
    return get_args(hint) if get_origin(hint) is Literal else None


def _setting(where: str, key: str) -> str:
    """``key`` inside ``where``: ``config.joint_opt``, or after a flag ``--set joint_opt``."""
    return f"{where} {key}" if where.startswith("--") and " " not in where else f"{where}.{key}"


def _wrong_kind(current: Any, value: Any) -> bool:
    """Whether ``value`` cannot replace a true/false, integer or number field's ``current`` value
    (``true`` is not a step count, ``0.5`` not an integer; an integer is a number)."""
    if isinstance(current, bool):
        return not isinstance(value, bool)
    if isinstance(current, int):
        return isinstance(value, bool) or not isinstance(value, int)
    if isinstance(current, float):
        return isinstance(value, bool) or not isinstance(value, (int, float))
    return False


def apply_overrides(obj: Any, overrides: dict, where: str = "config") -> Any:
    """A copy of dataclass `obj` with nested `overrides` applied; an unknown name, or a value that a
    ``Literal`` field does not allow, is an InputError. ``where`` starts the message: a file, or a
    flag (``--set``)."""
    names = {f.name: f for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in overrides.items():
        if key not in names:
            raise InputError(f"{where}: unknown setting {key!r}; known: {', '.join(sorted(names))}.")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise InputError(f"{_setting(where, key)} is a group of settings, not one value; set one "
                                 f"inside it: {', '.join(sorted(f.name for f in dataclasses.fields(current)))}.")
            changes[key] = apply_overrides(current, value, _setting(where, key))
            continue
        if _wrong_kind(current, value):
            kind = {bool: "true or false", int: "an integer"}.get(type(current), "a number")
            raise InputError(f"{_setting(where, key)}: {value!r} is not {kind} (now {current!r}).")
        allowed = choices(type(obj), key)
        if allowed is not None and value not in allowed:
            raise InputError(f"{_setting(where, key)}: {value!r} is not one of {', '.join(map(repr, allowed))}.")
        changes[key] = tuple(value) if isinstance(current, tuple) and isinstance(value, list) else value
    return dataclasses.replace(obj, **changes)
