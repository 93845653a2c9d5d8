"""The starting point of the body fit (docs/method.md §3): per-frame root orientation from a rigid
registration of the model's torso landmarks to the 3D world landmarks, turned 180 deg where it
contradicts the 2D left/right order; depth of the hip centre from the 2D size of the torso
(z = f * torso_3d / torso_px), then refined by the linear least-squares translation that best
reprojects all confident root-relative landmarks.
"""

from __future__ import annotations

import logging

import numpy as np

from cari4d.core.types import Camera
from cari4d.human.priors import _TORSO, landmark_joints, limb_scale, shape_prior
from cari4d.perception.human_pose import (
    MP_LEFT_HIP,
    MP_LEFT_SHOULDER,
    MP_RIGHT_HIP,
    MP_RIGHT_SHOULDER,
    HumanObservations,
)

log = logging.getLogger(__name__)


def initial_params(obs: HumanObservations, camera: Camera, body_model, cfg, mp_idx: np.ndarray,
                   valid: np.ndarray, w2: np.ndarray, w3: np.ndarray, dev):
    """The fit's starting point: (BodyParams (T frames), zero-pose joints (J, 3), the 3D weights
    with the limb factor, shape bounds (S, 2)). Orientation from the torso landmarks (turned to
    the 2D left/right order when ``cfg.flip_from_2d``), translation from the 2D torso size."""
    import roma
    import torch

    T = obs.num_frames
    params = body_model.zero_params(T).to(device=dev, dtype=torch.float32)
    with torch.no_grad():
        zero = body_model.forward(body_model.zero_params(1).to(device=dev), vertices=False).joints[0]
        zero_lm = landmark_joints(zero[None], mp_idx)[0].cpu().numpy().astype(np.float64)
    hip0 = 0.5 * (zero_lm[MP_LEFT_HIP] + zero_lm[MP_RIGHT_HIP])
    canon = zero_lm - hip0
    rel3d = obs.pose3d.astype(np.float64)
    R0 = _root_orient_init(canon, rel3d, np.maximum(w3, 1e-3 * valid[None]))
    H = translation_init(obs, camera, rel3d, np.maximum(w2, 1e-3 * valid[None]) * valid[None])
    if cfg.flip_from_2d:
        R0, flipped = flip_to_2d_order(R0, H, obs, camera, cfg.flip_min_px)
        if flipped.any():
            log.info("initial orientation turned to the 2D left/right order in %d frames", int(flipped.sum()))
    w3 = w3 * limb_scale(cfg.w_3d_limb_scale)[None]
    shape_init, bounds = shape_prior(body_model, cfg)
    params.shape = torch.as_tensor(shape_init, dtype=params.shape.dtype, device=dev)[None].clone()
    with torch.no_grad():
        Rt = torch.as_tensor(R0, dtype=torch.float32, device=dev)
        params.global_orient.copy_(roma.rotmat_to_rotvec(Rt))
        # X = R X_canonical + transl (root at the canonical origin), so hip = R hip0 + transl.
        transl = torch.as_tensor(H, dtype=torch.float32, device=dev) - torch.einsum(
            "tij,j->ti", Rt, torch.as_tensor(hip0, dtype=torch.float32, device=dev))
        params.transl.copy_(transl)
    return params, zero, w3, bounds


def _root_orient_init(canon: np.ndarray, obs3d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotations taking canonical hip-centred landmarks (33, 3) onto obs3d (T, 33, 3)."""
    import roma
    import torch

    sel = list(_TORSO)  # limb landmarks depend on the unknown limb pose
    x = torch.as_tensor(canon[sel], dtype=torch.float64)[None].expand(obs3d.shape[0], -1, -1)
    y = torch.as_tensor(obs3d[:, sel], dtype=torch.float64)
    ww = torch.as_tensor(w[:, sel], dtype=torch.float64) + 1e-6
    R, _ = roma.rigid_points_registration(x, y, weights=ww)
    return R.numpy()


def flip_to_2d_order(R: np.ndarray, hip: np.ndarray, obs: HumanObservations, camera: Camera,
                     min_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Turn frames whose orientation contradicts the 2D left/right order by 180 deg about the body's
    vertical axis.

    R (T, 3, 3) initial orientations (canonical x = the body's left), hip (T, 3) hip-centre
    positions. A body facing the camera shows its left shoulder and hip on the image's right
    (+u); the sign of the 2D left-minus-right width (shoulders + hips, confident landmarks) must
    match the sign of the projected body-left axis. Frames with a 2D width below ``min_px`` (side
    views) are left alone. Returns (R, flipped (T,) bool).
    """
    p2, conf = obs.pose2d.astype(np.float64), obs.pose_conf
    pairs = ((MP_LEFT_SHOULDER, MP_RIGHT_SHOULDER), (MP_LEFT_HIP, MP_RIGHT_HIP))
    width = sum(np.where(np.minimum(conf[:, a], conf[:, b]) > 0.3, p2[:, a, 0] - p2[:, b, 0], 0.0) for a, b in pairs)
    left = R[:, :, 0]  # (T, 3) the body's left in camera axes
    uv = camera.project(np.stack([hip + 0.15 * left, hip - 0.15 * left], 1))
    model_width = uv[:, 0, 0] - uv[:, 1, 0]
    flip = (np.abs(width) >= min_px) & (np.sign(width) != np.sign(model_width)) & (np.abs(model_width) > 0.5)
    Ry = np.diag([-1.0, 1.0, -1.0])  # 180 deg about the canonical vertical (y)
    return np.where(flip[:, None, None], R @ Ry, R), flip


def translation_init(obs: HumanObservations, camera: Camera, rel3d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(T, 3) camera-frame position of the hip centre.

    First z = f * |torso_3d| / |torso_px| (torso = mid-shoulder to mid-hip), then the linear
    least-squares position H minimising the reprojection of ``rel3d + H`` (rel3d (T, 33, 3)
    hip-centred landmarks, w (T, 33) weights); the least-squares result is kept where it is
    well conditioned and in front of the camera.
    """
    p2 = obs.pose2d.astype(np.float64)
    mid = lambda a, i, j: 0.5 * (a[:, i] + a[:, j])  # noqa: E731
    t3 = np.linalg.norm(mid(rel3d, 11, 12) - mid(rel3d, 23, 24), axis=-1)
    t2 = np.linalg.norm(mid(p2, 11, 12) - mid(p2, 23, 24), axis=-1)
    f = 0.5 * (camera.fx + camera.fy)
    z = np.where(t2 > 1.0, f * t3 / np.maximum(t2, 1.0), 3.0)
    hip_px = mid(p2, 23, 24)
    H = np.stack([(hip_px[:, 0] - camera.cx) * z / camera.fx, (hip_px[:, 1] - camera.cy) * z / camera.fy, z], -1)
    H_ls, ok = ls_translation(p2, rel3d, w, camera)
    ok &= H_ls[:, 2] > 0.1
    return np.where(ok[:, None], H_ls, H)


def ls_translation(p2: np.ndarray, rel3d: np.ndarray, w: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3) translation H minimising the weighted reprojection of ``rel3d + H`` onto ``p2`` (a
    linear perspective-n-point solve for camera-aligned metric points), and (T,) bool where it is
    well conditioned (at least 4 weighted points). p2 (T, K, 2) px, rel3d (T, K, 3) m, w (T, K)."""
    # fx (X + Hx) = (u - cx)(Z + Hz) and the same for v: linear in H
    du, dv = p2[..., 0] - camera.cx, p2[..., 1] - camera.cy
    X, Y, Z = rel3d[..., 0], rel3d[..., 1], rel3d[..., 2]
    T, K = p2.shape[:2]
    A = np.zeros((T, K, 2, 3))
    A[:, :, 0, 0], A[:, :, 0, 2] = camera.fx, -du
    A[:, :, 1, 1], A[:, :, 1, 2] = camera.fy, -dv
    b = np.stack([du * Z - camera.fx * X, dv * Z - camera.fy * Y], -1)
    sw = np.sqrt(w)[..., None]
    A = (A * sw[..., None]).reshape(T, 2 * K, 3)
    b = (b * sw).reshape(T, 2 * K)
    AtA = A.transpose(0, 2, 1) @ A
    Atb = np.einsum("tki,tk->ti", A, b)
    ok = (w > 0).sum(-1) >= 4
    ok &= np.linalg.cond(AtA + 1e-12 * np.eye(3)) < 1e8
    H = np.zeros((T, 3))
    if ok.any():
        H[ok] = np.linalg.solve(AtA[ok], Atb[ok][..., None])[..., 0]
    return H, ok
