"""Whole-sequence fit of a body model to human observations (docs/method.md §3).

One shared shape, per-frame pose / orientation / translation, optimised with Adam in torch over
all frames at once on the body model's joints-only path (no skinning inside the loop):

    L = w_2d   * mean_conf>=0.4 ( conf * |proj(J) - pose2d|^2 )          [px^2]
      + w_3d   * mean ( conf * f * |(J - J_hip) - pose3d|^2 )             [m^2, root-relative;
                 f = 1 on shoulders and hips, w_3d_limb_scale elsewhere: mediapipe's 3D limbs are poor]
      + w_acc  * mean |J[t+1] - 2 J[t] + J[t-1]|^2                        [m^2 / frame^4]
      + w_pose * mean |body_pose|^2 + w_limit * hinge(knees, elbows) + w_shape * |shape - shape0|^2
      + hands (when the model has finger bones and the hand landmarks are confident)

Weights of the reference (docs/method.md §3): 2D weight 0.01 on keypoints with confidence >= 0.4,
acceleration weight 1e4, 1 000 Adam steps at lr 1e-3 with a cosine schedule. The reference starts
those steps from a network estimate (NLF); ours starts from the rest pose, so a first stage
(``init_iters`` at ``init_lr``, shape held) brings the pose near the landmarks before the reference's
refinement.

Shape: starts at an average adult (``shape_init``) inside ``shape_bounds``; stage 1 holds it (the
body model then caches its rest data), stage 2 and the depth alignment adjust it.

The initialisation is in `cari4d.human.fit_init`, the joint limits and the shape prior in
`cari4d.human.priors`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from cari4d.core.errors import InputError
from cari4d.core.types import Camera, HumanTrack
from cari4d.human.fit_init import initial_params
from cari4d.human.priors import hinge_axes, hinge_limit_loss, landmark_joints, mp_joint_index
from cari4d.perception.human_pose import MP_LEFT_HIP, MP_RIGHT_HIP, HumanObservations

log = logging.getLogger(__name__)

@dataclass
class HumanFitConfig:
    """Whole-sequence body fitting (the reference's defaults, docs/method.md §3, where it gives them)."""

    # Reference (docs/method.md §3): 1 000 Adam steps at lr 1e-3, cosine. One step costs ~3 ms per
    # frame here (anny joints-only forward + backward on 2 CPU cores), so 1 000 steps would be ~3 s
    # per frame; the default refinement is shorter (docs/human_track.md), set steps=1000 for the
    # reference setting.
    steps: int = 100
    lr: float = 1e-3
    # Ours: the reference refines a network estimate; we start from the rest pose, so a first
    # stage at a high learning rate brings the pose onto the landmarks.
    init_iters: int = 150
    init_lr: float = 0.05
    init_acc_scale: float = 0.0  # frames first reach their own landmarks (smoothness from the start traps them near rest)
    shape_lr_scale: float = 0.2  # shape learning rate relative to the pose's in stage 1
    w_2d: float = 0.01  # docs/method.md §3: 2D joint weight (px^2)
    conf_2d: float = 0.4  # docs/method.md §3: keypoints with confidence >= 0.4
    conf_3d: float = 0.4
    w_3d: float = 100.0  # ours: 1 cm root-relative error costs as much as 1 px
    w_acc: float = 1e4  # docs/method.md §3: joint acceleration weight
    w_pose: float = 1e-3  # L2 pose prior (radians^2)
    w_limit: float = 10.0  # hinge joint limits (radians^2)
    limit_margin: float = 0.05  # radians of allowed hyperextension
    w_limit_abduction: float = 1.0  # relative weight of sideways bending of a hinge
    w_limit_twist: float = 0.05  # relative weight of twist about the bone
    w_shape: float = 1e-2  # shape stays near its initial (adult) value
    fit_shape: bool = True
    # Shape start and bounds by shape name (names a model lacks are ignored; bounds are
    # intersected with the model's own ``shape_bounds``). anny's default shape (all 0.5) is a
    # teenager; age 2/3 is a young adult (docs/body.md). A monocular fit cannot see size (depth
    # and size trade off), so the shape starts at an average adult and stays in the adult range;
    # the depth alignment then fixes the size.
    shape_init: dict = field(default_factory=lambda: {"age": 0.67})
    shape_bounds: dict = field(default_factory=lambda: {"age": (0.5, 0.9), "height": (0.15, 0.85),
                                                        "weight": (0.2, 0.8), "muscle": (0.2, 0.8),
                                                        "proportions": (0.3, 0.7)})
    shape_in_stage1: bool = False  # stage 1 holds the shape (the body model caches its rest data)
    # mediapipe's world landmarks are poor on the limbs (legs 20-40 cm off on synth sequences)
    # but give the torso's orientation: limb landmarks get this fraction of ``w_3d``.
    w_3d_limb_scale: float = 0.1
    flip_from_2d: bool = True  # turn the initial orientation 180 deg when it contradicts the 2D left/right order
    flip_min_px: float = 4.0  # 2D shoulder+hip width (px) below which the order is not trusted
    gap_weight: float = 0.1  # weight of interpolated landmarks inside long gaps
    # Fingers
    fit_hands: bool = True
    hand_conf: float = 0.5  # mediapipe hand detection score needed to use a hand
    w_hand_2d: float = 0.01
    w_hand_3d: float = 100.0
    w_hand_pose: float = 1e-3
    # Root depth prior (ours; on with the body depth source, docs/monocular.md): the hip depth stays
    # near the linear perspective-n-point solve of the initialisation (median over
    # ``root_depth_window`` frames), relative error squared. Without depth nothing else corrects
    # the fit's depth, and the fit drifted 30-60 % too far on crouching frames where that solve
    # was within 15 %.
    w_root_depth: float = 0.0
    root_depth_window: int = 9
    vertex_chunk: int = 64  # frames per skinning call when building the output track
    seed: int = 0
    log_every: int = 0  # 0: silent
    # filled with seconds per phase: an output, not part of a stage's cache key (run/cache.py)
    timings: dict = field(default_factory=dict, metadata={"output": True})


def cosine_lr(step: int, total: int, lr: float) -> float:
    return 0.5 * lr * (1.0 + math.cos(math.pi * min(step, total) / max(total, 1)))


# --------------------------------------------------------------------------------------------


@dataclass
class _Targets:
    p2: "object"  # (T, 33, 2)
    w2: "object"  # (T, 33)
    p3: "object"  # (T, 33, 3) hip-centred
    w3: "object"  # (T, 33)
    h2: "object | None" = None  # (T, 2, 21, 2)
    h3: "object | None" = None  # (T, 2, 21, 3) wrist-relative
    hw: "object | None" = None  # (T, 2, 21)
    hip_z: "object | None" = None  # (T,) the perspective-n-point hip depth (the root depth prior)


def _weights(obs: HumanObservations, valid: np.ndarray, cfg: HumanFitConfig) -> tuple[np.ndarray, np.ndarray]:
    """(T, 33) 2D and 3D weights: confidence-gated, plus a weak pull inside long gaps."""
    conf = obs.pose_conf.astype(np.float64)
    w2 = np.where(conf >= cfg.conf_2d, conf, 0.0) * valid[None]
    w3 = np.where(conf >= cfg.conf_3d, conf, 0.0) * valid[None]
    gap = np.zeros(obs.num_frames, bool)
    for a, b in obs.long_gaps:
        gap[a:b] = True
    if gap.any() and obs.detected.any():
        w2[gap] = cfg.gap_weight * valid[None]
        w3[gap] = cfg.gap_weight * valid[None]
    return w2, w3


def fit_body_to_observations(obs: HumanObservations, camera: Camera, body_model, cfg: HumanFitConfig | None = None):
    """Fit ``body_model`` to ``obs`` over the whole sequence.

    Returns (BodyParams (T frames, shape (1, S) shared), HumanTrack with vertices (T, V, 3),
    joints (T, J, 3) and ``detected`` (T,) copied from the observations).

    Raises:
        InputError: no person was detected in any frame.
    """
    import torch

    cfg = cfg or HumanFitConfig()
    t0 = time.perf_counter()
    if not obs.detected.any():
        raise InputError("No person was detected in any frame of the sequence, so no body can be fitted.")
    missing = int((~obs.detected).sum())
    if missing:
        log.warning("person not detected in %d of %d frames (filled from neighbours; long gaps: %s)",
                    missing, obs.num_frames, obs.long_gaps)
    torch.manual_seed(cfg.seed)
    dev = body_model.device  # the run's device, chosen once: the model was loaded there
    T = obs.num_frames
    mp_idx = mp_joint_index(body_model)
    valid = (mp_idx >= 0).astype(np.float64)
    w2, w3 = _weights(obs, valid, cfg)

    params, zero, w3, bounds = initial_params(obs, camera, body_model, cfg, mp_idx, valid, w2, w3, dev)
    cfg.timings["init"] = time.perf_counter() - t0

    f32 = lambda x: torch.as_tensor(x, dtype=torch.float32, device=dev)  # noqa: E731
    tg = _Targets(
        p2=torch.as_tensor(obs.pose2d, dtype=torch.float32, device=dev),
        w2=torch.as_tensor(w2, dtype=torch.float32, device=dev),
        p3=torch.as_tensor(obs.pose3d, dtype=torch.float32, device=dev),
        w3=torch.as_tensor(w3, dtype=torch.float32, device=dev),
    )
    if cfg.w_root_depth > 0:
        tg.hip_z = f32(_root_depth_prior(params, body_model, mp_idx, cfg.root_depth_window))
    hand_idx = _hand_setup(obs, body_model, cfg, tg, dev)
    hinges = [(b, f32(a), f32(d), m) for b, a, d, m in hinge_axes(body_model, zero.cpu().numpy())]
    shape0 = params.shape.detach().clone()

    pose_names = ["global_orient", "body_pose", "transl"]
    if hand_idx is not None:
        if params.hand_pose is None:
            H = len(body_model.hand_joint_names)
            params.hand_pose = torch.zeros(T, 2, H, 3, dtype=params.body_pose.dtype, device=dev)
        pose_names.append("hand_pose")
    params.requires_grad_(pose_names)
    pose_leaves = [getattr(params, n) for n in pose_names]
    shape_leaves = [params.shape] if cfg.fit_shape else []

    def closure(acc_scale=1.0, joints_fn=None):
        terms = _loss_terms(params, body_model, camera, tg, mp_idx, hinges, shape0, hand_idx, cfg, acc_scale,
                            joints_fn)
        sum(terms.values()).backward()
        return {k: v.detach() for k, v in terms.items()}

    t1 = time.perf_counter()
    # Stage 1: high learning rate from the rest pose; the shape moves slower so that it does not
    # absorb the error of a pose still far from the landmarks.
    groups = [{"params": pose_leaves, "lr": cfg.init_lr}]
    if shape_leaves and cfg.shape_in_stage1:
        params.shape.requires_grad_(True)
        groups.append({"params": shape_leaves, "lr": cfg.init_lr * cfg.shape_lr_scale})
    fast = None if cfg.shape_in_stage1 else fixed_shape_joints(body_model, params)
    _run_adam(groups, cfg.init_iters, lambda: closure(cfg.init_acc_scale, fast), cfg, "init", body_model, params,
              bounds)
    cfg.timings["init_opt"] = time.perf_counter() - t1
    # Stage 2 (the reference's, docs/method.md §3): everything, small learning rate, cosine schedule.
    params.shape.requires_grad_(bool(shape_leaves))
    groups = [{"params": pose_leaves + shape_leaves, "lr": cfg.lr}]
    _run_adam(groups, cfg.steps, closure, cfg, "refine", body_model, params, bounds)
    cfg.timings["optimise"] = time.perf_counter() - t1
    params = params.detach()
    t2 = time.perf_counter()
    track = make_track(params, body_model, cfg.vertex_chunk, detected=obs.detected.copy())
    cfg.timings["skin"] = time.perf_counter() - t2
    cfg.timings["total"] = time.perf_counter() - t0
    return params, track


def _root_depth_prior(params, body_model, mp_idx, window: int) -> np.ndarray:
    """(T,) hip depth of the initial parameters (the perspective-n-point solve), median-filtered."""
    import torch
    from scipy.ndimage import median_filter

    with torch.no_grad():
        lm = landmark_joints(body_model.forward(params, vertices=False).joints, mp_idx)
    z = (0.5 * (lm[:, MP_LEFT_HIP, 2] + lm[:, MP_RIGHT_HIP, 2])).cpu().numpy().astype(np.float64)
    return median_filter(z, size=max(1, window), mode="nearest")


def fixed_shape_joints(body_model, params):
    """BodyParams -> joints (T, J, 3) for ``params``' constant shape through the exact fast anny
    chain (`cari4d.body.anny_fast`, ~3x cheaper with backward) when it applies, else None."""
    from cari4d.body.anny_fast import checked_fast_joints

    return checked_fast_joints(body_model, params)[0]


def _run_adam(groups, steps: int, closure, cfg, label: str, body_model, params, bounds=None) -> None:
    import torch

    if steps <= 0:
        return
    opt = torch.optim.Adam(groups)
    base = [g["lr"] for g in opt.param_groups]
    for step in range(steps):
        for g, lr in zip(opt.param_groups, base):
            g["lr"] = cosine_lr(step, steps, lr)
        opt.zero_grad(set_to_none=True)
        terms = closure()
        opt.step()
        _clamp_shape(params, body_model, bounds)
        if cfg.log_every and (step % cfg.log_every == 0 or step == steps - 1):
            _log_terms(cfg, f"{label} {step}", terms)


def _clamp_shape(params, body_model, bounds: np.ndarray | None = None) -> None:
    """Keep a shape that is being optimised inside ``bounds`` (S, 2) (default: the model's
    ``shape_bounds`` for anny, whose phenotypes are clamped to [0, 1] anyway; others unchanged)."""
    import torch

    if not params.shape.requires_grad:
        return
    if bounds is None:
        if getattr(body_model, "name", "") != "anny":
            return
        bounds = np.tile([0.0, 1.0], (params.shape.shape[-1], 1))
    with torch.no_grad():
        lo = torch.as_tensor(bounds[:, 0], dtype=params.shape.dtype, device=params.shape.device)
        hi = torch.as_tensor(bounds[:, 1], dtype=params.shape.dtype, device=params.shape.device)
        params.shape.copy_(torch.maximum(torch.minimum(params.shape, hi), lo))


def _log_terms(cfg, label, terms) -> None:
    if cfg.log_every:
        log.info("fit %s: %s", label, {k: round(float(v), 6) for k, v in terms.items()})


def _hand_setup(obs, body_model, cfg, tg: _Targets, dev):
    """(2, 21) hand joint indices when fingers can be fitted, else None (targets set on tg)."""
    import torch

    if not cfg.fit_hands or not getattr(body_model, "hand_joint_names", None):
        return None
    conf = obs.hands_conf.astype(np.float64)
    if not (conf >= cfg.hand_conf).any():
        return None
    idx = np.stack([np.asarray(body_model.mediapipe_hand_indices(s), int) for s in ("left", "right")])
    ok = (idx >= 0).astype(np.float64)
    w = np.where(conf >= cfg.hand_conf, conf, 0.0) * ok[None]
    tg.h2 = torch.as_tensor(obs.hands2d, dtype=torch.float32, device=dev)
    h3 = obs.hands3d if obs.hands3d is not None else np.zeros(obs.hands2d.shape[:-1] + (3,), np.float32)
    tg.h3 = torch.as_tensor(h3 - h3[:, :, :1], dtype=torch.float32, device=dev)
    tg.hw = torch.as_tensor(w, dtype=torch.float32, device=dev)
    return idx


def _wmean(err, w):
    return (err * w).sum() / w.sum().clamp(min=1e-6)


def _loss_terms(params, body_model, camera: Camera, tg: _Targets, mp_idx, hinges, shape0, hand_idx, cfg,
                acc_scale: float = 1.0, joints_fn=None):
    import torch

    J = joints_fn(params) if joints_fn is not None else body_model.forward(params, vertices=False).joints
    lm = landmark_joints(J, mp_idx)  # (T, 33, 3)
    terms = {}
    uv = camera.project(lm)
    terms["j2d"] = cfg.w_2d * _wmean(((uv - tg.p2) ** 2).sum(-1), tg.w2)
    hip = 0.5 * (lm[:, MP_LEFT_HIP] + lm[:, MP_RIGHT_HIP])
    terms["j3d"] = cfg.w_3d * _wmean(((lm - hip[:, None] - tg.p3) ** 2).sum(-1), tg.w3)
    if tg.hip_z is not None:
        # absolute, in mediapipe's skeleton size: a free factor for the sequence (the prior's
        # shape over time only) was worse on three of four synth-bench sequences (docs/monocular.md)
        terms["root_depth"] = cfg.w_root_depth * (((hip[:, 2] - tg.hip_z) / tg.hip_z) ** 2).mean()
    if J.shape[0] >= 3:
        acc = J[2:] - 2 * J[1:-1] + J[:-2]
        terms["acc"] = acc_scale * cfg.w_acc * (acc**2).sum(-1).mean()
    terms["pose"] = cfg.w_pose * (params.body_pose**2).sum(-1).mean()
    if hinges:
        terms["limit"] = cfg.w_limit * hinge_limit_loss(
            params.body_pose, hinges, cfg.limit_margin, cfg.w_limit_abduction, cfg.w_limit_twist)
    if params.shape.requires_grad:
        terms["shape"] = cfg.w_shape * ((params.shape - shape0) ** 2).sum()
    if hand_idx is not None:
        hj = torch.stack([landmark_joints(J, hand_idx[s]) for s in range(2)], 1)  # (T, 2, 21, 3)
        terms["hand2d"] = cfg.w_hand_2d * _wmean(((camera.project(hj) - tg.h2) ** 2).sum(-1), tg.hw)
        terms["hand3d"] = cfg.w_hand_3d * _wmean(((hj - hj[:, :, :1] - tg.h3) ** 2).sum(-1), tg.hw)
        if params.hand_pose is not None:
            terms["hand_pose"] = cfg.w_hand_pose * (params.hand_pose**2).sum(-1).mean()
    return terms


def make_track(params, body_model, chunk: int = 64, detected: np.ndarray | None = None) -> HumanTrack:
    """Skin ``params`` into a HumanTrack (vertices float32 (T, V, 3), joints (T, J, 3))."""
    import torch

    T = params.num_frames
    verts, joints = [], []
    with torch.no_grad():
        for s in range(0, T, chunk):
            o = body_model.forward(params.frames(slice(s, min(T, s + chunk))), vertices=True)
            verts.append(o.vertices.cpu().numpy().astype(np.float32))
            joints.append(o.joints.cpu().numpy())
    return HumanTrack(
        vertices=np.concatenate(verts), faces=np.asarray(body_model.faces), joints=np.concatenate(joints),
        joint_names=list(body_model.joint_names), body_model=body_model.name,
        params=body_model.params_to_numpy(params), detected=detected,
    )
