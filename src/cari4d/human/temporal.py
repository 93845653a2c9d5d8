"""A temporal model of the body's motion: robust smoothing of per-frame estimates (docs/human_track.md).

Per-frame estimates of the body (the landmark fit's frames, the depth alignment's offsets, the
depth refit) each carry their own noise, so the track shakes from frame to frame even where the
true motion is smooth. The model here is the discrete minimum-acceleration prior of a Whittaker
smoother: for a series y_t with weights w_t it finds the x minimising

    sum_t w_t rho(|x_t - y_t| / sigma_obs) + sum_t |x_{t-1} - 2 x_t + x_{t+1}|^2 / sigma_acc^2

where sigma_obs is the noise of one frame's estimate and sigma_acc the acceleration a person's
motion plausibly has in one frame (given in units per second^2 and converted with the frame
rate, so a 60 fps video is smoothed over the same time span as a 30 fps one). The solve is
symmetric in time (no lag at a motion onset, unlike a causal filter), O(T) (a banded system),
bridges frames of weight 0 (missed detections) with the minimum-acceleration curve, and
down-weights frames far from the running median of their neighbours (Cauchy weights), so a
landmark glitch does not drag its neighbours while a fast real movement keeps its weight.

The body is smoothed where it is seen, in joint space (`temporal_body_fit`): every joint's
trajectory is smoothed on its own, the translation (the root joint) is set on the smoothed root,
the orientation turned onto the smoothed hips and spine, and the rotations fitted to the smoothed
joints (the shape, one for the sequence, and the fingers held). Smoothing the parameters instead is
wrong for a fitted body: its per-frame errors compensate each other (a root turn undone by the
spine), and smoothing each parameter alone breaks the compensation: on synth-bench 04 after the
depth alignment it raised the root-relative joint error from 13.0 to 15.0 cm (docs/human_track.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TemporalConfig:
    """The temporal model of the body: noise and motion scales, and the fit to the smoothed joints."""

    enabled: bool = True
    # One frame's joint estimate is good to a few cm (landmarks, depth alignment); a brisk limb
    # movement accelerates by 10-20 m/s^2. 15 against 6 (docs/human_track.md): the same on
    # synth-bench 00 / 04 (root-relative error 12.74 / 11.30 against 12.85 / 11.35 cm), and on the
    # demo, whose scripted truth moves faster than a person can, 13.7 against 14.9 (13.4 without
    # the model).
    joint_sigma: float = 0.03  # metres
    joint_acc: float = 15.0  # metres / second^2
    # deviations from the 5-frame running median beyond this many joint_sigma lose weight (Cauchy; 0: off)
    robust_scale: float = 3.0
    # The fit of the parameters to the smoothed joints (Adam, cosine schedule).
    # 100 steps at 0.03 came within 0.7-1.1 cm of the smoothed joints on synth-bench 00 / 04 (60 at
    # 0.01: 1.2-2.0 cm); an acceleration term in this fit (the smoothing is done) raised the residual.
    fit_iters: int = 100
    fit_lr: float = 0.03
    fit_w_pose: float = 1e-3  # pull towards the input pose (radians^2): keeps unseen twists


def smoothing_weight(sigma_obs: float, acc: float, fps: float) -> float:
    """lambda = (sigma_obs / sigma_acc)^2 with sigma_acc = acc / fps^2 (the acceleration per frame^2)."""
    per_frame = acc / max(fps, 1e-6) ** 2
    return float((sigma_obs / max(per_frame, 1e-12)) ** 2)


def _second_difference_band(T: int, lam: float, w: np.ndarray) -> np.ndarray:
    """Upper banded form (3, T) of diag(w) + lam * D^T D, D the (T-2, T) second-difference matrix."""
    d0 = np.zeros(T)
    d1 = np.zeros(T)
    d2 = np.zeros(T)
    # D^T D summed row by row: each row of D is (1, -2, 1) at columns k, k+1, k+2.
    for a, ca in enumerate((1.0, -2.0, 1.0)):
        d0[a:T - 2 + a] += ca * ca
    d1[1:T - 1] += -2.0  # (1*-2) at (k, k+1)
    d1[2:T] += -2.0  # (-2*1) at (k+1, k+2)
    d2[2:T] += 1.0  # (1*1) at (k, k+2)
    ab = np.zeros((3, T))
    ab[2] = w + lam * d0
    ab[1] = lam * d1
    ab[0] = lam * d2
    return ab


def _solve(y: np.ndarray, w: np.ndarray, lam: float) -> np.ndarray:
    """Weighted Whittaker solve for (T, C) series sharing the weights w (T,)."""
    from scipy.linalg import solveh_banded

    T = len(y)
    ab = _second_difference_band(T, lam, w)
    # A tiny ridge keeps the system definite when fewer than two frames carry weight.
    ab[2] += 1e-9 * (lam + 1.0)
    return solveh_banded(ab, w[:, None] * y)


def smooth_series(y: np.ndarray, weights: np.ndarray | None, sigma_obs: float, acc: float, fps: float,
                  robust_scale: float = 3.0, median_window: int = 5) -> np.ndarray:
    """Smooth (T, ...) values over time (the first axis); a frame is an outlier or a gap jointly
    over the other axes. ``weights`` (T,) in [0, 1] (0: no estimate there, the frame is bridged).

    Outliers are judged against a running median of ``median_window`` frames, not against the
    smooth curve: a spike stands out from its neighbours' median, a fast real movement does not
    (its neighbours move with it), so the re-weighting never mistakes real motion for noise.
    ``robust_scale`` <= 0 turns the re-weighting off.

    Returns an array of y's shape. With fewer than two weighted frames the weighted mean is
    returned for every frame (one estimate says nothing about motion)."""
    y = np.asarray(y, np.float64)
    T = len(y)
    flat = y.reshape(T, -1)
    w0 = np.ones(T) if weights is None else np.clip(np.asarray(weights, np.float64), 0.0, None)
    if T < 3 or (w0 > 0).sum() < 2:
        if (w0 > 0).any():
            mean = (w0[:, None] * flat).sum(0) / w0.sum()
            return np.broadcast_to(mean, flat.shape).reshape(y.shape).copy()
        return y.copy()
    w = w0
    if robust_scale > 0:
        r = np.linalg.norm(flat - _running_median(flat, w0 > 0, median_window), axis=1) / (robust_scale * sigma_obs)
        w = w0 / (1.0 + r * r)
    return _solve(flat, w, smoothing_weight(sigma_obs, acc, fps)).reshape(y.shape)


def _running_median(flat: np.ndarray, known: np.ndarray, window: int) -> np.ndarray:
    """(T, C) running median over ``window`` frames, gaps (``known`` False) first filled linearly
    from the known frames so that what a missed frame holds does not matter."""
    from scipy.ndimage import median_filter

    ts = np.arange(len(flat))
    k = np.flatnonzero(known)
    filled = np.stack([np.interp(ts, k, flat[k, c]) for c in range(flat.shape[1])], 1)
    return median_filter(filled, size=(max(window, 1), 1), mode="nearest")


def smooth_joints(joints: np.ndarray, weights: np.ndarray | None, cfg: TemporalConfig, fps: float) -> np.ndarray:
    """(T, J, 3) joint trajectories smoothed, each joint with its own outlier weights."""
    kw = dict(fps=fps, robust_scale=cfg.robust_scale)
    out = np.empty(np.shape(joints), np.float64)
    for j in range(out.shape[1]):
        out[:, j] = smooth_series(joints[:, j], weights, cfg.joint_sigma, cfg.joint_acc, **kw)
    return out


def temporal_body_fit(params, body_model, weights: np.ndarray | None, cfg: TemporalConfig, fps: float):
    """BodyParams (T frames) -> (BodyParams whose joints follow the smoothed joint trajectories,
    info). ``weights`` (T,): 0 where the frame has no estimate of its own (bridged). Shape and
    fingers are kept; nothing changes when the model is disabled or T < 3."""
    import torch

    from cari4d.human.fit import cosine_lr, fixed_shape_joints

    if not cfg.enabled or params.num_frames < 3:
        return params, {"temporal": False}
    forward = fixed_shape_joints(body_model, params) or (lambda p: body_model.forward(p, vertices=False).joints)
    with torch.no_grad():
        J0 = forward(params).double().cpu().numpy()
    tgt = smooth_joints(J0, weights, cfg, fps)
    target = torch.as_tensor(tgt, dtype=params.transl.dtype, device=params.transl.device)
    p = _start_on_the_smoothed_root(params, body_model, J0, tgt)
    # The translation is the root joint (set on its smoothed trajectory): only rotations are fitted.
    p.requires_grad_(("global_orient", "body_pose"))
    pose0 = params.body_pose.detach().clone()
    groups = [{"params": [p.global_orient, p.body_pose], "lr": cfg.fit_lr}]
    opt = torch.optim.Adam(groups)
    base = [g["lr"] for g in groups]
    for step in range(cfg.fit_iters):
        for g, lr in zip(opt.param_groups, base):
            g["lr"] = cosine_lr(step, cfg.fit_iters, lr)
        opt.zero_grad(set_to_none=True)
        J = forward(p)
        loss = 1e4 * ((J - target) ** 2).sum(-1).mean() + cfg.fit_w_pose * ((p.body_pose - pose0) ** 2).sum(-1).mean()
        loss.backward()
        opt.step()
    p = p.detach()
    with torch.no_grad():
        J1 = forward(p).double().cpu().numpy()
    info = {"temporal": True, "moved_cm": float(np.linalg.norm(tgt - J0, axis=-1).mean() * 100),
            "residual_cm": float(np.linalg.norm(J1 - tgt, axis=-1).mean() * 100)}
    return p, info


# Joints whose positions follow the root alone (no posed bone above them): they fix its orientation.
_ROOT_RIGID = ("pelvis.L", "pelvis.R", "upperleg01.L", "upperleg01.R", "spine05")


def _start_on_the_smoothed_root(params, body_model, J0: np.ndarray, target: np.ndarray):
    """A copy of ``params`` with the translation on the smoothed root joint and the orientation
    turned by each frame's best rotation of the root-rigid joints onto their smoothed positions:
    the root's jitter is removed before the fit starts, so its steps go to the limbs."""
    import roma
    import torch

    p = params.clone()
    names = list(body_model.joint_names)
    if not np.allclose(J0[:, 0], params.transl.detach().cpu().numpy(), atol=1e-5):
        return p  # a model whose translation is not its first joint: start from the input
    idx = [names.index(n) for n in _ROOT_RIGID if n in names]
    dt, dev = params.transl.dtype, params.transl.device
    with torch.no_grad():
        p.transl.copy_(torch.as_tensor(target[:, 0], dtype=dt, device=dev))
        if len(idx) >= 3:
            a = torch.as_tensor(J0[:, idx] - J0[:, :1])
            b = torch.as_tensor(target[:, idx] - target[:, :1])
            R_fix, _ = roma.rigid_points_registration(a, b)
            R = R_fix @ roma.rotvec_to_rotmat(params.global_orient.detach().double().cpu())
            p.global_orient.copy_(roma.rotmat_to_rotvec(R).to(dtype=dt, device=dev))
    return p
