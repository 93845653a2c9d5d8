"""Contact-aware joint optimisation of the human and the object over the sequence (docs/method.md §5).

    L = 200 L_contact + 0.03 L_j2d + 0.002 L_mask + 2.0 L_pen (last 40 % of steps)
        + 1000 L_acc(body joints) + 1000 L_acc(object points) + 100 L_transl_prior

(the paper's weights; the defaults differ in two, on measured evidence: the mask weight converted
to this implementation's chamfer units, 2.5e-5, and the paper's in-the-wild 2D weight, 0.006; see
`JointOptConfig` and docs/joint_optimization.md).

Adam (lr 1e-3, linear or cosine decay), 3 000 steps, each on a random contiguous window of 192
frames. Optimised: per-frame object rotation (axis-angle delta or 6D) and translation, body and
finger pose; global orientation, body translation and shape fixed by default (switchable).

Speed: the loop only needs joints, so it runs the body's joints-only path; for anny it uses an
exact compressed kinematic chain over the posed bones only (`cari4d.body.anny_fast`, checked against the
model's own forward at start-up) because the model's full 104-bone chain dominated the step time.
Penetration uses the capsule SDF proxy of `cari4d.pipeline.losses` with sparse candidate pairs,
searched in the object frame every few steps; a step poses only the candidate object samples and
attached proxy spheres, and nearest-neighbour searches (contact, mask) run without autograd.
The loss terms and their units are documented in `cari4d.pipeline.losses` and docs/joint_optimization.md.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from cari4d.types import Camera, HumanTrack, ObjectTrack


@dataclass
class JointOptConfig:
    """Every number of docs/method.md §5, plus the implementation's own knobs."""

    # weights
    w_contact: float = 200.0
    # The paper's in-the-wild value: our keypoints are detector landmarks mapped onto anny joints;
    # at the paper's 0.03, 3 000 steps fitted them at the cost of the 3D pose (docs: ablation).
    w_j2d: float = 0.006
    # The paper's 0.002 multiplies a silhouette error of at most 1 per ROI pixel; our chamfer sums
    # squared pixel distances, 84-89x the reference's loss at the synth-bench initialisations, so
    # 0.002 / 80 (measured: at 0.002 the term made Acc-o worse and moved the object off; docs).
    w_mask: float = 2.5e-5
    w_pen: float = 2.0
    w_acc_body: float = 1000.0  # paper 600, reference code 1000
    w_acc_object: float = 1000.0
    w_transl_prior: float = 100.0
    # Body joints near their initial (depth-aligned) positions, m^2 averaged over joints; not in
    # the paper, whose body starts from a better estimate. Without it 3 000 steps of the 2D term
    # let the body drift (synth-bench chair: MPJPE 17.7 -> 21.1 cm in the camera frame; docs).
    w_body_prior: float = 100.0
    pen_last_fraction: float = 0.4  # penetration only in the last 40 % of the steps
    # optimiser
    n_steps: int = 3000
    lr: float = 1e-3
    lr_schedule: str = "linear"  # "linear" (paper) | "cosine" (reference code, with warm-up)
    warmup_steps: int = 0
    lr_final_ratio: float = 0.0
    window: int = 192
    seed: int = 0
    # early stopping: EMA of the total loss improves by less than rel_tol over `converge_steps`
    early_stop: bool = True
    converge_steps: int = 200
    converge_rel_tol: float = 2e-3
    converge_ema: float = 0.05
    min_steps_per_phase: int = 200
    # what is optimised
    optimize_object_rotation: bool = True
    optimize_object_translation: bool = True
    optimize_body_pose: bool = True
    optimize_hand_pose: bool = True
    optimize_global_orient: bool = False
    optimize_transl: bool = False
    optimize_shape: bool = False
    rotation_param: str = "rotvec"  # "rotvec": axis-angle delta left-multiplied; "6d": absolute 6D
    # terms
    contact_threshold: float = 0.5  # contacts (T, 2) probabilities above this are active
    # metres: a contact whose hand is farther than this from the object at the initialisation is
    # ignored (None: all kept). Predicted contacts 40-60 cm away were pulled shut and dragged
    # body and object off (docs: synth-bench ablation).
    contact_gate: float | None = 0.10
    contact_reduce: str = "min"  # per hand: "min" or "mean" over its contact points
    # Pull each hand point to its depth under the skin from the surface instead of onto it
    # (`hand_skin_depth`): a finger joint pulled onto the surface puts the finger inside the
    # object (measured on synth-bench: docs).
    contact_skin_offset: bool = True
    # Hand skin inside the object, for hands near it: the
    # contact term's unsigned distance is also zero one skin depth inside the surface, and the
    # penetration proxy leaves the hands out. Weight as the contact term's: a millimetre inside
    # costs what a millimetre of gap does. Needs a closed object mesh (off otherwise): its
    # signed distance comes from a grid (nearest-sample normals pushed hands through thin parts).
    w_hand_pen: float = 200.0
    # Hand skin vertices per hand that the term keeps outside (anny's fast kinematics; other
    # models, or 0: the hand's contact points with their skin depth instead)
    hand_skin_points: int = 48
    hand_pen_near: float = 0.10  # metres: hands this near the object at the start are kept out of it
    # cells per side of the object's signed-distance grid (built once, object frame; 96: 1.1 cm
    # cells for a 1 m chair, ~3 s of setup on these CPUs)
    hand_pen_grid: int = 96
    n_contact_points: int = 1000
    j2d_min_conf: float = 0.3
    n_pen_points: int = 2000  # measured against 6 000 (docs); raise it for objects much larger than ~30 cm
    # the penetration sum is scaled to a sum over this many points (the paper's ~6 000), so that
    # fewer samples estimate the same surface integral and w_pen keeps its meaning
    pen_sum_points: int = 6000
    pen_margin: float = 0.03  # metres; candidate pairs closer than this are kept between refreshes
    # 100: on the benchmark scene no active pair was missed at 25, 50 or 100 (final penetration
    # 1e-4 relative from the 25-step run's); on six synth-bench sequences every metric equals the
    # 50-step run's to 3 digits, in 5 % less time (docs: speed)
    pen_refresh_steps: int = 100
    # candidate pairs more than this farther than the point's nearest primitive are dropped
    # (metres; None keeps all): the loss takes the minimum over primitives (docs: accuracy)
    pen_pair_slack: float | None = 0.01
    pen_clearance: float = 0.005  # metres; the proxy falls short of the mesh by ~1 cm at p90 (docs)
    pen_exclude_hands: bool = True  # the contact term owns the hands (see docs)
    capsule_radius_scale: float = 1.0
    pen_spheres: bool = True  # add under-surface spheres where capsules miss the mesh (anny fast path)
    n_mask_points: int = 300
    n_mask_pixels: int = 128
    mask_roi_size: int = 128
    mask_roi_margin: float = 0.25
    mask_tolerance: float = 0.5  # x the projected points' mean spacing: mask pixels that near are covered
    mask_roi_pixels: float = 256.0  # the mask loss is in pixels of a ROI this wide (reference: 256)
    n_acc_points: int = 64
    # Mask term's nearest neighbours: an exact search over all frames every this many steps, in
    # between greedy hops on a k-NN graph of the object samples (docs: speed); 0 = an exact
    # search of the window in every step (and the contact search in the camera frame).
    nn_refresh_steps: int = 10
    nn_graph_k: int = 16
    nn_hops: int = 1  # at most this many graph hops per step (stops when nothing moves)
    # execution
    device: str | None = None  # None: the device of the body parameters
    fast_kinematics: bool = True
    # torch CPU threads during the loop (restored after); None keeps torch's setting. Its ops are
    # small, and on a loaded 2-core machine 2 threads were 13x slower than 1 (docs).
    cpu_threads: int | None = 1
    profile: bool = False  # synchronise and time every term (CUDA timings need it)
    log_every: int = 1


@dataclass
class Keypoints2D:
    """2D keypoints already mapped to body joints: uv (T, K, 2) px, conf (T, K), joint (K,) int."""

    uv: np.ndarray
    conf: np.ndarray
    joint: np.ndarray


@dataclass
class JointOptResult:
    params: object  # BodyParams
    human: HumanTrack
    object: ObjectTrack
    loss_log: dict[str, list[float]]  # per term (weighted), "total", "lr", "step"
    timings: dict[str, float] = field(default_factory=dict)  # seconds per term / phase
    steps_run: int = 0
    stopped_early: bool = False
    capsules: object = None  # the CapsuleProxy used for penetration
    pen_pairs: object = None  # the PenetrationPairs (candidates of the last refresh)
    contacts_used: np.ndarray | None = None  # (T, 2) bool: the contacts the contact term pulled


# ----------------------------------------------------------------------------------------------
# Inputs


def keypoints_from_observations(obs, body_model) -> Keypoints2D:
    """HumanObservations (mediapipe pose (T, 33) and hands (T, 2, 21)) -> Keypoints2D on body
    joints; landmarks without a body counterpart are dropped, undetected frames get conf 0."""
    if isinstance(obs, Keypoints2D):
        return obs
    idx = [np.asarray(body_model.mediapipe_pose_indices())]
    uv = [np.asarray(obs.pose2d)]
    conf = [np.asarray(obs.pose_conf)]
    for h, side in enumerate(("left", "right")):
        idx.append(np.asarray(body_model.mediapipe_hand_indices(side)))
        uv.append(np.asarray(obs.hands2d)[:, h])
        conf.append(np.asarray(obs.hands_conf)[:, h])
    idx, uv, conf = np.concatenate(idx), np.concatenate(uv, 1), np.concatenate(conf, 1)
    if getattr(obs, "detected", None) is not None:
        conf = conf * np.asarray(obs.detected, np.float32)[:, None]
    keep = idx >= 0
    return Keypoints2D(uv[:, keep].astype(np.float32), conf[:, keep].astype(np.float32), idx[keep])


def _window(rng: np.random.Generator, T: int, W: int) -> tuple[int, int]:
    """A random contiguous window of W frames. The centre frame is uniform over the sequence and
    the window is shifted inside it, so frame 0 is in about W / (2T) of the windows (a uniform
    start would include it only 1 / (T - W + 1) of the time: 1 % for T = 300, W = 192)."""
    if T <= W:
        return 0, T
    c = int(rng.integers(0, T))
    s = min(max(c - W // 2, 0), T - W)
    return s, s + W


def _lr_factor(cfg: JointOptConfig, step: int) -> float:
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    n = max(cfg.n_steps - cfg.warmup_steps, 1)
    x = min(max(step - cfg.warmup_steps, 0) / n, 1.0)
    if cfg.lr_schedule == "cosine":
        f = 0.5 * (1.0 + math.cos(math.pi * x))
    elif cfg.lr_schedule == "linear":
        f = 1.0 - x
    else:
        raise ValueError(f"lr_schedule must be 'linear' or 'cosine', got {cfg.lr_schedule!r}")
    return cfg.lr_final_ratio + (1.0 - cfg.lr_final_ratio) * f


# ----------------------------------------------------------------------------------------------
# Fast joints for anny


def make_joint_function(body_model, params, cfg: JointOptConfig):
    """``(fn, fast)``: fn (BodyParams of a window) -> joints (W, J, 3), through
    `cari4d.body.anny_fast.AnnyJointsFast` (returned as ``fast``, else None) when it applies (anny,
    fixed shape, checked against the model), else the model's joints-only path."""
    from cari4d.body.anny_fast import checked_fast_joints

    def generic(p):
        return body_model.forward(p, vertices=False).joints

    if not cfg.fast_kinematics or cfg.optimize_shape:
        return generic, None
    fn, fast = checked_fast_joints(body_model, params)
    return (generic, None) if fn is None else (fn, fast)


# ----------------------------------------------------------------------------------------------
# Capsule proxy of the body


def joint_parents(body_model) -> np.ndarray:
    """(J,) parent joint of each joint, -1 for roots and for surface keypoints. Uses the model's
    ``joint_parents`` if it has one, anny's bone tree otherwise, else a minimum spanning tree of
    the rest joints (a guess)."""
    J = len(body_model.joint_names)
    par = getattr(body_model, "joint_parents", None)
    if par is not None:
        return np.asarray(par)
    m = getattr(body_model, "_m", None)
    if m is not None and hasattr(m, "bone_parents"):
        bp = np.asarray(list(m.bone_parents))
        return np.concatenate([bp, -np.ones(J - len(bp), int)])
    import torch
    from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree
    from scipy.spatial.distance import cdist

    with torch.no_grad():
        j = body_model.forward(body_model.zero_params(1), vertices=False).joints[0].cpu().numpy()
    mst = minimum_spanning_tree(cdist(j, j) + 1e-9)
    _, pred = breadth_first_order(mst + mst.T, 0, directed=False)
    return np.where(pred < 0, -1, pred)


def _hand_joints(body_model, parents: np.ndarray, sides=("left", "right")) -> set[int]:
    """Wrist joints and all their descendants."""
    out = set()
    for side in sides:
        out.add(int(body_model.hand_point_indices(side)[0]))
    changed = True
    while changed:
        changed = False
        for j, p in enumerate(parents):
            if p in out and j not in out:
                out.add(j)
                changed = True
    return out


def _rest_mesh(body_model, shape) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3), joints (J, 3)) float64 of the body with ``shape`` (1, S) at the zero pose."""
    import torch

    with torch.no_grad():
        p = body_model.zero_params(1)
        out = body_model.forward(replace(p, shape=shape[:1].detach().to(p.shape)), vertices=True)
    return out.vertices[0].double().cpu().numpy(), out.joints[0].double().cpu().numpy()


def attach_hand_skin(body_model, shape, fast, n_per_hand: int) -> np.ndarray | None:
    """Attach ``n_per_hand`` vertices of each hand's skin to the fast kinematics (rigidly, to
    their dominant bone); (2, n) attached-point indices (left, right), or None without the
    skinning weights. Spread by farthest-point sampling over the rest mesh, deterministically."""
    if fast is None or not hasattr(body_model, "_weights") or n_per_hand <= 0:
        return None
    V, _ = _rest_mesh(body_model, shape)
    dominant = body_model._weights.argmax(1).cpu().numpy()
    parents = joint_parents(body_model)
    out = []
    for side in ("left", "right"):
        cand = np.nonzero(np.isin(dominant, sorted(_hand_joints(body_model, parents, (side,)))))[0]
        pick = [int(cand[0])]
        d = np.linalg.norm(V[cand] - V[pick[0]], axis=1)
        for _ in range(min(n_per_hand, len(cand)) - 1):
            pick.append(int(cand[int(d.argmax())]))
            d = np.minimum(d, np.linalg.norm(V[cand] - V[pick[-1]], axis=1))
        out.append(fast.attach_points(V[pick], dominant[pick]))
    n = min(len(o) for o in out)
    return np.stack([o[:n] for o in out])


def hand_skin_depth(body_model, shape, hand_idx: np.ndarray) -> np.ndarray:
    """(H, P) depth (m) of each hand contact point under the skin: its distance to the nearest
    vertex of the rest mesh of the body with ``shape`` (1, S). Fingertip keypoints lie on the
    skin (~0); finger joints sit about a finger radius deep."""
    from scipy.spatial import cKDTree

    V, J = _rest_mesh(body_model, shape)
    depth, _ = cKDTree(V).query(J[np.asarray(hand_idx)].reshape(-1, 3))
    return depth.reshape(np.shape(hand_idx))


def fit_body_proxy(body_model, shape, fast=None, exclude_hands: bool = True, radius_scale: float = 1.0,
                   inscribe_quantile: float = 0.05, sphere_tol: float = 0.004,
                   sphere_radii=(0.03, 0.02, 0.012), sphere_spacing: float = 0.02):
    """Body SDF proxy fitted to the rest mesh of the body with ``shape`` (1, S).

    Tapered capsules on the bone segments, inscribed (`fit_capsules` with ``inscribe_quantile``),
    fitted on all segments so that hand vertices do not inflate the forearm; hand segments are
    dropped afterwards when ``exclude_hands``. Where the
    capsules fall short of the mesh by more than ``sphere_tol`` (the flat chest, back, belly and
    buttocks) and the fast anny kinematics are available (``fast``), spheres tucked under the
    surface (centre = vertex - r normal, the largest r of ``sphere_radii`` that stays inside)
    are added on a ``sphere_spacing`` grid and attached to the vertex's dominant bone; they
    appear as extra "joints" after the model's joints (degenerate segments start = end).
    """
    import torch
    import trimesh

    from cari4d.geometry.mesh_query import signed_distance
    from cari4d.pipeline.losses import CapsuleProxy, capsule_sdf, fit_capsules, skeleton_segments

    V, J = _rest_mesh(body_model, shape)
    parents = joint_parents(body_model)
    start, end = skeleton_segments(J, parents)
    proxy = fit_capsules(V, J, start, end, radius_scale=radius_scale, inscribe_quantile=inscribe_quantile)
    hand = _hand_joints(body_model, parents) if exclude_hands else set()
    keep = np.array([int(s) not in hand for s in proxy.start])
    proxy = CapsuleProxy(proxy.start[keep], proxy.end[keep], proxy.r0[keep], proxy.r1[keep], proxy.fit_rmse)
    if fast is None or not hasattr(body_model, "_weights"):
        return proxy
    dominant = body_model._weights.argmax(1).cpu().numpy()
    on_hand = np.isin(dominant, sorted(hand))
    sdf_caps = capsule_sdf(torch.as_tensor(V[None], dtype=torch.float32),
                           torch.as_tensor(J[None], dtype=torch.float32), proxy)[0].numpy()
    cand = np.nonzero((sdf_caps > sphere_tol) & ~on_hand)[0]
    if len(cand) == 0:
        return proxy
    _, first = np.unique(np.floor(V[cand] / sphere_spacing).astype(np.int64), axis=0, return_index=True)
    cand = cand[np.sort(first)]
    normals = np.asarray(trimesh.Trimesh(V, body_model.faces, process=False).vertex_normals)
    radius = np.zeros(len(cand))
    centre = V[cand].copy()
    for r in sorted(sphere_radii):  # keep the largest radius whose sphere stays inside the body
        c = V[cand] - r * normals[cand]
        ok = signed_distance(c, V, body_model.faces) < -0.8 * r
        radius[ok], centre[ok] = r, c[ok]
    sel = radius > 0
    if not sel.any():
        return proxy
    ids = len(body_model.joint_names) + fast.attach_points(centre[sel], dominant[cand[sel]])
    return CapsuleProxy(np.concatenate([proxy.start, ids]), np.concatenate([proxy.end, ids]),
                        np.concatenate([proxy.r0, radius[sel]]), np.concatenate([proxy.r1, radius[sel]]),
                        proxy.fit_rmse)


# ----------------------------------------------------------------------------------------------
# The optimisation


class _NearestState:
    """Nearest-neighbour searches of the contact and mask terms, the largest forward cost of a
    step before (docs: speed).

    Contact: each hand point's nearest object sample, searched exactly in every step but in the
    object frame, where the samples are fixed (the hand points are moved instead of posing all
    samples of every frame). Mask: each mask pixel's nearest projected sample, exact over all
    frames every few steps (`refresh`) and one greedy hop per step on a k-NN graph of the samples
    in between (`track_mask`): the projections move by a fraction of their spacing per step.
    """

    def __init__(self, cfg, T, P_contact, P_mask, mask_targets):
        import torch

        from cari4d.pipeline import losses as L

        self.P_contact, self.P_mask, self.mt = P_contact, P_mask, mask_targets
        self.P_contact_sq = P_contact.pow(2).sum(-1)
        self.tree = None
        if P_contact.device.type == "cpu":  # a K = 3 matmul over every (point, sample) is slow on CPUs
            from scipy.spatial import cKDTree

            self.tree = cKDTree(P_contact.detach().double().numpy())
        self.hops = cfg.nn_hops
        self.g_mask = L.knn_graph(P_mask, cfg.nn_graph_k) if mask_targets is not None else None
        n_pix = mask_targets.pixels.shape[1] if mask_targets is not None else 0
        self.mask = torch.zeros(T, n_pix, dtype=torch.long, device=P_contact.device)

    def contact_nearest(self, hand, R, tr, active):
        """(B, 2, P) nearest contact sample of each hand point (0 where the hand is inactive)."""
        import torch

        with torch.no_grad():
            near = torch.zeros(hand.shape[:3], dtype=torch.long, device=hand.device)
            t, h = (active > 0).nonzero(as_tuple=True)
            if len(t):
                x = torch.einsum("nji,npj->npi", R[t], hand[t, h] - tr[t, None])  # R^T (x - t)
                if self.tree is not None:
                    _, idx = self.tree.query(x.reshape(-1, 3).double().numpy())
                    near[t, h] = torch.as_tensor(idx, dtype=torch.long).reshape(x.shape[:2])
                else:
                    d = torch.matmul(x, -2.0 * self.P_contact.T).add_(self.P_contact_sq)
                    near[t, h] = d.min(-1).indices
            return near

    def refresh(self, R, tr, camera, chunk: int = 64):
        """Exact mask search over all frames with object poses R (T, 3, 3), tr (T, 3)."""
        from cari4d.pipeline import losses as L

        if self.mt is None:
            return
        for a in range(0, R.shape[0], chunk):  # bounds the (frames, pixels, samples) memory
            b = min(a + chunk, R.shape[0])
            uv = camera.project((R[a:b] @ self.P_mask.T).transpose(1, 2) + tr[a:b, None])
            self.mask[a:b] = L.nearest_index(self.mt.pixels[a:b], uv)

    def track_mask(self, uv, s, e):
        from cari4d.pipeline import losses as L

        self.mask[s:e] = L.track_nearest(self.mt.pixels[s:e], uv.detach(), self.mask[s:e], self.g_mask, self.hops)


def is_closed(vertices, faces) -> bool:
    """Whether a mesh has an inside (watertight, consistent winding) once split vertices are
    merged (templates often split them along UV seams); a mesh built from one depth view has none."""
    import trimesh

    m = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    m.merge_vertices()
    return bool(m.is_watertight and m.is_winding_consistent)


def _posed_at(R, tr, samples):
    """(frame t (M,), sample n (M,)) -> (M, 3): object-frame ``samples`` posed by R (B, 3, 3),
    tr (B, 3) at window frames t; lets a term pose only the samples it uses."""
    from cari4d.geometry.gather import take

    return lambda t, n: (take(R, t) @ take(samples, n)[..., None])[..., 0] + take(tr, t)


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


def optimize_joint(params, body_model, obj: ObjectTrack, contacts, camera: Camera, obs2d=None,
                   object_masks=None, human_masks=None, cfg: JointOptConfig | None = None,
                   detected=None, progress=None) -> JointOptResult:
    """Jointly refine body pose and object poses over the whole sequence.

    params: BodyParams (T frames); obj: ObjectTrack (pose (T, 4, 4)); contacts (T, 2) probability
    of left / right hand contact; camera: the sequence camera; obs2d: HumanObservations or
    Keypoints2D or None; object_masks / human_masks: (T, H, W) bool or length-T sequences of
    (H, W) bool | None, or None. ``detected`` (T,) is copied into the HumanTrack.
    Returns the refined parameters, tracks, the per-step loss log and timings.
    """
    import torch

    cfg = cfg or JointOptConfig()
    dev = torch.device(cfg.device) if cfg.device else params.global_orient.device
    saved = torch.get_num_threads()
    if cfg.cpu_threads and dev.type == "cpu":
        torch.set_num_threads(cfg.cpu_threads)
    try:
        return _optimize(params, body_model, obj, contacts, camera, obs2d, object_masks, human_masks, cfg,
                         detected, progress)
    finally:
        torch.set_num_threads(saved)


def _optimize(params, body_model, obj, contacts, camera, obs2d, object_masks, human_masks, cfg,
              detected, progress) -> JointOptResult:
    import roma
    import torch

    from cari4d.geometry.gather import take, take2
    from cari4d.geometry.sampling import sample_surface
    from cari4d.pipeline import losses as L

    dev = torch.device(cfg.device) if cfg.device else params.global_orient.device
    dt = torch.float32
    T = params.num_frames
    if obj.pose.shape[0] != T:
        raise ValueError(f"object track has {obj.pose.shape[0]} frames, body parameters {T}")
    rng = np.random.default_rng(cfg.seed)
    timings: dict[str, float] = {}

    def sync():
        if cfg.profile and dev.type == "cuda":
            torch.cuda.synchronize(dev)

    def timed(name, fn):
        if not cfg.profile:
            return fn()
        sync()
        t0 = time.perf_counter()
        with torch.profiler.record_function(name):  # a label for torch's profiler
            out = fn()
        sync()
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
        return out

    t_setup = time.perf_counter()
    # --- object samples (object frame) and initial poses
    # One sample set, each term a prefix of it; its size does not follow n_pen_points so that
    # the other terms' samples stay the same when the penetration uses fewer.
    n_max = max(cfg.n_pen_points, cfg.pen_sum_points, cfg.n_contact_points, cfg.n_mask_points, cfg.n_acc_points)
    pts, _, _ = sample_surface(obj.vertices, obj.faces, n_max, seed=cfg.seed)
    P = torch.as_tensor(pts, dtype=dt, device=dev)
    pose0 = torch.as_tensor(obj.pose, dtype=dt, device=dev)
    R0, t0 = pose0[:, :3, :3], pose0[:, :3, 3].clone()
    if cfg.rotation_param == "rotvec":
        rot = torch.zeros(T, 3, dtype=dt, device=dev)
    elif cfg.rotation_param == "6d":
        rot = R0[..., :2].clone()
    else:
        raise ValueError(f"rotation_param must be 'rotvec' or '6d', got {cfg.rotation_param!r}")
    trans = t0.clone()
    symmetric = obj.symmetry not in (None, "", "none")

    def object_pose(s, e):
        if cfg.rotation_param == "rotvec":
            R = roma.rotvec_to_rotmat(rot[s:e]) @ R0[s:e]
        else:
            R = roma.special_gramschmidt(rot[s:e])
        return R, trans[s:e]

    # --- body variables
    bp = params.detach().clone().to(device=dev, dtype=dt)
    if bp.hand_pose is None and cfg.optimize_hand_pose:
        bp = replace(bp, hand_pose=torch.zeros(T, 2, len(body_model.hand_joint_names), 3, dtype=dt, device=dev))
    flags = {"body_pose": cfg.optimize_body_pose, "hand_pose": cfg.optimize_hand_pose,
             "global_orient": cfg.optimize_global_orient, "transl": cfg.optimize_transl,
             "shape": cfg.optimize_shape}
    variables = [getattr(bp, k) for k, on in flags.items() if on and getattr(bp, k) is not None]
    if cfg.optimize_object_rotation:
        variables.append(rot)
    if cfg.optimize_object_translation:
        variables.append(trans)
    for v in variables:
        v.requires_grad_(True)
    joints_fn, fast = make_joint_function(body_model, bp, cfg)
    nJ = len(body_model.joint_names)

    # --- observations
    contacts = np.zeros((T, 2), np.float32) if contacts is None else np.asarray(contacts, np.float32).reshape(T, 2)
    active = torch.as_tensor(contacts > cfg.contact_threshold, dtype=dt, device=dev)
    hand_idx = [list(body_model.hand_point_indices(s)) for s in ("left", "right")]
    n_h = min(len(h) for h in hand_idx)
    hand_idx = torch.as_tensor([h[:n_h] for h in hand_idx], device=dev)  # (2, P)
    P_contact = P[: cfg.n_contact_points]
    sdf = None
    if cfg.w_hand_pen > 0 and is_closed(obj.vertices, obj.faces):
        sdf = timed("sdf_grid", lambda: L.SDFGrid(obj.vertices, obj.faces, cfg.hand_pen_grid, dtype=dt, device=dev))
    skin = None
    if cfg.contact_skin_offset:
        skin = torch.as_tensor(hand_skin_depth(body_model, bp.shape, hand_idx.cpu().numpy()), dtype=dt, device=dev)
    d0 = None
    if (cfg.contact_gate is not None and bool(active.any())) or sdf is not None:
        with torch.no_grad():
            d0 = torch.cat([_hand_object_distance(joints_fn(bp.frames(slice(a, min(a + 64, T))))[:, hand_idx],
                                                  R0[a : a + 64], t0[a : a + 64], P_contact) for a in range(0, T, 64)])
    if cfg.contact_gate is not None and bool(active.any()):
        active = active * (d0 < cfg.contact_gate).to(dt)
    # Hands the penetration of hand and object is checked for: near the object at the start, in
    # contact or not (a missed or gated contact must not let the object slide into the hand).
    near_hands = None if sdf is None else torch.maximum(active, (d0 < cfg.hand_pen_near).to(dt))
    kp = None
    if obs2d is not None and cfg.w_j2d > 0:
        k = keypoints_from_observations(obs2d, body_model)
        kp = (torch.as_tensor(k.uv, dtype=dt, device=dev),
              torch.as_tensor(k.conf >= cfg.j2d_min_conf, dtype=dt, device=dev),
              torch.as_tensor(k.joint, device=dev))
    mt = None
    if object_masks is not None and cfg.w_mask > 0:
        mt = L.build_mask_targets(_as_mask_list(object_masks, T), _as_mask_list(human_masks, T),
                                  camera.size, cfg.mask_roi_size, cfg.n_mask_pixels, cfg.mask_roi_margin,
                                  cfg.seed, cfg.mask_roi_pixels).to(dev)
        if not bool(mt.has_mask.any()):
            mt = None
        else:  # the mean spacing of the projected points, in image pixels
            mask_tol = cfg.mask_tolerance * (mt.area / mt.scale.pow(2) / cfg.n_mask_points).sqrt()
    proxy = pairs = None
    if cfg.w_pen > 0 and cfg.pen_last_fraction > 0:
        proxy = fit_body_proxy(body_model, bp.shape, fast if cfg.pen_spheres else None, cfg.pen_exclude_hands,
                               cfg.capsule_radius_scale)
        pairs = L.PenetrationPairs(proxy, cfg.pen_margin, clearance=cfg.pen_clearance, slack=cfg.pen_pair_slack,
                                   n_joints=nJ if fast is not None else None)
    hand_skin = None
    if sdf is not None:
        hs = attach_hand_skin(body_model, bp.shape, fast, cfg.hand_skin_points)
        hand_skin = None if hs is None else torch.as_tensor(hs, device=dev)
    # Object samples: the terms use nested prefixes of one sample set; the dense ones only
    # need the largest of the mask / acceleration / contact prefixes in each step.
    n_dense = max(cfg.n_mask_points if mt is not None else 0, cfg.n_acc_points)
    P_pen = P[: cfg.n_pen_points]
    nn = _NearestState(cfg, T, P_contact, P[: cfg.n_mask_points], mt) if cfg.nn_refresh_steps > 0 else None
    timings["setup"] = time.perf_counter() - t_setup

    opt = torch.optim.Adam(variables, lr=cfg.lr)
    pen_start = int(round(cfg.n_steps * (1.0 - cfg.pen_last_fraction))) if pairs is not None else cfg.n_steps
    names = ["contact", "hand_pen", "j2d", "mask", "pen", "acc_body", "acc_object", "transl_prior", "body_prior"]
    weights = {n: getattr(cfg, "w_" + n) for n in names}
    pen_scale = cfg.pen_sum_points / cfg.n_pen_points
    log_rows: list[torch.Tensor] = []
    log_meta: list[tuple[int, float]] = []
    ema = None
    ema_hist: list[float] = []
    phase_start = 0
    stopped_early = False
    step = 0
    steps_run = 0
    t_loop = time.perf_counter()

    def window_joints(s, e):
        return joints_fn(bp.frames(slice(s, e)))

    def window_state(s, e):
        """Joints (B, J, 3) of the window and a function posing attached proxy points (or None)."""
        w = bp.frames(slice(s, e))
        if fast is None:
            return joints_fn(w)[:, :nJ], None
        st = fast.state(w.global_orient, w.body_pose, w.hand_pose, w.transl)
        return fast.joints(st, attached=False), lambda t, a: fast.attached_at(st, t, a)

    J0 = None
    if cfg.w_body_prior > 0:
        with torch.no_grad():
            J0 = torch.cat([window_state(a, min(a + 256, T))[0] for a in range(0, T, 256)])

    def hand_pen_term(J, attached, R, tr, s, e):
        act = near_hands[s:e]
        # R^T (x - t): the grid's frame
        to_obj = lambda x, t: torch.einsum("...ji,...j->...i", take(R, t), x - take(tr, t))  # noqa: E731
        if hand_skin is None:  # the contact points, each with its skin depth
            t_ = torch.arange(e - s, device=dev)[:, None, None]
            return L.hand_penetration_loss(sdf(to_obj(J[:, hand_idx], t_)), act, skin)
        # Skin vertices, on the surface. Only the few inside the object have a gradient: all of
        # the near hands' vertices are checked without autograd, those inside posed again with it.
        with torch.no_grad():
            t, h = (act > 0).nonzero(as_tuple=True)
            tp, ap = t[:, None].expand(-1, hand_skin.shape[1]).reshape(-1), take(hand_skin, h).reshape(-1)
            inside = (sdf(to_obj(attached(tp, ap), tp)) < 0).nonzero()[:, 0]
            w = take2(act, t, h)[:, None].expand(-1, hand_skin.shape[1]).reshape(-1)
            ti, ai, w = take(tp, inside), take(ap, inside), take(w, inside)
        depth = (-sdf(to_obj(attached(ti, ai), ti))).clamp_min(0.0)
        return (w * depth.pow(2)).sum() / (e - s)

    while step < cfg.n_steps:
        s, e = _window(rng, T, cfg.window)
        pen_on = step >= pen_start
        if pen_on and (step - pen_start) % cfg.pen_refresh_steps == 0:
            def refresh():
                with torch.no_grad():
                    jall = torch.cat([window_joints(a, min(a + 256, T)) for a in range(0, T, 256)])
                    R, tr = object_pose(0, T)
                    pairs.refresh(P_pen, R, tr, jall)
            timed("pen_refresh", refresh)
        for g in opt.param_groups:
            g["lr"] = cfg.lr * _lr_factor(cfg, step)
        nn_exact = nn is not None and steps_run % cfg.nn_refresh_steps == 0
        if nn_exact:
            def nn_refresh():
                with torch.no_grad():
                    nn.refresh(*object_pose(0, T), camera)
            timed("nn_refresh", nn_refresh)

        J, attached = timed("body_joints", lambda: window_state(s, e))  # (B, J, 3)
        R, tr = timed("object_pose", lambda: object_pose(s, e))
        Q = torch.einsum("bij,nj->bni", R, P[:n_dense]) + tr[:, None]  # (B, N, 3) camera frame
        zero = Q.sum() * 0.0
        terms = {}
        def contact_term():
            pose_fn = _posed_at(R, tr, P_contact)
            if nn is not None:
                near = nn.contact_nearest(J[:, hand_idx], R, tr, active[s:e])
                return L.contact_loss(J[:, hand_idx], None, active[s:e], cfg.contact_reduce, object_fn=pose_fn,
                                      nearest=near, offset=skin)
            with torch.no_grad():  # the search points; the chosen ones are posed with gradients
                Qc = torch.einsum("bij,nj->bni", R, P_contact) + tr[:, None]
            return L.contact_loss(J[:, hand_idx], Qc, active[s:e], cfg.contact_reduce, object_fn=pose_fn,
                                  offset=skin)
        terms["contact"] = timed("contact", contact_term) if bool(active[s:e].any()) else zero
        if near_hands is not None and bool(near_hands[s:e].any()):
            terms["hand_pen"] = timed("hand_pen", lambda: hand_pen_term(J, attached, R, tr, s, e))
        else:
            terms["hand_pen"] = zero
        if kp is not None:
            uv, valid, jidx = kp
            terms["j2d"] = timed("j2d", lambda: L.joints2d_loss(
                J[:, jidx], camera.fx, camera.fy, camera.cx, camera.cy, uv[s:e], valid[s:e]))
        else:
            terms["j2d"] = zero
        if mt is not None:
            def mask_term():
                uvp = camera.project(Q[:, : cfg.n_mask_points])
                near = None
                if nn is not None:
                    if not nn_exact:
                        nn.track_mask(uvp, s, e)
                    near = nn.mask[s:e]
                return L.mask_chamfer_loss(uvp, mt.dt[s:e], mt.roi[s:e], mt.pixels[s:e], mt.pix_valid[s:e],
                                           mt.has_mask[s:e], mt.scale[s:e], mt.area[s:e],
                                           mask_tol[s:e], nearest=near)
            terms["mask"] = timed("mask", mask_term)
        else:
            terms["mask"] = zero
        # only the candidate samples are posed
        terms["pen"] = timed("pen", lambda: pen_scale * pairs.loss(_posed_at(R, tr, P_pen), J, s, attached)) \
            if pen_on else zero
        terms["acc_body"] = timed("acc_body", lambda: L.acceleration_loss(J))
        terms["acc_object"] = timed("acc_object", lambda: L.acceleration_loss(
            tr[:, None] if symmetric else Q[:, : cfg.n_acc_points]))
        terms["transl_prior"] = timed("transl_prior", lambda: L.translation_prior(tr, t0[s:e]))
        terms["body_prior"] = L.translation_prior(J, J0[s:e]) if J0 is not None else zero
        weighted = torch.stack([weights[n] * terms[n] for n in names])
        total = weighted.sum()

        def backward():
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
        timed("backward_step", backward)
        log_rows.append(weighted.detach())
        log_meta.append((step, cfg.lr * _lr_factor(cfg, step)))
        steps_run += 1
        step += 1
        if progress is not None:
            progress(step, cfg.n_steps)

        # Early stopping on a smoothed loss: random windows make single steps noisy.
        if cfg.early_stop and steps_run % 50 == 0:
            recent = torch.stack(log_rows[-50:]).sum(-1).cpu().numpy()
            for v in recent:
                ema = float(v) if ema is None else (1 - cfg.converge_ema) * ema + cfg.converge_ema * float(v)
            ema_hist.append(ema)
            k = cfg.converge_steps // 50
            if step - phase_start >= max(cfg.min_steps_per_phase, cfg.converge_steps) and len(ema_hist) > k:
                old = ema_hist[-1 - k]
                if old - ema < cfg.converge_rel_tol * max(abs(old), 1e-12):
                    if step < pen_start:  # converged without penetration: go on to that phase
                        step, phase_start, ema, ema_hist = pen_start, pen_start, None, []
                    else:
                        stopped_early = step < cfg.n_steps
                        break
    timings["loop"] = time.perf_counter() - t_loop

    # --- outputs
    t_out = time.perf_counter()
    rows = torch.stack(log_rows).cpu().numpy() if log_rows else np.zeros((0, len(names)))
    loss_log = {n: rows[:, i].astype(float).tolist() for i, n in enumerate(names)}
    loss_log["total"] = rows.sum(-1).astype(float).tolist()
    loss_log["step"] = [float(m[0]) for m in log_meta]
    loss_log["lr"] = [float(m[1]) for m in log_meta]
    final = bp.detach()
    with torch.no_grad():
        R, tr = object_pose(0, T)
        pose = np.tile(np.eye(4), (T, 1, 1))
        pose[:, :3, :3] = R.double().cpu().numpy()
        pose[:, :3, 3] = tr.double().cpu().numpy()
        verts, joints = [], []
        for a in range(0, T, 64):  # full skinning only once, in chunks
            o = body_model.forward(final.frames(slice(a, min(a + 64, T))), vertices=True)
            verts.append(o.vertices.float().cpu().numpy())
            joints.append(o.joints.double().cpu().numpy())
    human = HumanTrack(np.concatenate(verts), np.asarray(body_model.faces), np.concatenate(joints),
                       list(body_model.joint_names), body_model.name, body_model.params_to_numpy(final),
                       None if detected is None else np.asarray(detected, bool))
    obj_out = replace(obj, pose=pose)
    timings["outputs"] = time.perf_counter() - t_out
    return JointOptResult(final, human, obj_out, loss_log, timings, steps_run, stopped_early, proxy, pairs,
                          active.bool().cpu().numpy())
