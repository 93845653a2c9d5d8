"""Scripted human-object interactions with inverse kinematics, in a z-up world frame.

World frame: metres, z up, floor at z = 0. The body model is posed directly in this frame (its
``global_orient`` / ``transl`` are world quantities here); ``generate.py`` moves everything into
the camera frame with one rigid transform, which the model's convention allows exactly.

An interaction is a timeline of per-frame quantities (root path, heading, crouch, scripted object
pose, hand targets). A recorded walk (``cari4d.synth.mocap``) plays along the root path; arms and
upper spine are then solved per frame, and blended in, by damped Gauss-Newton on
finite-difference Jacobians (one batched joints-only forward per iteration: the model's per-call
overhead dominates, so a few big batches beat hundreds of small Adam steps). During a grasp the
object is rigidly attached to the hand frame measured at the grasp frame, so the GT object motion
follows the actual hands; contacts are hand-point-to-surface distances below a threshold.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cari4d.core.errors import InputError
from cari4d.synth import mocap
from cari4d.synth.objects import SynthObject
from cari4d.synth.script import Timeline, body_world_rotation, pose_matrix, rotvec_to_mat, script, transform

# "turn" (90-180 degrees about the grasp axis, issue "Object rotation") is only ever asked for by
# name (the split's turning sequences): it is not in FAMILY_INTERACTIONS, where it would change
# what existing seeds draw.
INTERACTIONS = ("lift_carry", "one_hand", "push", "rotate", "turn")
# The scripts cut a sequence into approach / grasp / move phases; fewer frames leave a phase empty.
MIN_FRAMES = 3

# Which interactions suit which family (two-handed carries need an object a person can span).
FAMILY_INTERACTIONS = {
    "box": ("lift_carry", "rotate", "push"), "crate": ("lift_carry", "rotate", "push"),
    "bottle": ("one_hand",), "bag": ("one_hand", "lift_carry"), "stool": ("lift_carry", "rotate"),
    "chair": ("push", "lift_carry"), "table": ("push",), "board": ("lift_carry", "one_hand"),
    "ball": ("lift_carry", "one_hand"), "bucket": ("one_hand", "lift_carry"),
    "irregular": ("lift_carry", "one_hand", "rotate"),
}

IK_BONES = ("spine05", "spine03", "shoulder01.L", "upperarm01.L", "lowerarm01.L", "wrist.L",
            "shoulder01.R", "upperarm01.R", "lowerarm01.R", "wrist.R")


@dataclass
class MotionConfig:
    contact_threshold: float = 0.015  # metres, hand point to object surface (docs/method.md §6)
    palm_offset: float = 0.004  # palm keypoint this far outside the surface at the grasp
    ik_iters: int = 7
    ik_keyframe_step: int = 2  # solve IK every n-th frame of a contact/reach phase, interpolate between
    ik_damping: float = 0.05
    ik_smooth_frames: float = 1.0  # Gaussian sigma over time of the solved IK bones
    ik_polish_iters: int = 3  # Gauss-Newton iterations after the smoothing
    ik_reg: float = 0.02  # pull towards the scripted arm pose (per radian)
    ik_normal_weight: float = 0.04  # palm normal against the surface normal
    fd_eps: float = 1e-3
    pedestal_below: float = 0.3  # objects lower than this start on a pedestal (m)
    grasp_curl: float = 0.45  # finger curl (rad) while gripping
    fps: float = 30.0  # the video's frame rate (the recorded gait plays in real time)
    turn_deg: float | None = None  # the "turn" interaction's angle; None: drawn in 90-180 degrees


@dataclass
class Motion:
    """One scripted interaction in the world frame."""

    body_params: object  # BodyParams (T), world frame
    joints: np.ndarray  # (T, J, 3) world frame
    object_pose: np.ndarray  # (T, 4, 4) object -> world
    contacts: np.ndarray  # (T, 2) bool, left / right hand within the threshold
    hand_dist: np.ndarray  # (T, 2) min hand-point-to-surface distance, metres (exact below 5 cm)
    statics: list = field(default_factory=list)  # [(vertices (N,3) world, faces, colours (N,3))]
    interaction: str = ""
    ik_residual: np.ndarray | None = None  # (T, 2) palm-to-target distance where a target was set
    attached: np.ndarray | None = None  # (T,) bool, object carried by the hands (rigid grip)
    gait_amplitude: np.ndarray | None = None  # (T,) in [0, 1.2]: how much of the recorded walk plays


# ------------------------------------------------------------------------------ body helpers


class _Rig:
    """Index bookkeeping and batched forward passes of the body model in the world frame."""

    def __init__(self, body, shape):
        import torch

        self.body, self.torch = body, torch
        self.shape = torch.as_tensor(shape, dtype=body.dtype).reshape(1, -1)
        names = list(body.pose_joint_names)
        self.pidx = {n: i for i, n in enumerate(names)}
        self.P = len(names)
        self.ik_cols = np.array([self.pidx[n] for n in IK_BONES])
        jn = list(body.joint_names)
        self.j = {n: i for i, n in enumerate(jn)}
        self.palm = [body.palm_index("left"), body.palm_index("right")]
        self.hand_points = [body.hand_point_indices("left"), body.hand_point_indices("right")]
        self.knuckles = [[self.j[f"finger{f}-1.{s}"] for f in range(2, 6)] for s in ("L", "R")]
        self.wrist = [self.j["wrist.L"], self.j["wrist.R"]]
        self.feet = [self.j[n] for n in ("kp_heel.L", "kp_heel.R", "kp_foot_index.L", "kp_foot_index.R")]
        self.shoulders = [self.j["upperarm01.L"], self.j["upperarm01.R"]]

    def rest_joints(self) -> np.ndarray:
        """(J, 3) joints of the unposed body in the canonical frame."""
        z = np.zeros((1, 3))
        return self.joints(z, np.zeros((1, self.P, 3)), z)[0]

    def params(self, go, pose, transl, hand_pose=None):
        from cari4d.body.base import BodyParams

        t = self.torch
        f = lambda a: t.as_tensor(np.ascontiguousarray(a), dtype=self.body.dtype)  # noqa: E731
        return BodyParams(f(go), f(pose), self.shape.clone(), f(transl),
                          None if hand_pose is None else f(hand_pose))

    def joints(self, go, pose, transl, hand_pose=None, chunk: int = 4000) -> np.ndarray:
        """(T, J, 3) world joints for numpy parameters (chunked batches)."""
        out = []
        with self.torch.no_grad():
            for s in range(0, len(go), chunk):
                sl = slice(s, s + chunk)
                hp = None if hand_pose is None else hand_pose[sl]
                out.append(self.body.forward(self.params(go[sl], pose[sl], transl[sl], hp), vertices=False)
                           .joints.double().numpy())
        return np.concatenate(out, 0)

    def palm_frames(self, J: np.ndarray):
        """Per hand: palm point (T, 2, 3), palm normal (T, 2, 3) and a hand rotation (T, 2, 3, 3)."""
        palms = J[:, self.palm]
        wr = J[:, self.wrist]
        kn = np.stack([J[:, k].mean(1) for k in self.knuckles], 1)
        centre = 0.5 * (wr + kn)
        n = palms - centre
        n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-12
        a = kn - wr
        a -= (a * n).sum(-1, keepdims=True) * n
        a /= np.linalg.norm(a, axis=-1, keepdims=True) + 1e-12
        R = np.stack([a, np.cross(n, a), n], -1)
        return palms, n, R


_mat_to_rotvec = mocap.log_map


# ------------------------------------------------------------------------------ poses


def _gait_drive(tl: Timeline, cycle, scale: float, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """(phase (T,) in gait cycles, amplitude (T,) in [0, 1.2]) of the walking clip along the
    script's root path. Below the clip's own speed the amplitude follows the speed and the cadence
    stays the clip's, so the steps shorten instead of sliding as the person slows; above it stride
    and cadence both grow with the square root of the speed, as people's do (the stride by
    extrapolating the recorded rotations, up to 1.2 times)."""
    T = tl.T
    step = np.r_[0.0, np.linalg.norm(np.diff(tl.root_xy, axis=0), axis=1)]
    turn = (np.diff(tl.heading) + np.pi) % (2 * np.pi) - np.pi  # the script's heading may wrap
    step += np.r_[0.0, np.abs(turn)] * 0.25  # turning in place steps too
    stride = cycle.stride * scale
    clip_speed = stride * cycle.fps / len(cycle.root_offset)
    k = 9
    # "full" then centre-crop: "same" returns the kernel's length when T < k.
    speed = np.convolve(step, np.ones(k) / k, "full")[k // 2:k // 2 + T] * fps
    rel = speed / clip_speed
    amp = np.clip(np.where(rel <= 1.0, rel, np.sqrt(rel)), 0.0, 1.2)
    phase = np.cumsum(step / (stride * np.maximum(amp, 0.35)))
    return phase, amp


def _base_pose(rig: _Rig, tl: Timeline, rng, fps: float):
    """The recorded locomotion under the script: (global orientation (T, 3) rotation vectors,
    pose (T, P, 3), pelvis translation (T, 3), gait amplitude (T,)), with the script's crouch added."""
    from scipy.ndimage import gaussian_filter1d

    T = tl.T
    cycle = mocap.gait_cycle(str(rng.choice(mocap.LOCOMOTION)))
    retarget = mocap.Retarget(rig.body.joint_names, rig.body.pose_joint_names, rig.rest_joints(),
                              abduction=rng.uniform(0.08, 0.2))
    phase, amp = _gait_drive(tl, cycle, retarget.leg_scale, fps)
    rot, offset = mocap.gait(cycle, phase, amp)
    pose, root = retarget(rot)
    still, _ = retarget(mocap.gait(cycle, phase, np.zeros(T))[0])
    for p in (pose, still):
        _add_crouch(rig, p, tl.crouch)
    go = _mat_to_rotvec(body_world_rotation(tl.heading) @ root)
    go_still = _mat_to_rotvec(body_world_rotation(tl.heading))
    # Height: the lowest foot point on the floor (the gait's share smoothed over the change of
    # supporting foot). Position: the feet of the still pose over the root path, plus the
    # recording's sway.
    J = rig.joints(go, pose, np.zeros((T, 3)))
    Js = rig.joints(go_still, still, np.zeros((T, 3)))
    transl = np.zeros((T, 3))
    low, low_still = J[:, rig.feet, 2].min(1), Js[:, rig.feet, 2].min(1)
    transl[:, 2] = -low_still - gaussian_filter1d(low - low_still, 1.0, mode="nearest")
    world_offset = np.einsum("tij,tj->ti", body_world_rotation(tl.heading), offset @ (mocap.C.T)) \
        * retarget.leg_scale
    transl[:, :2] = tl.root_xy - Js[:, rig.feet, :2].mean(1) + world_offset[:, :2]
    return go, pose, transl, amp


def _add_crouch(rig: _Rig, pose: np.ndarray, c: np.ndarray) -> None:
    ix = rig.pidx
    for s in ("L", "R"):
        pose[:, ix[f"upperleg01.{s}"], 0] += -1.25 * c
        pose[:, ix[f"lowerleg01.{s}"], 0] += 1.7 * c
        pose[:, ix[f"foot.{s}"], 0] += -0.45 * c
    pose[:, ix["spine05"], 0] += 0.35 * c
    pose[:, ix["spine03"], 0] += 0.2 * c
    pose[:, ix["neck01"], 0] += -0.2 * c


def _lm(rig: _Rig, go, pose, transl, hand_pose, targets, normals, weights, frames, x0, cfg):
    """Damped Gauss-Newton on the IK bones of ``frames``; ``x0`` (K, n) start values; the scripted
    pose of those frames is the regulariser's reference. Returns (K, n) solved values."""
    cols = rig.ik_cols
    n = len(cols) * 3
    K = len(frames)
    ref = pose[frames][:, cols].reshape(K, n)
    x = x0.copy()
    eps = cfg.fd_eps
    w, tg, nm = weights[frames], targets[frames], normals[frames]

    def residual(xb, rep):
        pb = np.repeat(pose[frames], rep, 0)
        pb[:, cols] = xb.reshape(-1, len(cols), 3)
        hp = None if hand_pose is None else np.repeat(hand_pose[frames], rep, 0)
        J = rig.joints(np.repeat(go[frames], rep, 0), pb, np.repeat(transl[frames], rep, 0), hp)
        palms, pn, _ = rig.palm_frames(J)
        tgr, nmr, wr = (np.repeat(a, rep, 0) for a in (tg, nm, w))
        r_pos = (palms - tgr) * wr[..., None]
        r_nrm = (pn + nmr) * wr[..., None] * cfg.ik_normal_weight
        r_reg = (xb - np.repeat(ref, rep, 0)) * cfg.ik_reg
        return np.concatenate([r_pos.reshape(len(xb), -1), r_nrm.reshape(len(xb), -1), r_reg], 1)

    lam = np.full(K, cfg.ik_damping)
    cost = (residual(x, 1) ** 2).sum(1)
    for _ in range(cfg.ik_iters):
        xb = np.repeat(x, n + 1, 0).reshape(K, n + 1, n)
        xb[:, 1:] += np.eye(n) * eps
        R = residual(xb.reshape(-1, n), n + 1).reshape(K, n + 1, -1)
        Jm = (R[:, 1:] - R[:, :1]) / eps  # (K, n, m)
        g = np.einsum("knm,km->kn", Jm, R[:, 0])
        H = np.einsum("knm,kpm->knp", Jm, Jm)
        dx = -np.linalg.solve(H + lam[:, None, None] * np.eye(n), g[..., None])[..., 0]
        xn = x + dx
        cn = (residual(xn, 1) ** 2).sum(1)
        better = cn < cost
        x[better], cost[better] = xn[better], cn[better]
        lam = np.where(better, lam * 0.3, lam * 4.0)
    return x


def _solve_ik(rig: _Rig, go, pose, transl, hand_pose, targets, normals, weights, cfg: MotionConfig,
              must: np.ndarray | None = None):
    """IK on the arm and upper-spine bones of every frame where a hand has a target, blended in.

    Each active hand's target is solved at full weight, then the solution is blended into the
    recorded pose by the hand's weight (spine bones by the larger one): a reach then starts from
    the recorded arm and ends on the target as smoothly as the weight ramps, instead of the arm
    snapping to the target as soon as any weight appears.
    Solves keyframes (every ``ik_keyframe_step``-th active frame, run ends and ``must`` frames),
    interpolates between them, then re-solves any frame whose palm misses its target by more than
    3 mm (neighbouring keyframes may sit on different arm configurations).
    targets/normals (T, 2, 3) world, weights (T, 2). Returns the updated (T, P, 3) pose."""
    full = (weights > 1e-3).astype(float)
    active = np.flatnonzero(full.max(1) > 0)
    if len(active) == 0:
        return pose
    runs = np.split(active, np.flatnonzero(np.diff(active) > 1) + 1)
    keys = np.r_[active[:: cfg.ik_keyframe_step], [r[0] for r in runs], [r[-1] for r in runs]]
    if must is not None:
        keys = np.r_[keys, np.intersect1d(must, active)]
    keys = np.unique(keys)
    cols = rig.ik_cols
    n = len(cols) * 3
    x = _lm(rig, go, pose, transl, hand_pose, targets, normals, full, keys,
            pose[keys][:, cols].reshape(len(keys), n), cfg)
    out = pose.copy()
    solved = x.reshape(len(keys), len(cols), 3)
    for r_ in runs:
        sel = (keys >= r_[0]) & (keys <= r_[-1])
        for ci, c in enumerate(cols):
            for a in range(3):
                out[r_, c, a] = np.interp(r_, keys[sel], solved[sel, ci, a])
    J = rig.joints(go[active], out[active], transl[active], None if hand_pose is None else hand_pose[active])
    palms, _, _ = rig.palm_frames(J)
    err = (np.linalg.norm(palms - targets[active], axis=-1) * full[active]).max(1)
    bad = active[err > 0.003]
    if len(bad):
        x2 = _lm(rig, go, pose, transl, hand_pose, targets, normals, full, bad,
                 out[bad][:, cols].reshape(len(bad), n), cfg)
        out[bad[:, None], cols[None]] = x2.reshape(len(bad), len(cols), 3)
    # Neighbouring frames may still sit on different arm/spine configurations: a light temporal
    # smoothing turns such a switch into a movement, and a short polish from the smoothed pose puts
    # the palms back on their targets without leaving its configuration.
    from dataclasses import replace

    from scipy.ndimage import gaussian_filter1d

    for r_ in runs:
        out[r_[:, None], cols[None]] = gaussian_filter1d(out[r_][:, cols], cfg.ik_smooth_frames, axis=0, mode="nearest")
    x3 = _lm(rig, go, pose, transl, hand_pose, targets, normals, full, active,
             out[active][:, cols].reshape(len(active), n), replace(cfg, ik_iters=cfg.ik_polish_iters))
    out[active[:, None], cols[None]] = x3.reshape(len(active), len(cols), 3)
    side = np.array([0 if n_.endswith(".L") else 1 if n_.endswith(".R") else -1 for n_ in IK_BONES])
    w = np.where(side[None] >= 0, weights[:, np.maximum(side, 0)], weights.max(1)[:, None])  # (T, bones)
    out[:, cols] = pose[:, cols] + w[..., None] * (out[:, cols] - pose[:, cols])
    return out


def _contact_dist(obj: SynthObject, obj_pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(T, N, 3) world points -> (T, N) unsigned distance to the posed object surface; exact for
    points within 5 cm of the object's bounding box, the (smaller) box distance beyond."""
    from cari4d.geometry.mesh_query import closest_points

    Pinv = np.linalg.inv(obj_pose)
    local = transform(Pinv, pts)
    T, N = local.shape[:2]
    flat = local.reshape(-1, 3)
    # Only points near the bounding box need an exact query.
    lo, hi = obj.vertices.min(0), obj.vertices.max(0)
    box_d = np.linalg.norm(np.maximum(np.maximum(lo - flat, flat - hi), 0), axis=1)
    d = box_d.copy()
    near = box_d < 0.05
    if near.any():
        _, _, dist = closest_points(flat[near], obj.vertices, obj.faces)
        d[near] = dist
    return d.reshape(T, N)


def _attached_object_pose(tl: Timeline, palms: np.ndarray, T: int) -> np.ndarray:
    """(T, 4, 4) object poses: the script's, except where a hand holds the object (``tl.attach``
    1: both hands, 2: one), where the object follows the hands rigidly."""
    # Rigid attachment: object pose = hand frame x the offset measured at the grasp frame.
    obj_pose = tl.obj_pose.copy()
    att = tl.attach
    for mode in (1, 2):
        idx = np.flatnonzero(att == mode)
        if len(idx) == 0:
            continue
        if mode == 1:
            o = 0.5 * (palms[:, 0] + palms[:, 1])
            xa = palms[:, 1] - palms[:, 0]
            xa /= np.linalg.norm(xa, axis=-1, keepdims=True)
            za = np.array([0.0, 0.0, 1.0]) - xa[:, 2:3] * xa
            za /= np.linalg.norm(za, axis=-1, keepdims=True)
            M = np.stack([xa, np.cross(za, xa), za], -1)
            if tl.roll is not None:  # a turn about the grasp axis: the wrists turn, the palms stay
                M = M @ rotvec_to_mat(tl.roll[:, None] * np.array([1.0, 0.0, 0.0]))
            H = pose_matrix(M, o)
        else:
            # One hand: the palm point is fixed in the object frame and the orientation follows the
            # script (the IK leaves the hand's twist about the palm normal free, which would
            # otherwise tip the object over).
            H = pose_matrix(tl.obj_pose[:, :3, :3] @ np.linalg.inv(tl.obj_pose[idx[0], :3, :3]), palms[:, 1])
        for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
            g = run[0]
            offset = np.linalg.inv(H[g]) @ tl.obj_pose[g]
            obj_pose[run] = H[run] @ offset
            # After release the object stays where the hands left it.
            after = np.arange(run[-1] + 1, T)
            if len(after):
                obj_pose[after] = obj_pose[run[-1]]
                obj_pose[after, 2, 3] = tl.obj_pose[-1, 2, 3]
    return obj_pose


def animate(obj: SynthObject, body, interaction: str | None = None, frames: int = 150,
            seed: int | np.random.Generator = 0, cfg: MotionConfig | None = None,
            shape: np.ndarray | None = None) -> Motion:
    """Script ``interaction`` with ``obj`` for ``frames`` frames and solve the arms by IK.

    ``body``: a ``BodyModel`` (``cari4d.body.load_body_model("anny")``); ``shape`` its shape
    parameters (1, S) (random phenotype when None).
    """
    cfg = cfg or MotionConfig()
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if interaction is None:
        interaction = str(rng.choice(FAMILY_INTERACTIONS[obj.family]))
    if interaction not in INTERACTIONS:
        raise ValueError(f"unknown interaction {interaction!r}; choose one of {', '.join(INTERACTIONS)}")
    if shape is None:
        shape = np.array([[rng.uniform(0, 1), rng.uniform(0.45, 0.75), rng.uniform(0.3, 0.7),
                           rng.uniform(0.3, 0.7), rng.uniform(0.35, 0.75), rng.uniform(0.4, 0.6)]])
    T = int(frames)
    if T < MIN_FRAMES:
        raise InputError(f"a synthetic sequence needs at least {MIN_FRAMES} frames (got {T}); "
                         f"pass --frames {MIN_FRAMES} or more.")
    rig = _Rig(body, shape)
    tl = script(obj, interaction, T, rng, cfg)
    go, pose, transl, amp = _base_pose(rig, tl, rng, cfg.fps)

    curl = np.zeros((T, 2, 5))
    grip = tl.weight * (1 - tl.approach[:, None])
    curl[:] = (0.15 + cfg.grasp_curl * grip)[..., None]
    import torch

    hand_pose = body.finger_curl_to_hand_pose(torch.as_tensor(curl)).double().numpy()

    # Targets: palm keypoint just outside the grasp point, pre-grasp offset along the normal.
    off = cfg.palm_offset + 0.15 * tl.approach
    tgt_local = tl.grasp_local[None] + tl.normal_local[None] * off[:, None, None]
    targets = transform(tl.obj_pose, tgt_local)
    normals = np.einsum("tij,nj->tni", tl.obj_pose[:, :3, :3], tl.normal_local)
    starts = np.flatnonzero(np.diff(np.r_[0, (tl.attach > 0).astype(int)]) > 0)
    pose = _solve_ik(rig, go, pose, transl, hand_pose, targets, normals, tl.weight, cfg, must=starts)
    J = rig.joints(go, pose, transl, hand_pose)
    palms, _, _ = rig.palm_frames(J)
    # Whatever residual the IK leaves at a grasp is absorbed by the (still static) object: shift its
    # rest pose so the grasp point sits exactly under the palm; the contact is then exact.
    for g in starts:
        hands = tl.weight[g] > 0.5
        if hands.any():
            e = (palms[g, hands] - targets[g, hands]).mean(0)
            pre = np.arange((np.flatnonzero(tl.attach[:g] > 0)[-1] + 1) if (tl.attach[:g] > 0).any() else 0,
                            g + 1)
            tl.obj_pose[pre, :3, 3] += e
            targets[pre] += e

    obj_pose = _attached_object_pose(tl, palms, T)
    # Keep the object on or above its support after release (hands may leave it a few mm high).
    hp = np.concatenate([J[:, rig.hand_points[0]][:, None], J[:, rig.hand_points[1]][:, None]], 1)
    Tn, _, N, _ = hp.shape
    dist = _contact_dist(obj, obj_pose, hp.reshape(Tn, 2 * N, 3)).reshape(Tn, 2, N).min(-1)
    contacts = dist < cfg.contact_threshold
    act = (tl.weight > 1 - 1e-9) & (1 - tl.approach[:, None] > 0.5)  # targets fully blended in
    resid = np.where(act, np.linalg.norm(palms - targets, axis=-1), np.nan)
    params = rig.params(go, pose, transl, hand_pose)
    return Motion(params, J, obj_pose, contacts, dist, tl.statics, interaction, resid,
                  np.isin(tl.attach, (1, 2)), amp)
