"""Scripted human-object interactions with inverse kinematics, in a z-up world frame.

World frame: metres, z up, floor at z = 0. The body model is posed directly in this frame (its
``global_orient`` / ``transl`` are world quantities here); ``generate.py`` moves everything into
the camera frame with one rigid transform, which the model's convention allows exactly.

An interaction is a timeline of per-frame quantities (root path, heading, crouch, scripted object
pose, hand targets). Arms and upper spine are then solved per frame by damped Gauss-Newton on
finite-difference Jacobians (one batched joints-only forward per iteration: the model's per-call
overhead dominates, so a few big batches beat hundreds of small Adam steps). During a grasp the
object is rigidly attached to the hand frame measured at the grasp frame, so the GT object motion
follows the actual hands; contacts are hand-point-to-surface distances below a threshold.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cari4d.core.errors import InputError
from cari4d.synth.objects import SynthObject

INTERACTIONS = ("lift_carry", "one_hand", "push", "rotate")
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
    ik_reg: float = 0.02  # pull towards the scripted arm pose (per radian)
    ik_normal_weight: float = 0.04  # palm normal against the surface normal
    fd_eps: float = 1e-3
    walk_speed: float = 1.0  # m/s
    stride: float = 1.3  # metres per gait cycle (two steps)
    pedestal_below: float = 0.3  # objects lower than this start on a pedestal (m)
    grasp_curl: float = 0.45  # finger curl (rad) while gripping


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


# ------------------------------------------------------------------------------ helpers


def _smooth(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _ramp(t: np.ndarray, a: float, b: float) -> np.ndarray:
    return _smooth((t - a) / max(b - a, 1e-9))


def _rz(a) -> np.ndarray:
    a = np.asarray(a, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def _pose(R, t) -> np.ndarray:
    R, t = np.asarray(R, float), np.asarray(t, float)
    P = np.zeros(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]) + (4, 4))
    P[..., :3, :3], P[..., :3, 3], P[..., 3, 3] = R, t, 1.0
    return P


def body_world_rotation(heading: np.ndarray) -> np.ndarray:
    """(T,) heading (facing direction angle in the floor plane) -> (T, 3, 3) rotation taking the
    model's canonical frame (x: body's left, y: down, z: backwards) to the world."""
    f = np.stack([np.cos(heading), np.sin(heading), np.zeros_like(heading)], -1)
    u = np.broadcast_to([0.0, 0.0, 1.0], f.shape)
    left = np.cross(u, f)
    return np.stack([left, -u, -f], -1)


def _transform(P: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...nj->...ni", P[..., :3, :3], pts) + P[..., None, :3, 3]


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


def _rotvec_to_mat(rv: np.ndarray) -> np.ndarray:
    import roma
    import torch

    return roma.rotvec_to_rotmat(torch.as_tensor(rv, dtype=torch.float64)).numpy()


def _mat_to_rotvec(R: np.ndarray) -> np.ndarray:
    import roma
    import torch

    return roma.rotmat_to_rotvec(torch.as_tensor(R, dtype=torch.float64)).numpy()


# ------------------------------------------------------------------------------ the script


@dataclass
class _Timeline:
    T: int
    root_xy: np.ndarray  # (T, 2)
    heading: np.ndarray  # (T,)
    crouch: np.ndarray  # (T,)
    obj_pose: np.ndarray  # (T, 4, 4) scripted object pose (world)
    weight: np.ndarray  # (T, 2) hand target weights in [0, 1]
    approach: np.ndarray  # (T,) 0 at the surface .. 1 far: pre-grasp offset along the normal
    attach: np.ndarray  # (T,) 0 none, 1 two hands, 2 right hand, 3 scripted (push)
    grasp_local: np.ndarray  # (2, 3) object-frame targets (left, right)
    normal_local: np.ndarray  # (2, 3)
    statics: list


def _walk_path(p0, p1, n):
    s = _smooth(np.linspace(0, 1, n))[:, None]
    return p0 + (p1 - p0) * s


def _rest_pose_on(obj: SynthObject, xy, yaw, support_h: float) -> np.ndarray:
    z = support_h + obj.extents[2] / 2 - obj.vertices[:, 2].min() - obj.extents[2] / 2
    return _pose(_rz(yaw), [xy[0], xy[1], z])


def _pedestal(xy, yaw, size_xy, h, rng):
    import trimesh

    m = trimesh.creation.box([size_xy, size_xy, h])
    v = _transform(_pose(_rz(yaw), [xy[0], xy[1], h / 2]), m.vertices[None])[0]
    col = np.tile((rng.uniform(0.35, 0.6, 3) * 255).astype(np.uint8), (len(v), 1))
    return (v, np.asarray(m.faces), col)


def _script(obj: SynthObject, interaction: str, T: int, rng, cfg: MotionConfig) -> _Timeline:
    t = np.linspace(0.0, 1.0, T)
    ext = obj.extents
    yaw0 = rng.uniform(-np.pi, np.pi)
    heading0 = yaw0 + np.pi / 2  # the person faces the object's +y from its -y side
    f0 = np.array([np.cos(heading0), np.sin(heading0)])
    statics = []
    one = interaction == "one_hand"
    support = 0.0
    if (ext[2] < cfg.pedestal_below or one) and interaction != "push":
        support = float(np.clip(rng.uniform(0.75, 0.9) - (obj.one_hand[2] - obj.vertices[:, 2].min()
                                                            if one else ext[2] * 0.6), 0.35, 0.9))
        statics.append(_pedestal([0, 0], yaw0, max(ext[0], ext[1]) + 0.1, support, rng))
    rest0 = _rest_pose_on(obj, [0.0, 0.0], yaw0, support)

    if interaction == "push":
        # Palms on the near (-y) face, at a height a standing person pushes comfortably.
        zg = min(obj.vertices[:, 2].max() - 0.03, obj.vertices[:, 2].min() + 0.95)
        xg = min(ext[0] * 0.3, 0.2)
        near = obj.vertices[:, 1].min()
        grasp = np.array([[-xg, near, zg], [xg, near, zg]])
        normal = np.array([[0, -1.0, 0], [0, -1.0, 0]])
    elif one:
        grasp = np.stack([obj.one_hand, obj.one_hand])
        normal = np.stack([obj.normal_one, obj.normal_one])
    else:
        grasp, normal = obj.two_hand.copy(), obj.normals_two.copy()

    stand_d = max(-grasp[:, 1].min(), 0.0) + (0.42 if one else 0.36) + (0.05 if interaction == "push" else 0)
    if not one and interaction != "push":  # room for the body in front of a wide object
        stand_d = max(stand_d, ext[1] / 2 + 0.25)
    stand = -f0 * stand_d
    start = stand - f0 * rng.uniform(0.5, 1.1) + np.array([-f0[1], f0[0]]) * rng.uniform(-0.4, 0.4)
    root = np.zeros((T, 2))
    heading = np.full(T, heading0)
    crouch = np.zeros(T)
    weight = np.zeros((T, 2))
    approach = np.ones(T)
    attach = np.zeros(T, int)
    obj_pose = np.repeat(rest0[None], T, 0)

    def seg(a, b):
        return (t >= a) & (t <= b)

    # Approach: walk to the stand point (heading turns from the walking direction to the object).
    a_end = 0.22
    s = seg(0, a_end)
    root[s] = _walk_path(start, stand, int(s.sum()))
    d = stand - start
    walk_h = np.arctan2(d[1], d[0])
    dh = (heading0 - walk_h + np.pi) % (2 * np.pi) - np.pi
    heading[s] = walk_h + dh * _ramp(t[s], a_end * 0.6, a_end)
    root[t > a_end] = stand
    hands = [1] if one else [0, 1]
    grasp_z = rest0[2, 3] + grasp[:, 2].max()
    low = float(np.clip((1.05 - grasp_z) / 0.75, 0.0, 1.0))  # crouch needed to reach this height
    r0, r1 = a_end, a_end + 0.12  # reach
    crouch += low * _ramp(t, r0, r1)
    for h in hands:
        weight[:, h] = _ramp(t, r0, r0 + 0.05)
    approach[:] = 1 - _ramp(t, r0 + 0.02, r1)
    g0 = r1  # grasp frame

    if interaction in ("lift_carry", "rotate", "one_hand"):
        attach[t >= g0] = 2 if one else 1
        l0, l1 = g0, g0 + 0.12
        lift = _ramp(t, l0, l1)
        crouch -= low * lift
        up = 0.25 if one else 0.15
        hold_h = 0.95 + ext[2] * 0.3 if not one else grasp_z + up
        hold_z = max(hold_h, rest0[2, 3] + up)
        if interaction == "lift_carry":
            c0, c1 = l1, 0.72
            turn = rng.choice([-1, 1]) * rng.uniform(0.5, 1.6)
            dist = rng.uniform(0.6, 1.4)
            sc = seg(c0, c1)
            u = _smooth((t[sc] - c0) / (c1 - c0))
            heading[sc] = heading0 + turn * u
            heading[t > c1] = heading0 + turn
            # Arc of constant curvature from the stand point.
            th = heading0 + turn * u
            k = turn / dist
            xs = np.where(abs(k) > 1e-6, (np.sin(th) - np.sin(heading0)) / k, np.cos(heading0) * dist * u)
            ys = np.where(abs(k) > 1e-6, -(np.cos(th) - np.cos(heading0)) / k, np.sin(heading0) * dist * u)
            root[sc] = stand + np.stack([xs, ys], -1)
            root[t > c1] = root[sc][-1]
        else:
            c1 = l1
        R_turn = _rz(heading - heading0)
        # Object centre relative to the stand point, rotated with the body about the pelvis.
        # Carried a little closer to the body than it stood.
        k = max(0.85, (ext[1] / 2 + 0.22) / stand_d) if not one else 0.85
        rel_c = np.array([(rest0[0, 3] - stand[0]) * k, (rest0[1, 3] - stand[1]) * k, 0.0])
        hold_pos = np.einsum("tij,j->ti", R_turn, rel_c) + np.c_[root, np.full(T, hold_z)]
        hold_R = np.einsum("tij,jk->tik", R_turn, rest0[:3, :3])
        spin = np.zeros(T)
        if interaction == "rotate" or one:
            amp = rng.choice([-1, 1]) * rng.uniform(0.6, 1.2)
            spin = amp * (_ramp(t, l1, l1 + 0.15) - _ramp(t, l1 + 0.25, l1 + 0.4))
            if one:  # tilt the object as when pouring or inspecting it
                ax = np.array([np.cos(heading0), np.sin(heading0), 0.0])
                Rs = _rotvec_to_mat(spin[:, None] * 0.5 * ax)
            else:
                Rs = _rz(spin)
            hold_R = np.einsum("tij,tjk->tik", Rs, hold_R)
        hold = _pose(hold_R, hold_pos)
        p_end = c1 + 0.13 if interaction == "lift_carry" else min(l1 + 0.45, 0.85)
        # Put down: back to the support (a new pedestal if it had one) under the hold position.
        down_at = hold[-1].copy() if interaction == "lift_carry" else rest0.copy()
        low_put = low
        if interaction == "lift_carry":
            # Put down on the floor: a second pedestal would stand between camera and person.
            down_at[:3, :3] = hold_R[-1]
            down_at[2, 3] = -obj.vertices[:, 2].min()
            low_put = float(np.clip((1.05 - down_at[2, 3] - grasp[:, 2].max()) / 0.75, 0.0, 1.0))
        put = _ramp(t, p_end - 0.12, p_end)
        lift_s = lift[:, None, None]
        obj_pose = rest0[None] * (1 - lift_s) + hold * lift_s
        # The hold orientation starts equal to the rest one (spins begin after the lift).
        obj_pose[:, :3, :3] = np.where(lift_s > 0, hold[:, :3, :3], rest0[:3, :3])
        down = put[:, None, None]
        obj_pose = np.where(down > 0, obj_pose * (1 - down) + down_at[None] * down, obj_pose)
        obj_pose[:, :3, :3] = np.where(down > 0, hold[:, :3, :3], obj_pose[:, :3, :3])
        obj_pose[t >= p_end] = down_at
        crouch += low_put * put * (1 - _ramp(t, p_end + 0.02, p_end + 0.12))
        rel_end = p_end + 0.02
        attach[t > rel_end] = 0
        for h in hands:
            weight[:, h] *= 1 - _ramp(t, rel_end, rel_end + 0.06)
        approach = np.maximum(approach, _ramp(t, rel_end, rel_end + 0.06))
        # Step back after the release.
        back = _ramp(t, rel_end + 0.04, rel_end + 0.14)
        hb = heading[-1]
        root = root - back[:, None] * 0.3 * np.stack([np.cos(hb), np.sin(hb)])[None]
    else:  # push
        attach[t >= g0] = 3
        p1 = 0.8
        dist = rng.uniform(0.5, 1.0)
        u = _ramp(t, g0, p1)
        root = root + u[:, None] * dist * f0
        obj_pose = rest0[None].repeat(T, 0)
        obj_pose[:, :2, 3] += u[:, None] * dist * f0
        rel_end = p1 + 0.02
        attach[t > rel_end] = 0
        for h in hands:
            weight[:, h] *= 1 - _ramp(t, rel_end, rel_end + 0.06)
        approach = np.maximum(approach, _ramp(t, rel_end, rel_end + 0.06))
        back = _ramp(t, rel_end + 0.04, rel_end + 0.14)
        root = root - back[:, None] * 0.35 * f0[None]
    return _Timeline(T, root, heading, np.clip(crouch, 0, 1), obj_pose, weight, approach, attach,
                     grasp, normal, statics)


# ------------------------------------------------------------------------------ poses


def _base_pose(rig: _Rig, tl: _Timeline, rng) -> np.ndarray:
    """(T, P, 3) scripted pose: relaxed arms, gait from the root path, crouch."""
    T, P = tl.T, rig.P
    pose = np.zeros((T, P, 3))
    ix = rig.pidx
    arm_down = rng.uniform(0.9, 1.15)
    pose[:, ix["upperarm01.L"], 2] = arm_down
    pose[:, ix["upperarm01.R"], 2] = -arm_down
    pose[:, ix["lowerarm01.L"], 0] = -0.25
    pose[:, ix["lowerarm01.R"], 0] = -0.25
    # Gait phase from the distance walked plus heading changes (turning in place steps too).
    step = np.r_[0.0, np.linalg.norm(np.diff(tl.root_xy, axis=0), axis=1)]
    step += np.r_[0.0, np.abs(np.diff(tl.heading))] * 0.25
    phase = 2 * np.pi * np.cumsum(step) / 1.3
    # "full" then centre-crop: "same" returns the kernel's length when T < 5.
    speed = np.convolve(step, np.ones(5) / 5, "full")[2:2 + T] * 30.0
    amp = np.clip(speed / 0.8, 0, 1) * 0.42
    sphi = np.sin(phase)
    pose[:, ix["upperleg01.L"], 0] = -amp * sphi
    pose[:, ix["upperleg01.R"], 0] = amp * sphi
    pose[:, ix["lowerleg01.L"], 0] = amp * 1.4 * np.maximum(0, np.sin(phase - 0.9))
    pose[:, ix["lowerleg01.R"], 0] = amp * 1.4 * np.maximum(0, np.sin(phase + np.pi - 0.9))
    pose[:, ix["upperarm01.L"], 0] += 0.6 * amp * sphi
    pose[:, ix["upperarm01.R"], 0] -= 0.6 * amp * sphi
    c = tl.crouch
    for s in ("L", "R"):
        pose[:, ix[f"upperleg01.{s}"], 0] += -1.25 * c
        pose[:, ix[f"lowerleg01.{s}"], 0] += 1.7 * c
        pose[:, ix[f"foot.{s}"], 0] += -0.45 * c
    pose[:, ix["spine05"], 0] += 0.35 * c
    pose[:, ix["spine03"], 0] += 0.2 * c
    pose[:, ix["neck01"], 0] += -0.2 * c
    return pose


def _ground(rig: _Rig, go, pose, root_xy) -> np.ndarray:
    """(T, 3) pelvis translations that put the lowest foot point on the floor and the feet's mean
    on ``root_xy`` (T, 2)."""
    T = len(go)
    J = rig.joints(go, pose, np.zeros((T, 3)))
    feet = J[:, rig.feet]
    tr = np.zeros((T, 3))
    tr[:, 2] = -feet[..., 2].min(1)
    # The root path is where the feet are: the pelvis moves back over them when crouching.
    tr[:, :2] = root_xy - feet[..., :2].mean(1)
    return tr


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
    """IK on the arm and upper-spine bones of every frame with an active target.

    Solves keyframes (every ``ik_keyframe_step``-th active frame, run ends and ``must`` frames),
    interpolates between them, then re-solves any frame whose palm misses its target by more than
    3 mm (neighbouring keyframes may sit on different arm configurations).
    targets/normals (T, 2, 3) world, weights (T, 2). Returns the updated (T, P, 3) pose."""
    active = np.flatnonzero(weights.max(1) > 1e-3)
    if len(active) == 0:
        return pose
    runs = np.split(active, np.flatnonzero(np.diff(active) > 1) + 1)
    keys = np.r_[active[:: cfg.ik_keyframe_step], [r[0] for r in runs], [r[-1] for r in runs]]
    if must is not None:
        keys = np.r_[keys, np.intersect1d(must, active)]
    keys = np.unique(keys)
    cols = rig.ik_cols
    n = len(cols) * 3
    x = _lm(rig, go, pose, transl, hand_pose, targets, normals, weights, keys,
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
    err = (np.linalg.norm(palms - targets[active], axis=-1) * (weights[active] > 0.5)).max(1)
    bad = active[err > 0.003]
    if len(bad):
        # Start from the better of the interpolated and the scripted pose.
        x2 = _lm(rig, go, pose, transl, hand_pose, targets, normals, weights, bad,
                 out[bad][:, cols].reshape(len(bad), n), cfg)
        out[bad[:, None], cols[None]] = x2.reshape(len(bad), len(cols), 3)
    return out


def _contact_dist(obj: SynthObject, obj_pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(T, N, 3) world points -> (T, N) unsigned distance to the posed object surface; exact for
    points within 5 cm of the object's bounding box, the (smaller) box distance beyond."""
    from cari4d.geometry.mesh_query import closest_points

    Pinv = np.linalg.inv(obj_pose)
    local = _transform(Pinv, pts)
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
    tl = _script(obj, interaction, T, rng, cfg)
    R_wb = body_world_rotation(tl.heading)
    go = _mat_to_rotvec(R_wb)
    pose = _base_pose(rig, tl, rng)
    transl = _ground(rig, go, pose, tl.root_xy)

    curl = np.zeros((T, 2, 5))
    grip = tl.weight * (1 - tl.approach[:, None])
    curl[:] = (0.15 + cfg.grasp_curl * grip)[..., None]
    import torch

    hand_pose = body.finger_curl_to_hand_pose(torch.as_tensor(curl)).double().numpy()

    # Targets: palm keypoint just outside the grasp point, pre-grasp offset along the normal.
    off = cfg.palm_offset + 0.15 * tl.approach
    tgt_local = tl.grasp_local[None] + tl.normal_local[None] * off[:, None, None]
    targets = _transform(tl.obj_pose, tgt_local)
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
            H = _pose(np.stack([xa, np.cross(za, xa), za], -1), o)
        else:
            # One hand: the palm point is fixed in the object frame and the orientation follows the
            # script (the IK leaves the hand's twist about the palm normal free, which would
            # otherwise tip the object over).
            H = _pose(tl.obj_pose[:, :3, :3] @ np.linalg.inv(tl.obj_pose[idx[0], :3, :3]), palms[:, 1])
        for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
            g = run[0]
            offset = np.linalg.inv(H[g]) @ tl.obj_pose[g]
            obj_pose[run] = H[run] @ offset
            # After release the object stays where the hands left it.
            after = np.arange(run[-1] + 1, T)
            if len(after):
                obj_pose[after] = obj_pose[run[-1]]
                obj_pose[after, 2, 3] = tl.obj_pose[-1, 2, 3]
    # Keep the object on or above its support after release (hands may leave it a few mm high).
    hp = np.concatenate([J[:, rig.hand_points[0]][:, None], J[:, rig.hand_points[1]][:, None]], 1)
    Tn, _, N, _ = hp.shape
    dist = _contact_dist(obj, obj_pose, hp.reshape(Tn, 2 * N, 3)).reshape(Tn, 2, N).min(-1)
    contacts = dist < cfg.contact_threshold
    act = tl.weight * (1 - tl.approach[:, None]) > 0.5
    resid = np.where(act, np.linalg.norm(palms - targets, axis=-1), np.nan)
    params = rig.params(go, pose, transl, hand_pose)
    return Motion(params, J, obj_pose, contacts, dist, tl.statics, interaction, resid,
                  np.isin(tl.attach, (1, 2)))
