"""The interaction scripts of the synthetic motions: per-frame root path, heading, crouch, scripted
object pose and hand targets of each interaction (lift and carry, one hand, push, rotate), and the
small rigid-motion helpers they are written with. `cari4d.synth.motion` poses the body on them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cari4d.synth.objects import SynthObject


def smooth(x: np.ndarray) -> np.ndarray:
    """0 -> 1 with zero velocity and acceleration at both ends (the minimum-jerk profile)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10 - 15 * x + 6 * x * x)


def ramp(t: np.ndarray, a: float, b: float) -> np.ndarray:
    return smooth((t - a) / max(b - a, 1e-9))


def rz(a) -> np.ndarray:
    a = np.asarray(a, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def pose_matrix(R, t) -> np.ndarray:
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


def transform(P: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...nj->...ni", P[..., :3, :3], pts) + P[..., None, :3, 3]


def rotvec_to_mat(rv: np.ndarray) -> np.ndarray:
    import roma
    import torch

    return roma.rotvec_to_rotmat(torch.as_tensor(rv, dtype=torch.float64)).numpy()




@dataclass
class Timeline:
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
    # (T,) radians the object is turned about the axis through the two grasp points (interaction
    # "turn"): the two-hand attachment cannot see it in the palms' positions, only in the wrists
    roll: np.ndarray | None = None


def _walk_path(p0, p1, n):
    s = smooth(np.linspace(0, 1, n))[:, None]
    return p0 + (p1 - p0) * s


def _rest_pose_on(obj: SynthObject, xy, yaw, support_h: float) -> np.ndarray:
    z = support_h + obj.extents[2] / 2 - obj.vertices[:, 2].min() - obj.extents[2] / 2
    return pose_matrix(rz(yaw), [xy[0], xy[1], z])


def _pedestal(xy, yaw, size_xy, h, rng):
    import trimesh

    m = trimesh.creation.box([size_xy, size_xy, h])
    v = transform(pose_matrix(rz(yaw), [xy[0], xy[1], h / 2]), m.vertices[None])[0]
    col = np.tile((rng.uniform(0.35, 0.6, 3) * 255).astype(np.uint8), (len(v), 1))
    return (v, np.asarray(m.faces), col)


@dataclass
class _Tracks:
    """The per-frame quantities a script writes, phase after phase."""

    root: np.ndarray  # (T, 2)
    heading: np.ndarray  # (T,)
    crouch: np.ndarray  # (T,)
    weight: np.ndarray  # (T, 2)
    approach: np.ndarray  # (T,)
    attach: np.ndarray  # (T,)
    obj_pose: np.ndarray  # (T, 4, 4)
    roll: np.ndarray | None = None  # (T,) see Timeline.roll


@dataclass
class _Setting:
    """What the phases of one script share: its frames' times and the scene's fixed quantities."""

    t: np.ndarray  # (T,) in [0, 1]
    obj: SynthObject
    interaction: str
    one: bool  # one hand
    heading0: float  # facing the object
    f0: np.ndarray  # (2,) that direction
    rest0: np.ndarray  # (4, 4) the object's rest pose
    stand: np.ndarray  # (2,) where the person stands to grasp
    stand_d: float
    grasp: np.ndarray  # (2, 3) object-frame grasp points
    hands: list  # the hands that grasp
    low: float = 0.0  # crouch needed to reach the grasp height
    grasp_z: float = 0.0
    g0: float = 0.0  # grasp time


def script(obj: SynthObject, interaction: str, T: int, rng, cfg) -> Timeline:
    """The timeline of ``interaction`` with ``obj`` over ``T`` frames (random draws from ``rng``)."""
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
    grasp, normal = _grasp_points(obj, interaction, one)

    stand_d = max(-grasp[:, 1].min(), 0.0) + (0.42 if one else 0.36) + (0.05 if interaction == "push" else 0)
    if not one and interaction != "push":  # room for the body in front of a wide object
        stand_d = max(stand_d, ext[1] / 2 + 0.25)
    stand = -f0 * stand_d
    # Short walks: the phases are about a second long, and a person covers about a metre per
    # second (longer walks would need a cadence beyond the recording's).
    start = stand - f0 * rng.uniform(0.4, 0.8) + np.array([-f0[1], f0[0]]) * rng.uniform(-0.25, 0.25)
    tr = _Tracks(np.zeros((T, 2)), np.full(T, heading0), np.zeros(T), np.zeros((T, 2)), np.ones(T),
                 np.zeros(T, int), np.repeat(rest0[None], T, 0))
    st = _Setting(t, obj, interaction, one, heading0, f0, rest0, stand, stand_d, grasp, [1] if one else [0, 1])
    _approach(tr, st, start)
    if interaction in ("lift_carry", "rotate", "one_hand", "turn"):
        _hold_and_put_down(tr, st, rng, cfg)
    else:
        _push(tr, st, rng)
    return Timeline(T, tr.root, tr.heading, np.clip(tr.crouch, 0, 1), tr.obj_pose, tr.weight, tr.approach,
                    tr.attach, grasp, normal, statics, tr.roll)


def _grasp_points(obj: SynthObject, interaction: str, one: bool):
    """(grasp (2, 3), normal (2, 3)): object-frame hand targets and their surface normals."""
    ext = obj.extents
    if interaction == "push":
        # Palms on the near (-y) face, at a height a standing person pushes comfortably.
        zg = min(obj.vertices[:, 2].max() - 0.03, obj.vertices[:, 2].min() + 0.95)
        xg = min(ext[0] * 0.3, 0.2)
        near = obj.vertices[:, 1].min()
        return np.array([[-xg, near, zg], [xg, near, zg]]), np.array([[0, -1.0, 0], [0, -1.0, 0]])
    if one:
        return np.stack([obj.one_hand, obj.one_hand]), np.stack([obj.normal_one, obj.normal_one])
    return obj.two_hand.copy(), obj.normals_two.copy()


def _seg(t, a, b):
    return (t >= a) & (t <= b)


def _approach(tr: _Tracks, st: _Setting, start) -> None:
    """Walk to the stand point (heading turns from the walking direction to the object), reach."""
    t = st.t
    a_end = 0.22
    s = _seg(t, 0, a_end)
    tr.root[s] = _walk_path(start, st.stand, int(s.sum()))
    d = st.stand - start
    walk_h = np.arctan2(d[1], d[0])
    dh = (st.heading0 - walk_h + np.pi) % (2 * np.pi) - np.pi
    tr.heading[s] = walk_h + dh * ramp(t[s], a_end * 0.6, a_end)
    tr.root[t > a_end] = st.stand
    st.grasp_z = st.rest0[2, 3] + st.grasp[:, 2].max()
    st.low = float(np.clip((1.05 - st.grasp_z) / 0.75, 0.0, 1.0))  # crouch needed to reach this height
    r0, r1 = a_end, a_end + 0.12  # reach
    tr.crouch += st.low * ramp(t, r0, r1)
    for h in st.hands:  # the arm leaves its swing over about half a second, before the approach ends
        tr.weight[:, h] = ramp(t, r0 - 0.06, r0 + 0.06)
    tr.approach[:] = 1 - ramp(t, r0 + 0.02, r1)
    st.g0 = r1  # grasp frame


def _carry(tr: _Tracks, st: _Setting, rng, l1: float) -> float:
    """Walk an arc of constant curvature while turning; returns the time the carry ends."""
    t, heading0 = st.t, st.heading0
    c0, c1 = l1, 0.72
    turn = rng.choice([-1, 1]) * rng.uniform(0.5, 1.6)
    dist = rng.uniform(0.4, 0.9)
    sc = _seg(t, c0, c1)
    u = smooth((t[sc] - c0) / (c1 - c0))
    tr.heading[sc] = heading0 + turn * u
    tr.heading[t > c1] = heading0 + turn
    # Arc of constant curvature from the stand point.
    th = heading0 + turn * u
    k = turn / dist
    xs = np.where(abs(k) > 1e-6, (np.sin(th) - np.sin(heading0)) / k, np.cos(heading0) * dist * u)
    ys = np.where(abs(k) > 1e-6, -(np.cos(th) - np.cos(heading0)) / k, np.sin(heading0) * dist * u)
    tr.root[sc] = st.stand + np.stack([xs, ys], -1)
    tr.root[t > c1] = tr.root[sc][-1]
    return c1


def _hold_pose(tr: _Tracks, st: _Setting, rng, hold_z: float, l1: float):
    """(T, 4, 4) poses of the held object: it turns with the body about the pelvis, spun or tilted
    in a rotate / one-hand script; and its rotations (T, 3, 3)."""
    t, one, ext, rest0, stand = st.t, st.one, st.obj.extents, st.rest0, st.stand
    T = len(t)
    R_turn = rz(tr.heading - st.heading0)
    # Object centre relative to the stand point, rotated with the body about the pelvis.
    # Carried a little closer to the body than it stood.
    k = max(0.85, (ext[1] / 2 + 0.22) / st.stand_d) if not one else 0.85
    rel_c = np.array([(rest0[0, 3] - stand[0]) * k, (rest0[1, 3] - stand[1]) * k, 0.0])
    hold_pos = np.einsum("tij,j->ti", R_turn, rel_c) + np.c_[tr.root, np.full(T, hold_z)]
    hold_R = np.einsum("tij,jk->tik", R_turn, rest0[:3, :3])
    spin = np.zeros(T)
    if st.interaction == "rotate" or one:
        amp = rng.choice([-1, 1]) * rng.uniform(0.6, 1.2)
        spin = amp * (ramp(t, l1, l1 + 0.15) - ramp(t, l1 + 0.25, l1 + 0.4))
        if one:  # tilt the object as when pouring or inspecting it
            ax = np.array([np.cos(st.heading0), np.sin(st.heading0), 0.0])
            Rs = rotvec_to_mat(spin[:, None] * 0.5 * ax)
        else:
            Rs = rz(spin)
        hold_R = np.einsum("tij,tjk->tik", Rs, hold_R)
    return pose_matrix(hold_R, hold_pos), hold_R


def _turn(tr: _Tracks, st: _Setting, rng, hold: np.ndarray, start: float, fps: float,
          degrees: float | None = None) -> np.ndarray:
    """The held poses ``hold`` (T, 4, 4) turned by ``degrees`` (default drawn in 90-180, either way)
    in 1-2 s from ``start`` about the axis through the two grasp points, as hands turn a box over;
    the turn is kept. Records the angle in ``tr.roll``."""
    T = len(st.t)
    sign, drawn = rng.choice([-1, 1]), rng.uniform(90.0, 180.0)  # both drawn: a seed's stream is kept
    amp = sign * np.radians(drawn if degrees is None else degrees)
    span = rng.uniform(1.0, 2.0) * fps / max(T - 1, 1)
    tr.roll = amp * ramp(st.t, start, start + span)
    ends = transform(hold, st.grasp[None].repeat(T, 0))  # (T, 2, 3) the grasp points held
    axis = ends[:, 1] - ends[:, 0]
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    pivot = ends.mean(1)
    from cari4d.geometry.rotations import turn_about

    return turn_about(rotvec_to_mat(tr.roll[:, None] * axis), pivot) @ hold


def _hold_and_put_down(tr: _Tracks, st: _Setting, rng, cfg) -> None:
    """Lift the object (both hands or one), carry it along an arc (lift_carry) or spin it in place
    (rotate, one_hand), put it down, release and step back."""
    t, one, obj, rest0, low = st.t, st.one, st.obj, st.rest0, st.low
    carry = st.interaction == "lift_carry"
    tr.attach[t >= st.g0] = 2 if one else 1
    l0, l1 = st.g0, st.g0 + 0.12
    lift = ramp(t, l0, l1)
    tr.crouch -= low * lift
    up = 0.25 if one else 0.15
    hold_h = 0.95 + obj.extents[2] * 0.3 if not one else st.grasp_z + up
    hold_z = max(hold_h, rest0[2, 3] + up)
    c1 = _carry(tr, st, rng, l1) if carry else l1
    hold, hold_R = _hold_pose(tr, st, rng, hold_z, l1)
    p_end = c1 + 0.13 if carry else min(l1 + 0.45, 0.85)
    # Put down: back to the support (a new pedestal if it had one) under the hold position.
    down_at = hold[-1].copy() if carry else rest0.copy()
    if st.interaction == "turn":  # put down as turned, its lowest point where it stood
        hold = _turn(tr, st, rng, hold, l1 + 0.02, cfg.fps, cfg.turn_deg)
        hold_R = hold[:, :3, :3]
        p_end = 0.88
        bottom = lambda R: (obj.vertices @ R.T)[:, 2].min()  # noqa: E731
        down_at[:3, :3] = hold_R[-1]
        down_at[2, 3] = rest0[2, 3] + bottom(rest0[:3, :3]) - bottom(hold_R[-1])
    low_put = low
    if carry:
        # Put down on the floor: a second pedestal would stand between camera and person.
        down_at[:3, :3] = hold_R[-1]
        down_at[2, 3] = -obj.vertices[:, 2].min()
        low_put = float(np.clip((1.05 - down_at[2, 3] - st.grasp[:, 2].max()) / 0.75, 0.0, 1.0))
    put = ramp(t, p_end - 0.12, p_end)
    lift_s = lift[:, None, None]
    obj_pose = rest0[None] * (1 - lift_s) + hold * lift_s
    # The hold orientation starts equal to the rest one (spins begin after the lift).
    obj_pose[:, :3, :3] = np.where(lift_s > 0, hold[:, :3, :3], rest0[:3, :3])
    down = put[:, None, None]
    obj_pose = np.where(down > 0, obj_pose * (1 - down) + down_at[None] * down, obj_pose)
    obj_pose[:, :3, :3] = np.where(down > 0, hold[:, :3, :3], obj_pose[:, :3, :3])
    obj_pose[t >= p_end] = down_at
    tr.obj_pose = obj_pose
    tr.crouch += low_put * put * (1 - ramp(t, p_end + 0.02, p_end + 0.12))
    rel_end = p_end + 0.02
    _release(tr, st, rel_end)
    # Step back after the release.
    back = ramp(t, rel_end + 0.04, rel_end + 0.14)
    hb = tr.heading[-1]
    tr.root = tr.root - back[:, None] * 0.3 * np.stack([np.cos(hb), np.sin(hb)])[None]


def _release(tr: _Tracks, st: _Setting, rel_end: float) -> None:
    t = st.t
    tr.attach[t > rel_end] = 0
    for h in st.hands:
        tr.weight[:, h] *= 1 - ramp(t, rel_end, rel_end + 0.12)
    tr.approach = np.maximum(tr.approach, ramp(t, rel_end, rel_end + 0.06))


def _push(tr: _Tracks, st: _Setting, rng) -> None:
    """Push the object along the floor away from the person, release and step back."""
    t, f0 = st.t, st.f0
    tr.attach[t >= st.g0] = 3
    p1 = 0.8
    dist = rng.uniform(0.5, 1.0)
    u = ramp(t, st.g0, p1)
    tr.root = tr.root + u[:, None] * dist * f0
    tr.obj_pose = st.rest0[None].repeat(len(t), 0)
    tr.obj_pose[:, :2, 3] += u[:, None] * dist * f0
    rel_end = p1 + 0.02
    _release(tr, st, rel_end)
    back = ramp(t, rel_end + 0.04, rel_end + 0.14)
    tr.root = tr.root - back[:, None] * 0.35 * f0[None]
