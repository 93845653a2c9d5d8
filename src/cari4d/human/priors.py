"""The priors of the body fit (and of the depth refit): knee / elbow hinge limits, the shape's
starting point and bounds, and the landmarks shared by both (mediapipe landmarks on the body's joints).

Joint limits: ``body_pose`` rotations are expressed in the canonical axes (x: body's left,
y: down, z: backwards). Knees may only flex so that the shank moves backwards, elbows so that
the forearm moves forwards; the hinge axis is computed from the zero-pose joints, so it holds
for any backend that follows the BodyModel frame convention.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from cari4d.perception.human_pose import MP_LEFT_HIP, MP_LEFT_SHOULDER, MP_RIGHT_HIP, MP_RIGHT_SHOULDER

log = logging.getLogger(__name__)

# mediapipe landmarks of the hinge joints: (name, parent, hinge, child, bend direction in the
# canonical frame: +z backwards for knees, -z forwards for elbows).
_HINGES = (
    ("left_knee", 23, 25, 27, (0.0, 0.0, 1.0)),
    ("right_knee", 24, 26, 28, (0.0, 0.0, 1.0)),
    ("left_elbow", 11, 13, 15, (0.0, 0.0, -1.0)),
    ("right_elbow", 12, 14, 16, (0.0, 0.0, -1.0)),
)
_TORSO = (MP_LEFT_SHOULDER, MP_RIGHT_SHOULDER, MP_LEFT_HIP, MP_RIGHT_HIP)


def mp_joint_index(body_model) -> np.ndarray:
    return np.asarray(body_model.mediapipe_pose_indices(), int)


def landmark_joints(joints, mp_idx: np.ndarray):
    """(T, J, 3) torch joints -> (T, 33, 3) at the mediapipe landmarks (zeros where none)."""
    import torch

    safe = torch.as_tensor(np.where(mp_idx < 0, 0, mp_idx), device=joints.device)
    return joints[:, safe] * torch.as_tensor(mp_idx >= 0, dtype=joints.dtype, device=joints.device)[None, :, None]


def hinge_limit_loss(body_pose, hinge_info, margin: float, w_abd: float, w_twist: float):
    """Penalty on knee/elbow rotations that bend the wrong way or sideways.

    body_pose (T, P, 3); hinge_info = list of (bone index, flex axis (3,), bone axis (3,), min_flex)
    with min_flex <= 0 the flexion (radians, relative to the rest pose) of a straight limb.
    """
    import torch

    loss = body_pose.new_zeros(())
    for bone, flex_axis, bone_axis, min_flex in hinge_info:
        r = body_pose[:, bone]  # (T, 3)
        flex = r @ flex_axis
        twist = r @ bone_axis
        abd = r @ torch.linalg.cross(flex_axis, bone_axis)
        loss = loss + (torch.relu(min_flex - margin - flex) ** 2).mean() + w_abd * (abd**2).mean() \
            + w_twist * (twist**2).mean()
    return loss


def hinge_axes(body_model, zero_joints: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray, float]]:
    """(bone index in body_pose, flexion axis, bone axis, min_flex) of knees and elbows, from the
    zero pose; min_flex = -(rest bend angle), the flexion at which the limb is straight.

    zero_joints (J, 3) at zero orientation. A hinge whose bone is not a ``pose_joint_names``
    entry is skipped (logged).
    """
    mp_idx = mp_joint_index(body_model)
    names = list(body_model.joint_names)
    pose_names = list(body_model.pose_joint_names)
    out = []
    for label, parent, hinge, child, bend in _HINGES:
        jh, jc = mp_idx[hinge], mp_idx[child]
        if jh < 0 or jc < 0 or names[jh] not in pose_names:
            log.info("no hinge limit for %s (bone not optimisable in %s)", label, body_model.name)
            continue
        d = zero_joints[jc] - zero_joints[jh]
        d = d / np.linalg.norm(d)
        b = np.asarray(bend) - np.dot(bend, d) * d  # bend direction perpendicular to the bone
        b /= np.linalg.norm(b)
        # Rotating d about a = d x b moves it towards b.
        a = np.cross(d, b)
        up = zero_joints[jh] - zero_joints[mp_idx[parent]]
        rest_bend = math.acos(float(np.clip(np.dot(up / np.linalg.norm(up), d), -1.0, 1.0)))
        out.append((pose_names.index(names[jh]), a, d, -rest_bend))
    return out


def limb_scale(scale: float) -> np.ndarray:
    """(33,) 3D-landmark weight factors: 1 on the torso (shoulders, hips), ``scale`` elsewhere."""
    f = np.full(33, scale)
    f[list(_TORSO)] = 1.0
    return f


def shape_prior(body_model, cfg) -> tuple[np.ndarray, np.ndarray]:
    """(S,) initial shape and (S, 2) bounds from ``cfg.shape_init`` / ``cfg.shape_bounds`` by name,
    within the model's ``shape_bounds`` (no bounds: +-inf); ``cfg`` a `HumanFitConfig`."""
    names = list(getattr(body_model, "shape_names", []))
    init = body_model.zero_params(1).shape[0].detach().cpu().numpy().astype(np.float64)
    S = init.shape[0]
    own = getattr(body_model, "shape_bounds", None)
    bounds = np.array(own, float) if own is not None else np.tile([-np.inf, np.inf], (S, 1))
    for i, n in enumerate(names[:S]):
        if n in cfg.shape_init:
            init[i] = cfg.shape_init[n]
        if n in cfg.shape_bounds:
            lo, hi = cfg.shape_bounds[n]
            bounds[i] = max(bounds[i, 0], lo), min(bounds[i, 1], hi)
    return np.clip(init, bounds[:, 0], bounds[:, 1]), bounds
