"""Typed run configuration: one dataclass per stage (defined next to the stage), composed here.

A JSON file (``cari4d run --config cfg.json``) or a manifest line overrides any field by nesting:
``{"joint_opt": {"steps": 500}, "selection": {"iou_threshold": 0.4}}``.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cari4d.coconet.refine import RefineConfig, resolve_checkpoint
from cari4d.core.errors import BackendUnavailable, InputError
from cari4d.eval.metrics import EvalConfig
from cari4d.perception.depth import DepthConfig
from cari4d.perception.mediapipe_pose import MediapipeConfig
from cari4d.perception.builtin_pose import BuiltinPoseConfig
from cari4d.perception.object_shape import ObjectShapeConfig
from cari4d.joint.contacts import ContactConfig
from cari4d.human.alignment import HumanAlignmentConfig as AlignmentConfig
from cari4d.human.fit import HumanFitConfig
from cari4d.object.selection import SelectionConfig
from cari4d.joint.optimization import JointOptConfig
from cari4d.object.scale_search import ScaleSearchConfig


def _checkpoint_digest(cfg: RefineConfig) -> str | None:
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
    body_model: str = "anny"  # "anny" | "smplh"
    human_backend: str = "mediapipe"  # "mediapipe" | "nlf"
    pose_backend: str = "builtin"  # "builtin" | "foundationpose"
    object_template: str | None = None  # path; default: SEQ/object_mesh.* when present, else rgbd
    overlay_stride: int = 1  # every n-th frame in overlay.mp4 and recording.rrd
    # torch threads for a CPU run (None: torch's default, one per core). The stages' tensors are
    # small: on the 2-core machine one thread made the demo's human fit 3.4x and the depth
    # alignment 2.5x faster than two (docs/decisions.md).
    cpu_threads: int | None = 1
    depth: DepthConfig = field(default_factory=DepthConfig)
    human: MediapipeConfig = field(default_factory=MediapipeConfig)
    object_shape: ObjectShapeConfig = field(default_factory=ObjectShapeConfig)
    scale: ScaleSearchConfig = field(default_factory=ScaleSearchConfig)
    pose: BuiltinPoseConfig = field(default_factory=BuiltinPoseConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    human_fit: HumanFitConfig = field(default_factory=HumanFitConfig)
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    contacts: ContactConfig = field(default_factory=ContactConfig)
    joint_opt: JointOptConfig = field(default_factory=JointOptConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def stage_config(self, stage: str) -> dict:
        """The settings that determine a stage's output (its cache key)."""
        common = {"device": self.device, "body_model": self.body_model}
        parts = {
            "human_observe": {"backend": self.human_backend, "cfg": self.human},
            "object_shape": {"template": self.object_template, "cfg": self.object_shape},
            "scale": {"cfg": self.scale, "pose": self.pose, "depth": self.depth},
            "object_track": {"backend": self.pose_backend, "pose": self.pose, "cfg": self.selection,
                             "depth": self.depth},
            "human_fit": {"cfg": self.human_fit},
            "human_align": {"cfg": self.alignment, "depth": self.depth},
            "refine": {"cfg": self.refine},
            "contacts": {"cfg": self.contacts},
            "joint_opt": {"cfg": self.joint_opt},
        }
        if stage == "refine":  # the weights' hash only where it matters (it stats the checkpoint)
            parts["refine"]["weights"] = _checkpoint_digest(self.refine)
        return {**common, **parts[stage]}

    def backends(self) -> dict[str, str]:
        return {"body_model": self.body_model, "human": self.human_backend, "object_pose": self.pose_backend,
                "depth": self.depth.backend, "object_shape": self.object_shape.backend,
                "refine": "coconet" if self.refine.enabled else "off", "device": self.device}


def config_as_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def apply_overrides(obj: Any, overrides: dict, where: str = "config") -> Any:
    """A copy of dataclass `obj` with nested `overrides` applied; unknown names are an InputError."""
    names = {f.name: f for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in overrides.items():
        if key not in names:
            raise InputError(f"{where}: unknown setting {key!r}; known: {', '.join(sorted(names))}.")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            changes[key] = apply_overrides(current, value, f"{where}.{key}")
        else:
            changes[key] = tuple(value) if isinstance(current, tuple) and isinstance(value, list) else value
    return dataclasses.replace(obj, **changes)


def fast_overrides() -> dict:
    """Fewer optimisation steps: for quick looks, the demo and tests."""
    return {
        "human_fit": {"steps": 20, "init_iters": 100},
        "joint_opt": {"n_steps": 300},
    }


def smoke_overrides() -> dict:
    """Minimal work per stage: for checking the machinery (batch tests, batch benchmark), not the method."""
    return {
        "joint_opt": {"n_steps": 10, "n_pen_points": 1000, "n_contact_points": 200},
        "human_fit": {"steps": 10, "init_iters": 10},
        "refine": {"enabled": False},
        "pose": {"n_views": 6, "n_inplane": 2, "roi_size": 32, "icp_refine_top": 2, "num_output": 2,
                 "rgb_refine_top": 1, "icp_iters": 3, "icp_coarse_iters": 1, "model_points": 500,
                 "icp_points": 150, "icp_coarse_points": 60},
        "selection": {"reregister_attempts": 1},
        "scale": {"coarse_n": 5, "top_k": 1, "fine_n": 2, "extra_passes": 0, "mesh_samples": 1000,
                  "max_obs_points": 1000},
    }


def load_config(path: str | Path | None = None, device: str = "cpu", fast: bool = False,
                overrides: dict | None = None) -> RunConfig:
    cfg = RunConfig(device=device)
    if fast:
        cfg = apply_overrides(cfg, fast_overrides(), "fast")
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise InputError(f"Config file {p} does not exist; give a JSON file of overrides.")
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"Config file {p} is not valid JSON ({exc.msg} at line {exc.lineno}).") from None
        cfg = apply_overrides(cfg, data, str(p))
    if overrides:
        cfg = apply_overrides(cfg, overrides, "overrides")
    return cfg
