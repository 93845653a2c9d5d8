"""Contact-aware joint optimisation of the human and the object over the sequence (docs/method.md §5).

    L = 200 L_contact + 0.03 L_j2d + 0.002 L_mask + 2.0 L_pen (last 40 % of steps)
        + 1000 L_acc(body joints) + 1000 L_acc(object points) + 100 L_transl_prior

(the paper's weights and its 3 000 steps; ours add 100 L_rot_prior and 100 L_body_prior, the
object's rotation and the body's joints held near their initial values; the defaults differ on
measured evidence: the mask
weight converted to this implementation's chamfer units, 2.5e-5, the paper's in-the-wild 2D weight,
0.006, and 300 steps with both acceleration weights at 3 000; see `JointOptConfig` and
docs/joint_optimization.md).

Adam (lr 1e-3, linear or cosine decay), 300 steps by default, each on a random contiguous window
of 192 frames. Optimised: per-frame object rotation (axis-angle delta or 6D) and translation, body and
finger pose; global orientation, body translation and shape fixed by default (switchable).

Speed: the loop only needs joints, so it runs the body's joints-only path; for anny it uses an
exact compressed kinematic chain over the posed bones only (`cari4d.body.anny_fast`, checked against the
model's own forward at start-up) because the model's full 104-bone chain dominated the step time.
Penetration uses the capsule SDF proxy of `cari4d.joint.losses` with sparse candidate pairs,
searched in the object frame every few steps; a step poses only the candidate object samples and
attached proxy spheres, and nearest-neighbour searches (contact, mask) run without autograd.
The loss terms and their units are documented in `cari4d.joint.losses` and docs/joint_optimization.md.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from cari4d.core.types import Camera, HumanTrack, ObjectTrack
# Keypoints2D is part of this module's API (docs/joint_optimization.md): optimize_joint takes it
from cari4d.joint.keypoints import Keypoints2D, keypoints_from_observations  # noqa: F401
from cari4d.joint.problem import JointProblem, build_problem
from cari4d.joint.schedule import EarlyStop, lr_factor, window
from cari4d.joint.terms import TERMS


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
    # Paper 600 / 1000, reference code 1000 / 1000. 3x the reference at 300 steps beats the
    # reference's weights at 3 000 steps on CD-h/o/c and Acc-o, at +0.09 cm/frame^2 Acc-h, for a
    # sixth of the CPU (generator-2 synth-bench, 6 + 3 held-out sequences; docs/joint_optimization.md).
    w_acc_body: float = 3000.0
    w_acc_object: float = 3000.0
    w_transl_prior: float = 100.0
    # Object rotations near the tracked ones (rad^2): the 2D terms barely see a compact object's
    # rotation, which the track has from its texture; without it the optimisation turned synth-bench
    # 14's box by up to 5 deg (rotation error since frame 0: 5.11 -> 4.23 deg mean at 100; docs).
    w_rot_prior: float = 100.0
    # Body joints near their initial (depth-aligned) positions, m^2 averaged over joints; not in
    # the paper, whose body starts from a better estimate. Without it 3 000 steps of the 2D term
    # let the body drift (synth-bench chair: MPJPE 17.7 -> 21.1 cm in the camera frame; docs).
    w_body_prior: float = 100.0
    pen_last_fraction: float = 0.4  # penetration only in the last 40 % of the steps
    # optimiser
    n_steps: int = 300  # the paper and the reference: 3 000 (see w_acc_body)
    lr: float = 1e-3
    lr_schedule: Literal["linear", "cosine"] = "linear"  # linear: the paper; cosine: the reference code, with warm-up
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
    rotation_param: Literal["rotvec", "6d"] = "rotvec"  # rotvec: axis-angle delta left-multiplied; 6d: absolute 6D
    # terms
    contact_threshold: float = 0.5  # contacts (T, 2) probabilities above this are active
    # metres: a contact whose hand is farther than this from the object at the initialisation is
    # ignored (None: all kept). Predicted contacts 40-60 cm away were pulled shut and dragged
    # body and object off (docs: synth-bench ablation).
    contact_gate: float | None = 0.10
    contact_reduce: Literal["min", "mean"] = "min"  # per hand, over its contact points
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


def optimize_joint(params, body_model, obj: ObjectTrack, contacts, camera: Camera, obs2d=None,
                   object_masks=None, human_masks=None, cfg: JointOptConfig | None = None,
                   detected=None, progress=None, tied=None, tie_motion=None) -> JointOptResult:
    """Jointly refine body pose and object poses over the whole sequence.

    params: BodyParams (T frames); obj: ObjectTrack (pose (T, 4, 4)); contacts (T, 2) probability
    of left / right hand contact; camera: the sequence camera; obs2d: HumanObservations or
    Keypoints2D or None; object_masks / human_masks: (T, H, W) bool or length-T sequences of
    (H, W) bool | None, or None. ``detected`` (T,) is copied into the HumanTrack. ``tied`` (T,)
    int: the frame whose object pose each frame shares (a resting object's run keeps one pose);
    ``tie_motion`` (T, 4, 4): the camera's motion from that frame to each (still in the world).
    Returns the refined parameters, tracks, the per-step loss log and timings.
    """
    import torch

    from cari4d.core.threads import torch_threads

    cfg = cfg or JointOptConfig()
    dev = torch.device(cfg.device) if cfg.device else params.global_orient.device
    with torch_threads(cfg.cpu_threads if dev.type == "cpu" else None):
        return _optimize(params, body_model, obj, contacts, camera, obs2d, object_masks, human_masks, cfg,
                         detected, progress, tied, tie_motion)


def _optimize(params, body_model, obj, contacts, camera, obs2d, object_masks, human_masks, cfg,
              detected, progress, tied, tie_motion) -> JointOptResult:
    pb = build_problem(params, body_model, obj, contacts, camera, obs2d, object_masks, human_masks, cfg, tied,
                       tie_motion)
    t_loop = time.perf_counter()
    log = _run_loop(pb, progress)
    pb.timer.timings["loop"] = time.perf_counter() - t_loop
    return _result(pb, body_model, obj, log, detected)


@dataclass
class _LoopLog:
    rows: list = field(default_factory=list)  # (terms,) weighted values per step
    meta: list = field(default_factory=list)  # (step, lr) per step
    steps_run: int = 0
    stopped_early: bool = False


def _run_loop(pb: JointProblem, progress) -> _LoopLog:
    """Adam over random windows: every term of `TERMS`, weighted by ``cfg.w_<name>``, per step;
    the penetration term joins for the last ``pen_last_fraction`` of the steps."""
    import torch

    cfg = pb.cfg
    rng = np.random.default_rng(cfg.seed)
    opt = torch.optim.Adam(pb.variables, lr=cfg.lr)
    pen_start = int(round(cfg.n_steps * (1.0 - cfg.pen_last_fraction))) if pb.pairs is not None else cfg.n_steps
    weights = [getattr(cfg, "w_" + name) for name, _ in TERMS]
    stop = EarlyStop(cfg)
    log = _LoopLog()
    step = 0
    while step < cfg.n_steps:
        s, e = window(rng, pb.T, cfg.window)
        pen_on = step >= pen_start
        if pen_on and (step - pen_start) % cfg.pen_refresh_steps == 0:
            pb.timer("pen_refresh", pb.refresh_pen_pairs)
        for g in opt.param_groups:
            g["lr"] = cfg.lr * lr_factor(cfg, step)
        nn_exact = pb.nn is not None and log.steps_run % cfg.nn_refresh_steps == 0
        if nn_exact:
            pb.timer("nn_refresh", pb.refresh_nearest)
        w = pb.window(s, e, pen_on, nn_exact)
        values = [term(pb, w) for _, term in TERMS]
        weighted = torch.stack([wt * v for wt, v in zip(weights, values)])
        pb.timer("backward_step", lambda: _step(opt, weighted.sum()))
        log.rows.append(weighted.detach())
        log.meta.append((step, cfg.lr * lr_factor(cfg, step)))
        log.steps_run += 1
        step += 1
        if progress is not None:
            progress(step, cfg.n_steps)
        if cfg.early_stop and log.steps_run % stop.EVERY == 0:
            if stop.converged(torch.stack(log.rows[-stop.EVERY:]).sum(-1).cpu().numpy(), step):
                if step < pen_start:  # converged without penetration: go on to that phase
                    step = pen_start
                    stop.next_phase(step)
                else:
                    log.stopped_early = step < cfg.n_steps
                    break
    return log


def _step(opt, total) -> None:
    opt.zero_grad(set_to_none=True)
    total.backward()
    opt.step()


def _result(pb: JointProblem, body_model, obj, log: _LoopLog, detected) -> JointOptResult:
    """The optimised parameters and tracks (bodies skinned once, in chunks) and the loss log."""
    import torch

    t_out = time.perf_counter()
    T = pb.T
    names = [name for name, _ in TERMS]
    rows = torch.stack(log.rows).cpu().numpy() if log.rows else np.zeros((0, len(names)))
    loss_log = {n: rows[:, i].astype(float).tolist() for i, n in enumerate(names)}
    loss_log["total"] = rows.sum(-1).astype(float).tolist()
    loss_log["step"] = [float(m[0]) for m in log.meta]
    loss_log["lr"] = [float(m[1]) for m in log.meta]
    final = pb.bp.detach()
    with torch.no_grad():
        R, tr = pb.object_pose(0, T)
        pose = np.tile(np.eye(4), (T, 1, 1))
        pose[:, :3, :3] = R.double().cpu().numpy()
        pose[:, :3, 3] = tr.double().cpu().numpy()
        verts, joints = [], []
        for a in range(0, T, 64):
            o = body_model.forward(final.frames(slice(a, min(a + 64, T))), vertices=True)
            verts.append(o.vertices.float().cpu().numpy())
            joints.append(o.joints.double().cpu().numpy())
    human = HumanTrack(np.concatenate(verts), np.asarray(body_model.faces), np.concatenate(joints),
                       list(body_model.joint_names), body_model.name, body_model.params_to_numpy(final),
                       None if detected is None else np.asarray(detected, bool))
    timings = pb.timer.timings
    timings["outputs"] = time.perf_counter() - t_out
    return JointOptResult(final, human, replace(obj, pose=pose), loss_log, timings, log.steps_run,
                          log.stopped_early, pb.proxy, pb.pairs, pb.active.bool().cpu().numpy())
