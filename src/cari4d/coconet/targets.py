"""Applying CoCoNet's predicted deltas to poses, and the inverse (deltas from a pose to the truth)."""

from __future__ import annotations

import numpy as np
import torch

from cari4d.coconet.model import matrix_to_rot6d, rot6d_to_matrix


def symmetry_rotations(symmetry: str, steps: int = 36) -> np.ndarray:
    """(N, 3, 3) object-frame rotations that leave an object with this declared symmetry unchanged."""
    import roma

    from cari4d.eval.metrics import parse_symmetry

    kind, n, axis = parse_symmetry(symmetry)
    if kind == "none":
        return np.eye(3)[None]
    n = steps if kind == "continuous" else n
    angles = 2 * np.pi * np.arange(n) / n
    return roma.rotvec_to_rotmat(torch.as_tensor(np.outer(angles, axis))).numpy()


def nearest_symmetric_truth(R_true: np.ndarray, R_init: np.ndarray, symmetry: str) -> np.ndarray:
    """(T, 3, 3) the symmetric equivalent R_true @ S of the truth closest to the initial rotation,
    so that the network is never asked to rotate a symmetric object to an indistinguishable pose."""
    from cari4d.geometry.rotations import geodesic_angle

    S = symmetry_rotations(symmetry)
    cands = np.einsum("tij,njk->tnik", R_true, S)  # (T, N, 3, 3)
    err = geodesic_angle(cands, R_init[:, None])
    return cands[np.arange(len(R_true)), err.argmin(1)]


def rotation_delta_6d(R_target: np.ndarray, R_current: np.ndarray) -> np.ndarray:
    """(..., 6) of the left-multiplied delta D with D @ R_current = R_target."""
    D = R_target @ np.swapaxes(R_current, -1, -2)
    return matrix_to_rot6d(torch.as_tensor(D)).numpy()


def apply_rotation_delta(R_current: np.ndarray, delta6d: np.ndarray) -> np.ndarray:
    D = rot6d_to_matrix(torch.as_tensor(delta6d, dtype=torch.float64)).numpy()
    return D @ R_current


def apply_object_deltas(poses: np.ndarray, rot6d: np.ndarray, transl: np.ndarray, half_diameter: float) -> np.ndarray:
    """(T, 4, 4) poses updated by (T, 6) rotation deltas and (T, 3) translations in half-diameters."""
    out = poses.copy()
    out[:, :3, :3] = apply_rotation_delta(poses[:, :3, :3], rot6d)
    out[:, :3, 3] = poses[:, :3, 3] + transl * half_diameter
    return out


def apply_body_pose_delta(body_pose: torch.Tensor, rot6d: torch.Tensor) -> torch.Tensor:
    """(T, P, 3) axis-angle bone rotations left-multiplied by (T, P, 6) deltas."""
    import roma

    R = roma.rotvec_to_rotmat(body_pose)
    D = rot6d_to_matrix(rot6d.to(R.dtype))
    return roma.rotmat_to_rotvec(D @ R)


def body_pose_delta_6d(pose_target: torch.Tensor, pose_current: torch.Tensor) -> torch.Tensor:
    """(T, P, 6) deltas taking (T, P, 3) current bone rotations to the targets."""
    import roma

    Rt = roma.rotvec_to_rotmat(pose_target.double())
    Rc = roma.rotvec_to_rotmat(pose_current.double())
    return matrix_to_rot6d(Rt @ Rc.transpose(-1, -2))
