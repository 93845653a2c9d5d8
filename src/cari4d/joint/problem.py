"""What the joint optimisation's loop works on, built once before it: the variables (object pose
per frame, body and finger pose), the fixed targets of every term (contacts, 2D keypoints, mask
targets, the body proxy and its candidate pairs) and the state of one step's window.

`build_problem` fills a `JointProblem` in a fixed order: the body proxy and the hand skin both
attach points to the fast kinematics, and their indices depend on which came first.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from cari4d.joint.body_proxy import attach_hand_skin, fit_body_proxy, hand_skin_depth, make_joint_function


class StepTimer:
    """Seconds per named part of a step, when ``profile`` is on (CUDA work synchronised first)."""

    def __init__(self, profile: bool, device):
        self.profile, self.device = profile, device
        self.timings: dict[str, float] = {}

    def _sync(self) -> None:
        import torch

        if self.profile and self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def __call__(self, name: str, fn: Callable[[], Any]) -> Any:
        if not self.profile:
            return fn()
        import torch

        self._sync()
        t0 = time.perf_counter()
        with torch.profiler.record_function(name):  # a label for torch's profiler
            out = fn()
        self._sync()
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0
        return out


@dataclass
class Window:
    """One step's frames [s, e) and what every term of that step reads."""

    s: int
    e: int
    J: Any  # (B, J, 3) body joints, camera frame
    attached: Callable | None  # (frame, attached point) -> (M, 3) posed proxy / skin points, or None
    R: Any  # (B, 3, 3) object rotations
    tr: Any  # (B, 3) object translations
    Q: Any  # (B, N, 3) the dense object samples posed (mask, acceleration)
    zero: Any  # a 0 in the graph, the value of a term that is off
    pen_on: bool  # the penetration phase has begun
    nn_exact: bool  # the mask's nearest neighbours were searched exactly this step


@dataclass
class JointProblem:
    cfg: Any  # JointOptConfig
    camera: Any
    device: Any
    dtype: Any
    T: int
    timer: StepTimer
    # object: samples in the object frame (nested prefixes, one per term) and the pose variables
    P: Any = None
    R0: Any = None
    t0: Any = None
    rot: Any = None  # (T, 3) axis-angle delta, or (T, 3, 2) 6D rotation
    trans: Any = None
    # (T,) frame whose pose variables each frame uses: frames of one rest run (the object still,
    # untouched) share one pose, so nothing can move it inside the run; None: every frame its own
    tie: Any = None
    # (T, 4, 4) the tie frame's camera -> this frame's (a moving camera: a resting object is still in
    # the world, not in the camera), or None
    tie_motion: Any = None
    symmetric: bool = False
    P_contact: Any = None
    P_pen: Any = None
    n_dense: int = 0
    # body
    bp: Any = None  # BodyParams being optimised
    variables: list = field(default_factory=list)
    joints_fn: Callable | None = None
    fast: Any = None  # anny's fast kinematics, or None
    nJ: int = 0
    J0: Any = None  # (T, J, 3) initial joints of the body prior, or None
    # contact and hand penetration
    active: Any = None  # (T, 2) contacts the contact term pulls
    hand_idx: Any = None  # (2, P) hand contact points
    skin: Any = None  # (2, P) their depth under the skin, or None
    sdf: Any = None  # the object's SDFGrid, or None (open mesh or term off)
    near_hands: Any = None  # (T, 2) hands kept out of the object, or None
    hand_skin: Any = None  # (2, n) attached hand skin points, or None
    # observations
    kp: Any = None  # (uv, valid, joint index) of the 2D term, or None
    mt: Any = None  # MaskTargets, or None
    mask_tol: Any = None
    # penetration
    proxy: Any = None
    pairs: Any = None
    nn: Any = None  # NearestState, or None

    def object_pose(self, s: int, e: int):
        """(R (B, 3, 3), t (B, 3)) of frames [s, e)."""
        import roma

        idx = slice(s, e) if self.tie is None else self.tie[s:e]
        if self.cfg.rotation_param == "rotvec":
            R = roma.rotvec_to_rotmat(self.rot[idx]) @ self.R0[idx]
        else:
            R = roma.special_gramschmidt(self.rot[idx])
        tr = self.trans[idx]
        if self.tie_motion is not None:
            M = self.tie_motion[s:e]
            R, tr = M[:, :3, :3] @ R, (M[:, :3, :3] @ tr[..., None])[..., 0] + M[:, :3, 3]
        return R, tr

    def window_joints(self, s: int, e: int):
        return self.joints_fn(self.bp.frames(slice(s, e)))

    def window_state(self, s: int, e: int):
        """Joints (B, J, 3) of the window and a function posing attached proxy points (or None)."""
        w = self.bp.frames(slice(s, e))
        if self.fast is None:
            return self.joints_fn(w)[:, : self.nJ], None
        st = self.fast.state(w.global_orient, w.body_pose, w.hand_pose, w.transl)
        return self.fast.joints(st, attached=False), lambda t, a: self.fast.attached_at(st, t, a)

    def window(self, s: int, e: int, pen_on: bool, nn_exact: bool) -> Window:
        import torch

        J, attached = self.timer("body_joints", lambda: self.window_state(s, e))
        R, tr = self.timer("object_pose", lambda: self.object_pose(s, e))
        Q = torch.einsum("bij,nj->bni", R, self.P[: self.n_dense]) + tr[:, None]
        return Window(s, e, J, attached, R, tr, Q, Q.sum() * 0.0, pen_on, nn_exact)

    def refresh_pen_pairs(self) -> None:
        """The penetration's candidate pairs, searched over all frames."""
        import torch

        with torch.no_grad():
            jall = torch.cat([self.window_joints(a, min(a + 256, self.T)) for a in range(0, self.T, 256)])
            R, tr = self.object_pose(0, self.T)
            self.pairs.refresh(self.P_pen, R, tr, jall)

    def refresh_nearest(self) -> None:
        """The mask's nearest neighbours, searched exactly over all frames."""
        import torch

        with torch.no_grad():
            self.nn.refresh(*self.object_pose(0, self.T), self.camera)


def is_closed(vertices, faces) -> bool:
    """Whether a mesh has an inside (watertight, consistent winding) once split vertices are
    merged (templates often split them along UV seams); a mesh built from one depth view has none."""
    import trimesh

    m = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    m.merge_vertices()
    return bool(m.is_watertight and m.is_winding_consistent)


def _hand_object_distance(hand, R, tr, P):
    """(B, 2) distance (m) from each hand's nearest point (hand (B, 2, P, 3) camera frame) to the
    nearest object sample P (N, 3), object frame, with poses R (B, 3, 3), tr (B, 3)."""
    import torch

    x = torch.einsum("bji,bhpj->bhpi", R, hand - tr[:, None, None])
    d = torch.cdist(x.reshape(len(x), -1, 3), P[None].expand(len(x), -1, -1)).amin(-1)
    return d.reshape(hand.shape[:3]).amin(-1)


def _as_mask_list(masks, T):
    if masks is None:
        return None
    return [None if masks[t] is None else np.asarray(masks[t], bool) for t in range(T)]


def build_problem(params, body_model, obj, contacts, camera, obs2d, object_masks, human_masks, cfg,
                  tied=None, tie_motion=None) -> JointProblem:
    """Every fixed input of the loop, in the order that the attached points depend on. ``tied``
    (T,) int: the frame whose object pose each frame shares (`JointProblem.tie`), or None;
    ``tie_motion`` (T, 4, 4): the camera's motion from that frame to each (`JointProblem.tie_motion`)."""
    import torch

    dev = torch.device(cfg.device) if cfg.device else params.global_orient.device
    T = params.num_frames
    if obj.pose.shape[0] != T:
        raise ValueError(f"object track has {obj.pose.shape[0]} frames, body parameters {T}")
    pb = JointProblem(cfg, camera, dev, torch.float32, T, StepTimer(cfg.profile, dev))
    t_setup = time.perf_counter()
    _setup_object(pb, obj)
    if tied is not None and np.any(np.asarray(tied) != np.arange(T)):
        pb.tie = torch.as_tensor(np.asarray(tied, np.int64), device=dev)
        if tie_motion is not None:
            pb.tie_motion = torch.as_tensor(np.asarray(tie_motion), dtype=pb.dtype, device=dev)
    _setup_body(pb, params, body_model)
    _setup_hands(pb, body_model, obj, contacts)
    _setup_observations(pb, body_model, obs2d, object_masks, human_masks)
    _setup_penetration(pb, body_model)
    # the dense terms only need the largest of the mask / acceleration prefixes in each step
    pb.n_dense = max(cfg.n_mask_points if pb.mt is not None else 0, cfg.n_acc_points)
    pb.P_pen = pb.P[: cfg.n_pen_points]
    if cfg.nn_refresh_steps > 0:
        from cari4d.joint.nearest import NearestState

        pb.nn = NearestState(cfg, T, pb.P_contact, pb.P[: cfg.n_mask_points], pb.mt)
    pb.timer.timings["setup"] = time.perf_counter() - t_setup
    if cfg.w_body_prior > 0:
        with torch.no_grad():
            pb.J0 = torch.cat([pb.window_state(a, min(a + 256, T))[0] for a in range(0, T, 256)])
    return pb


def _setup_object(pb: JointProblem, obj) -> None:
    """Object samples (object frame) and the pose variables at the initial poses."""
    import torch

    from cari4d.geometry.sampling import sample_surface

    cfg, dev, dt = pb.cfg, pb.device, pb.dtype
    # One sample set, each term a prefix of it; its size does not follow n_pen_points so that
    # the other terms' samples stay the same when the penetration uses fewer.
    n_max = max(cfg.n_pen_points, cfg.pen_sum_points, cfg.n_contact_points, cfg.n_mask_points, cfg.n_acc_points)
    pts, _, _ = sample_surface(obj.vertices, obj.faces, n_max, seed=cfg.seed)
    pb.P = torch.as_tensor(pts, dtype=dt, device=dev)
    pose0 = torch.as_tensor(obj.pose, dtype=dt, device=dev)
    pb.R0, pb.t0 = pose0[:, :3, :3], pose0[:, :3, 3].clone()
    if cfg.rotation_param == "rotvec":
        pb.rot = torch.zeros(pb.T, 3, dtype=dt, device=dev)
    elif cfg.rotation_param == "6d":
        pb.rot = pb.R0[..., :2].clone()
    else:
        raise ValueError(f"rotation_param must be 'rotvec' or '6d', got {cfg.rotation_param!r}")
    pb.trans = pb.t0.clone()
    pb.symmetric = obj.symmetry not in (None, "", "none")
    pb.P_contact = pb.P[: cfg.n_contact_points]


def _setup_body(pb: JointProblem, params, body_model) -> None:
    """The body parameters being optimised, every variable of the optimiser, the joint function."""
    import torch

    cfg, dev, dt = pb.cfg, pb.device, pb.dtype
    bp = params.detach().clone().to(device=dev, dtype=dt)
    if bp.hand_pose is None and cfg.optimize_hand_pose:
        bp = replace(bp, hand_pose=torch.zeros(pb.T, 2, len(body_model.hand_joint_names), 3, dtype=dt, device=dev))
    flags = {"body_pose": cfg.optimize_body_pose, "hand_pose": cfg.optimize_hand_pose,
             "global_orient": cfg.optimize_global_orient, "transl": cfg.optimize_transl,
             "shape": cfg.optimize_shape}
    variables = [getattr(bp, k) for k, on in flags.items() if on and getattr(bp, k) is not None]
    if cfg.optimize_object_rotation:
        variables.append(pb.rot)
    if cfg.optimize_object_translation:
        variables.append(pb.trans)
    for v in variables:
        v.requires_grad_(True)
    pb.bp, pb.variables = bp, variables
    pb.joints_fn, pb.fast = make_joint_function(body_model, bp, cfg)
    pb.nJ = len(body_model.joint_names)


def _setup_hands(pb: JointProblem, body_model, obj, contacts) -> None:
    """Active contacts (gated by the initial hand-object distance), hand points, the object's SDF."""
    import torch

    from cari4d.joint import losses as L

    cfg, dev, dt, T = pb.cfg, pb.device, pb.dtype, pb.T
    contacts = np.zeros((T, 2), np.float32) if contacts is None else np.asarray(contacts, np.float32).reshape(T, 2)
    active = torch.as_tensor(contacts > cfg.contact_threshold, dtype=dt, device=dev)
    hand_idx = [list(body_model.hand_point_indices(s)) for s in ("left", "right")]
    n_h = min(len(h) for h in hand_idx)
    pb.hand_idx = torch.as_tensor([h[:n_h] for h in hand_idx], device=dev)  # (2, P)
    if cfg.w_hand_pen > 0 and is_closed(obj.vertices, obj.faces):
        pb.sdf = pb.timer("sdf_grid", lambda: L.SDFGrid(obj.vertices, obj.faces, cfg.hand_pen_grid, dtype=dt,
                                                          device=dev))
    if cfg.contact_skin_offset:
        pb.skin = torch.as_tensor(hand_skin_depth(body_model, pb.bp.shape, pb.hand_idx.cpu().numpy()), dtype=dt,
                                  device=dev)
    d0 = None
    if (cfg.contact_gate is not None and bool(active.any())) or pb.sdf is not None:
        with torch.no_grad():
            d0 = torch.cat([_hand_object_distance(pb.joints_fn(pb.bp.frames(slice(a, min(a + 64, T))))[:, pb.hand_idx],
                                                  pb.R0[a: a + 64], pb.t0[a: a + 64], pb.P_contact)
                            for a in range(0, T, 64)])
    if cfg.contact_gate is not None and bool(active.any()):
        active = active * (d0 < cfg.contact_gate).to(dt)
    pb.active = active
    # Hands the penetration of hand and object is checked for: near the object at the start, in
    # contact or not (a missed or gated contact must not let the object slide into the hand).
    pb.near_hands = None if pb.sdf is None else torch.maximum(active, (d0 < cfg.hand_pen_near).to(dt))


def _setup_observations(pb: JointProblem, body_model, obs2d, object_masks, human_masks) -> None:
    """The 2D keypoints and the object-mask targets (None where there are none or the term is off)."""
    import torch

    from cari4d.joint import losses as L
    from cari4d.joint.keypoints import keypoints_from_observations

    cfg, dev, dt = pb.cfg, pb.device, pb.dtype
    if obs2d is not None and cfg.w_j2d > 0:
        k = keypoints_from_observations(obs2d, body_model)
        pb.kp = (torch.as_tensor(k.uv, dtype=dt, device=dev),
                 torch.as_tensor(k.conf >= cfg.j2d_min_conf, dtype=dt, device=dev),
                 torch.as_tensor(k.joint, device=dev))
    if object_masks is None or cfg.w_mask <= 0:
        return
    mt = L.build_mask_targets(_as_mask_list(object_masks, pb.T), _as_mask_list(human_masks, pb.T),
                              pb.camera.size, cfg.mask_roi_size, cfg.n_mask_pixels, cfg.mask_roi_margin,
                              cfg.seed, cfg.mask_roi_pixels).to(dev)
    if bool(mt.has_mask.any()):
        pb.mt = mt
        # the mean spacing of the projected points, in image pixels
        pb.mask_tol = cfg.mask_tolerance * (mt.area / mt.scale.pow(2) / cfg.n_mask_points).sqrt()


def _setup_penetration(pb: JointProblem, body_model) -> None:
    """The body proxy and its candidate pairs, then the hand skin points (attached in that order)."""
    import torch

    from cari4d.joint.penetration import PenetrationPairs

    cfg = pb.cfg
    if cfg.w_pen > 0 and cfg.pen_last_fraction > 0:
        pb.proxy = fit_body_proxy(body_model, pb.bp.shape, pb.fast if cfg.pen_spheres else None,
                                  cfg.pen_exclude_hands, cfg.capsule_radius_scale)
        pb.pairs = PenetrationPairs(pb.proxy, cfg.pen_margin, clearance=cfg.pen_clearance,
                                      slack=cfg.pen_pair_slack, n_joints=pb.nJ if pb.fast is not None else None)
    if pb.sdf is not None:
        hs = attach_hand_skin(body_model, pb.bp.shape, pb.fast, cfg.hand_skin_points)
        pb.hand_skin = None if hs is None else torch.as_tensor(hs, device=pb.device)
