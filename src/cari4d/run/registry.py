"""The stages of a run, in order: one entry per stage, the only place a stage is named.

Each `Stage` says what the stage runs (a wrapper of `cari4d.run.stages`), which earlier stages it
reads, which sections of `RunConfig` determine its output and what it returns. The runner's order,
the inputs of each cache key (docs/pipeline.md) and the stages of `cari4d run --from` are read from
`STAGES`; a test holds docs/architecture.md's stage table to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from cari4d.run import object_masks, stages


@dataclass(frozen=True)
class Stage:
    name: str
    run: Callable[[Any], Any]  # (RunContext) -> output, cached as cache/<name>.npz
    inputs: tuple[str, ...]  # the earlier stages it reads (their cache keys are part of its own)
    # the RunConfig fields that determine its output, besides the device and the body model
    sections: tuple[str, ...]
    output: str  # what it returns
    summary: str  # one line, for the CLI and the docs


STAGES: tuple[Stage, ...] = (
    Stage("human_observe", stages.human_observe, (), ("human_backend", "human"),
          "HumanObservations", "2D/3D body and hand landmarks and a person mask per frame"),
    Stage("human_fit", stages.human_fit, ("human_observe",), ("human_fit", "temporal"),
          "HumanOutput", "whole-sequence body fit to the landmarks (metric from the world landmarks)"),
    # reads the body fit with the ``body`` source only (`inputs`): a sensor run's object stages
    # must not be recomputed when the body fit's settings change
    Stage("depth", stages.depth, (), ("depth",),
          "DepthOutput", "metric depth: the sequence's own, a monocular estimate, or the body as the ruler"),
    Stage("object_masks", object_masks.object_masks, ("human_observe",), ("prompt", "mask_track"),
          "ObjectMasks", "the object's mask in every frame, from a mask, a box or point prompt, or a proposal"),
    Stage("object_shape", stages.object_shape, ("depth", "object_masks"), ("object_template", "object_shape"),
          "ObjectMesh", "the object template, or a mesh from RGB-D or from the silhouette"),
    Stage("scale", stages.scale, ("object_shape", "depth", "object_masks"), ("pose_backend", "scale", "pose", "metric"),
          "ScaleOutput", "metric scale of a normalised template (provisional without object depth)"),
    Stage("camera_motion", stages.camera_motion, ("human_observe", "depth", "object_masks"), ("camera_motion",),
          "CameraMotion", "the camera's motion relative to frame 0, from the background (still without depth)"),
    Stage("object_track", stages.object_track, ("scale", "human_observe", "depth", "object_masks", "camera_motion"),
          ("pose_backend", "pose", "selection"),
          "SelectionResult", "object pose per frame, chosen among hypotheses through occlusions"),
    Stage("object_metric", stages.object_metric, ("object_track", "scale", "depth"), ("metric",),
          "MetricObject", "the tracked object at metric scale (hands as the ruler without object depth)"),
    Stage("human_align", stages.human_align, ("human_fit", "depth"), ("alignment", "temporal"),
          "HumanOutput", "body aligned to the metric depth (offset and scale)"),
    Stage("refine", stages.refine, ("object_metric", "object_track", "human_align", "human_observe", "depth"),
          ("refine",), "RefineOutput", "CoCoNet's pose correction and contacts (when a checkpoint is there)"),
    Stage("contacts", stages.contacts, ("refine",), ("contacts",),
          "ndarray (T, 2)", "hand contacts: CoCoNet's, else the geometric estimator's"),
    Stage("joint_opt", stages.joint_opt,
          ("refine", "contacts", "human_observe", "object_masks", "object_track", "camera_motion"),
          ("joint_opt",),
          "JointOutput", "contact-aware joint optimisation of body and object"),
)
NAMES: tuple[str, ...] = tuple(s.name for s in STAGES)


def stage(name: str) -> Stage:
    return STAGES[NAMES.index(name)]


def inputs(cfg, name: str) -> tuple[str, ...]:
    """The earlier stages stage ``name`` reads with this configuration (their keys are part of its own)."""
    extra = ("human_fit", "human_observe") if name == "depth" and cfg.depth.backend == "body" else ()
    return stage(name).inputs + extra


def settings(cfg, name: str) -> dict:
    """The settings that determine stage ``name``'s output (part of its cache key)."""
    # the input options change every frame (their size, the intrinsics): part of every key
    out = {"device": cfg.device, "body_model": cfg.body_model, "input": cfg.input}
    out.update({section: getattr(cfg, section) for section in stage(name).sections})
    if name == "refine":  # the weights' hash only where it matters (it stats the checkpoint)
        # imported here: run.config imports every stage's config, torch among them, and the CLI
        # reads this module for `cari4d run --help`
        from cari4d.run.config import checkpoint_digest

        out["weights"] = checkpoint_digest(cfg.refine)
    return out
