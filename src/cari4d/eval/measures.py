"""Per-frame error measures of the evaluation protocol: motion, joints, object rotation, contacts,
penetration. Pure functions on arrays; `cari4d.eval.metrics.evaluate` composes them."""

from __future__ import annotations

import numpy as np

M_TO_CM = 100.0


def acceleration(x: np.ndarray) -> np.ndarray:
    """(T, ..., 3) positions -> (T-2, ..., 3) second differences x[t+1] - 2 x[t] + x[t-1]."""
    return x[2:] - 2.0 * x[1:-1] + x[:-2]


def acceleration_error(pred: np.ndarray, gt: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Per-frame acceleration error in cm/frame^2 of (T, J, 3) or (T, 3) positions (metres).

    Value at t is the mean over points of |a_pred(t) - a_gt(t)|, defined where frames t-1, t, t+1
    are consecutive indices. As in the reference, the first and last frames repeat the value of
    their neighbour (so a frame-pooled mean weights the ends as the reference does); gap frames
    stay NaN.
    """
    p = pred.reshape(len(pred), -1, 3)
    g = gt.reshape(len(gt), -1, 3)
    out = np.full(len(frames), np.nan)
    if len(frames) < 3:
        return out
    err = np.linalg.norm(acceleration(p) - acceleration(g), axis=-1).mean(-1) * M_TO_CM
    f = np.asarray(frames)
    ok = (f[1:-1] - f[:-2] == 1) & (f[2:] - f[1:-1] == 1)
    out[1:-1] = np.where(ok, err, np.nan)
    out[0], out[-1] = out[1], out[-2]
    return out


def joint_errors_cm(pred_joints: np.ndarray, gt_joints: np.ndarray, root: int | None) -> np.ndarray:
    """(T, J, 3), (T, J, 3) -> (T,) mean per-joint position error in cm; with ``root``, each body's
    root joint is subtracted first (the reference's root-relative MPJPE)."""
    p, g = np.asarray(pred_joints, np.float64), np.asarray(gt_joints, np.float64)
    if root is not None:
        p, g = p - p[:, root:root + 1], g - g[:, root:root + 1]
    return np.linalg.norm(p - g, axis=-1).mean(-1) * M_TO_CM


def _axis_vector(axis: str) -> np.ndarray:
    if axis not in ("x", "y", "z"):
        raise ValueError(f"symmetry axis must be x, y or z, got {axis!r}")
    return np.eye(3)["xyz".index(axis)]


def parse_symmetry(symmetry: str) -> tuple[str, int, np.ndarray | None]:
    """``"none"`` | ``"discrete:N:axis"`` | ``"continuous:axis"`` -> (kind, N, axis vector)."""
    parts = (symmetry or "none").split(":")
    if parts[0] == "none":
        return "none", 1, None
    if parts[0] == "continuous" and len(parts) == 2:
        return "continuous", 0, _axis_vector(parts[1])
    if parts[0] == "discrete" and len(parts) == 3 and int(parts[1]) >= 1:
        return "discrete", int(parts[1]), _axis_vector(parts[2])
    raise ValueError(f"object symmetry {symmetry!r} is not 'none', 'discrete:N:axis' or 'continuous:axis'")


def _axis_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(T, 3), (T, 3) unit vectors -> (T,) angle between them in degrees (atan2: exact near 0)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.einsum("ti,ti->t", a, b)))


def _symmetry_group(n: int, axis: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.outer(2 * np.pi * np.arange(n) / n, axis)).as_matrix()  # (N, 3, 3)


def geodesic_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """(..., 3, 3), (..., 3, 3) -> (...) angle of R1^T R2 in degrees, from atan2(sin, cos): accurate
    near 0 and near 180 deg, and numpy-only so that `cari4d eval` does not load torch."""
    M = np.einsum("...ji,...jk->...ik", np.asarray(R1, np.float64), np.asarray(R2, np.float64))
    sin = 0.5 * np.linalg.norm(np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0],
                                         M[..., 1, 0] - M[..., 0, 1]], -1), axis=-1)
    cos = 0.5 * (np.trace(M, axis1=-2, axis2=-1) - 1.0)
    return np.degrees(np.arctan2(sin, cos))


def rotation_error_deg(R_pred: np.ndarray, R_gt: np.ndarray, symmetry: str = "none") -> np.ndarray:
    """(T, 3, 3), (T, 3, 3) -> (T,) geodesic angle in degrees, minimised over the object symmetry.

    Discrete N-fold symmetry about an object axis a: min over k of angle(R_pred, R_gt Rot(a, 2 pi k / N)).
    Continuous symmetry: the angle between the axis directions R_pred a and R_gt a (spin ignored).
    """
    R_pred, R_gt = np.asarray(R_pred, np.float64), np.asarray(R_gt, np.float64)
    kind, n, a = parse_symmetry(symmetry)
    if kind == "continuous":
        return _axis_angle_deg(R_pred @ a, R_gt @ a)
    if kind == "none":
        return geodesic_deg(R_pred, R_gt)
    cand = np.einsum("tij,kjl->tkil", R_gt, _symmetry_group(n, a))
    return geodesic_deg(R_pred[:, None], cand).min(1)


def relative_rotation_error_deg(R_pred: np.ndarray, R_gt: np.ndarray, symmetry: str = "none") -> np.ndarray:
    """(T,) error in degrees of the rotation since frame 0, for a prediction whose object frame is
    its own (no template): angle(R_pred(t) R_pred(0)^T, R_gt(t) R_gt(0)^T), which does not depend on
    either object frame.

    Symmetry (declared in the ground truth's object frame): a discrete group S gives the candidates
    R_gt(t) S_k R_gt(0)^T; a continuous axis a compares the predicted motion of the true frame-0
    axis, R_pred(t) R_pred(0)^T R_gt(0) a, with the true axis R_gt(t) a.
    """
    R_pred, R_gt = np.asarray(R_pred, np.float64), np.asarray(R_gt, np.float64)
    rel_pred = R_pred @ R_pred[0].T
    kind, n, a = parse_symmetry(symmetry)
    if kind == "continuous":
        return _axis_angle_deg(rel_pred @ (R_gt[0] @ a), R_gt @ a)
    group = np.eye(3)[None] if kind == "none" else _symmetry_group(n, a)
    cand = np.einsum("tij,kjl,ml->tkim", R_gt, group, R_gt[0])  # R_gt(t) S_k R_gt(0)^T
    return geodesic_deg(rel_pred[:, None], cand).min(1)


def binary_scores(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Accuracy, precision, recall, F1 of boolean arrays.

    With no predicted (resp. no true) positives precision (resp. recall) is 1 when there is nothing
    to find / nothing claimed wrongly, i.e. when the other count is also zero, else 0.
    """
    pred, gt = np.asarray(pred, bool).ravel(), np.asarray(gt, bool).ravel()
    return scores_from_counts(int(np.sum(pred & gt)), int(np.sum(pred & ~gt)), int(np.sum(~pred & gt)),
                              int(np.sum(~pred & ~gt)))


def scores_from_counts(tp: int, fp: int, fn: int, tn: int) -> dict[str, float]:
    """`binary_scores` from a confusion matrix (so benchmarks can pool the counts of all frames)."""
    total = tp + fp + fn + tn
    acc = (tp + tn) / total if total else float("nan")
    precision = tp / (tp + fp) if tp + fp else (1.0 if fn == 0 else 0.0)
    recall = tp / (tp + fn) if tp + fn else (1.0 if fp == 0 else 0.0)
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"acc": float(acc), "precision": float(precision), "recall": float(recall), "f1": float(f1)}


def contact_counts(pred_contacts: np.ndarray, gt_contacts: np.ndarray, threshold: float = 0.5) -> dict[str, list[int]]:
    """(T, 2), (T, 2) -> {"left" | "right" | "both": [tp, fp, fn, tn]} of the contact labels."""
    p = np.asarray(pred_contacts) > threshold
    g = np.asarray(gt_contacts) > threshold
    out = {}
    for name, sl in (("left", 0), ("right", 1), ("both", slice(None))):
        a, b = p[:, sl], g[:, sl]
        out[name] = [int(np.sum(a & b)), int(np.sum(a & ~b)), int(np.sum(~a & b)), int(np.sum(~a & ~b))]
    return out


def contact_metrics_from_counts(counts: dict[str, list[int]]) -> dict[str, float]:
    """Counts of `contact_counts` -> contact_{acc,precision,recall,f1}_{left,right,both}."""
    return {f"contact_{k}_{side}": v for side, c in counts.items() for k, v in scores_from_counts(*c).items()}


def contact_metrics(pred_contacts: np.ndarray, gt_contacts: np.ndarray, threshold: float = 0.5) -> dict[str, float]:
    """(T, 2), (T, 2) -> contact_{acc,precision,recall,f1}_{left,right,both}."""
    return contact_metrics_from_counts(contact_counts(pred_contacts, gt_contacts, threshold))


def hand_object_contact(hand_points: np.ndarray, object_points: np.ndarray, distance: float) -> np.ndarray:
    """(T, 2, 3) one point per hand, (T, n, 3) object surface samples -> (T, 2) bool: the hand point
    lies within ``distance`` (m) of the samples."""
    # |h - o|^2 expanded: one batched product instead of a (T, 2, n, 3) difference array.
    h, o = np.asarray(hand_points, np.float64), np.asarray(object_points, np.float64)
    d2 = (h * h).sum(-1)[:, :, None] - 2.0 * (h @ o.transpose(0, 2, 1)) + (o * o).sum(-1)[:, None]
    return d2.min(-1) < distance * distance


def penetration_cm(object_points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray,
                   frame_pos: np.ndarray, num_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame (max, mean) depth in cm of object points inside the body and the percentage of
    the points that is inside; NaN at other frames.

    object_points (K, n, 3) and body_vertices (K, V, 3) at the K positions ``frame_pos``.
    The mean is over the inside points, 0 if none is inside.
    """
    from cari4d.geometry.mesh_query import MeshIndex
    from cari4d.geometry.sampling import points_from_barycentric

    pmax, pmean, inside = (np.full(num_frames, np.nan) for _ in range(3))
    index = None
    for k, t in enumerate(frame_pos):
        pts, body = object_points[k], np.asarray(body_vertices[k], np.float64)
        # Points outside the body's bounding box cannot be inside it: skip the SDF query for them.
        near = pts[np.all((pts >= body.min(0)) & (pts <= body.max(0)), axis=1)]
        depth = np.zeros(0)
        if len(near):
            if index is None:
                index = MeshIndex(body, body_faces)
            else:
                index.update(body)  # one BVH for the sequence, refitted to each frame's body
            face, bary, sign = index.query(near)
            sd = sign * np.linalg.norm(near - points_from_barycentric(body, body_faces, face, bary), axis=-1)
            depth = -sd[sd < 0]
        pmax[t] = depth.max() * M_TO_CM if depth.size else 0.0
        pmean[t] = depth.mean() * M_TO_CM if depth.size else 0.0
        inside[t] = 100.0 * depth.size / max(len(pts), 1)
    return pmax, pmean, inside
