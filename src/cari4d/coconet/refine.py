"""CoCoNet inference: one render-and-compare refinement pass over a sequence, plus contacts.

The default checkpoint ships in the package (``cari4d/data/coconet.pt``, trained on synthetic data
by ``cari4d train``; see docs/coconet.md). Without a checkpoint the stage is skipped and contacts
come from the geometric estimator.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cari4d.core.errors import BackendUnavailable

PACKAGED_CHECKPOINT = Path(__file__).resolve().parent.parent / "data" / "coconet.pt"


@dataclass
class RefineConfig:
    enabled: bool = True
    checkpoint: str | None = None  # None: the packaged default when present
    window: int = 32  # frames per temporal window (reference: 96; inference on non-overlapping windows)
    # The shipped checkpoint (m5, docs/coconet.md) predicts contacts well on the pipeline's
    # initialisations (synth-bench F1 0.95), but its pose deltas make CD-c worse there under every
    # alignment (body-pose deltas, one similarity over all frames: 5.83 -> 7.99 cm), so they are off.
    apply_object: bool = False
    apply_body_pose: bool = False
    apply_body_transl: bool = False
    apply_shape: bool = False  # the shape head is trained but off by default (one shared shape)
    use_contacts: bool = True  # CoCoNet's contacts feed the joint optimisation


@dataclass
class SequenceState:
    """Poses that CoCoNet renders and corrects (numpy, camera frame)."""

    body_params: dict  # BodyModel.params_to_numpy output
    object_pose: np.ndarray  # (T, 4, 4)


@dataclass
class RefineResult:
    state: SequenceState
    contacts: np.ndarray | None  # (T, 2) probabilities, None when skipped
    applied: bool
    checkpoint: str | None = None


def resolve_checkpoint(cfg: RefineConfig) -> Path | None:
    if cfg.checkpoint:
        p = Path(cfg.checkpoint)
        if not p.is_file():
            raise BackendUnavailable(f"CoCoNet checkpoint {p} does not exist; train one with `cari4d train` "
                                     "or leave refine.checkpoint unset for the packaged model.")
        return p
    return PACKAGED_CHECKPOINT if PACKAGED_CHECKPOINT.is_file() else None


def load_coconet(path: Path, device: str = "cpu"):
    import torch

    from cari4d.coconet.model import CoCoNet, CoCoNetConfig

    # weights_only: a checkpoint named in a shared config must not be able to run code; ours hold
    # only tensors and plain data (dicts, lists, numbers, strings).
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # corrupt, truncated, or a pickle of arbitrary objects
        raise BackendUnavailable(f"CoCoNet checkpoint {path} cannot be loaded ({type(exc).__name__}); it must be "
                                 "a checkpoint written by `cari4d train` (tensors and plain data only), so "
                                 "retrain it or leave refine.checkpoint unset for the packaged model.") from None
    if not isinstance(ckpt, dict) or not {"model", "config"} <= set(ckpt):
        raise BackendUnavailable(f"CoCoNet checkpoint {path} has no 'model' and 'config' entries; give a "
                                 "checkpoint written by `cari4d train`.")
    # checkpoints written before the early-fusion encoder lack these entries: late fusion, pooled LayerNorm
    model = CoCoNet(CoCoNetConfig(**{"fusion": "late", "pool_norm": True, **ckpt["config"]}))
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval(), ckpt


def frame_inputs(camera, frame, human_mask, body_vertices, body_faces, body_colors, obj_vertices_cam,
                 obj_faces, centre, diameter, size):
    """(observed, rendered) (8, S, S) each for one frame; the crop covers masks and current renders."""
    from cari4d.coconet.inputs import observed_input, rendered_input, roi_from_points, square_roi

    roi = square_roi([human_mask, frame.object_mask])
    if roi is None:
        roi = roi_from_points(camera, np.concatenate([body_vertices, obj_vertices_cam]))
    obs = observed_input(camera, roi, size, frame.rgb, frame.depth, human_mask, frame.object_mask, centre, diameter)
    ren = rendered_input(camera, roi, size, body_vertices, body_faces, body_colors, obj_vertices_cam, obj_faces,
                         centre, diameter)
    return obs, ren


def body_diameter(vertices0: np.ndarray) -> float:
    """Extent of the body (longest bounding-box side) in metres, the unit of CoCoNet's translations."""
    return float((vertices0.max(0) - vertices0.min(0)).max())


def refine_sequence(model, frames, camera, body_model, state: SequenceState, obj_vertices, obj_faces,
                    human_masks, cfg: RefineConfig, progress=None) -> RefineResult:
    """Run CoCoNet over non-overlapping windows and apply its deltas (see `cari4d.coconet.targets`)."""
    import torch

    from cari4d.coconet.targets import apply_body_pose_delta, apply_object_deltas

    params = body_model.params_from_numpy(state.body_params)
    T = params.num_frames
    size = model.cfg.crop
    with torch.no_grad():
        verts = body_model.forward(params, vertices=True).vertices.cpu().numpy()
    diameter = body_diameter(verts[0])
    colors = body_model.part_colors()
    transl = params.transl.detach().cpu().numpy()
    poses = state.object_pose.copy()
    obj_cam = np.einsum("tij,vj->tvi", poses[:, :3, :3], obj_vertices) + poses[:, None, :3, 3]
    new_poses = poses.copy()
    body_pose = params.body_pose.detach().clone()
    new_transl = params.transl.detach().clone()
    contacts = np.zeros((T, 2))
    for w0 in range(0, T, cfg.window):
        idx = np.arange(w0, min(T, w0 + cfg.window))
        obs, ren = zip(*(frame_inputs(camera, frames[t], human_masks[t], verts[t], body_model.faces, colors,
                                      obj_cam[t], obj_faces, transl[t], diameter, size) for t in idx))
        with torch.no_grad():
            out = model(torch.from_numpy(np.stack(obs))[None], torch.from_numpy(np.stack(ren))[None])
        out = {k: v[0].double().numpy() for k, v in out.items()}
        contacts[idx] = 1.0 / (1.0 + np.exp(-out["contact_logits"]))
        if cfg.apply_object:
            new_poses[idx] = apply_object_deltas(poses[idx], out["obj_rot6d"], out["obj_transl"], diameter / 2)
        if cfg.apply_body_transl:
            new_transl[idx] += torch.from_numpy(out["body_transl"] * diameter / 2).to(new_transl)
        if cfg.apply_body_pose and out["body_rot6d"].shape[1] == body_pose.shape[1]:
            body_pose[idx] = apply_body_pose_delta(body_pose[idx].double(), torch.from_numpy(out["body_rot6d"])).to(body_pose)
        if progress is not None:
            progress(int(idx[-1]) + 1, T)
    params.body_pose, params.transl = body_pose, new_transl
    new_state = SequenceState(body_model.params_to_numpy(params.detach()), new_poses)
    return RefineResult(new_state, contacts, applied=True)
