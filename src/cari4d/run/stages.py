"""Stage wrappers of the runner: each reads `ctx` (sequence, config, earlier outputs) and calls
the pure stage function. Outputs are cached: their types must be ones `cache_codec` encodes."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cari4d.core.errors import InputError
from cari4d.core.types import WORLD_CAMERA_KEY, HOITrack, ObjectTrack
from cari4d.run.frames import DepthFrames, HumanMaskedFrames, human_masks, object_mask_at, object_occluders

log = logging.getLogger(__name__)

MESH_NAMES = ("object_mesh.obj", "object_mesh.ply", "object_mesh.glb")
# HumanFitConfig.w_root_depth with the body depth source (measured on synth-bench: person root
# error 12.3 % -> 8.4 % of the distance, mean of five sequences, docs/monocular.md)
BODY_ROOT_DEPTH_WEIGHT = 1000.0


def _frames(ctx, with_person_masks: bool = True, body_depth: bool = False):
    """The frames with the depth stage's depth. The ``body`` source's depth (the person only) is
    rendered only where ``body_depth`` asks for it: the object stages gain nothing from it."""
    maps = ctx.outputs["depth"].maps
    is_body = ctx.outputs["depth"].backend == "body"
    body = body_depth_frames(ctx) if body_depth and is_body else None
    masks = ctx.outputs.get("object_masks")
    if not with_person_masks or "human_observe" not in ctx.outputs:
        return DepthFrames(ctx.reader, maps, body, is_body, masks)
    return HumanMaskedFrames(ctx.reader, maps, ctx.outputs["human_observe"].person_mask, body, is_body, masks)


def fitted_track(ctx):
    """The HumanTrack of the body fit, skinned once per run."""
    if ctx._fit_track is None:
        from cari4d.human.fit import make_track

        fit = ctx.outputs["human_fit"]
        ctx._fit_track = make_track(ctx.body.params_from_numpy(fit.params), ctx.body, detected=fit.detected)
    return ctx._fit_track


def body_depth_frames(ctx):
    from cari4d.human.body_depth import BodyDepth

    return BodyDepth(fitted_track(ctx), ctx.camera, human_masks(ctx))


def check_inputs(reader, cfg):
    """Start-up checks that would otherwise fail minutes into the run; returns ``cfg`` with the
    device (``cuda`` -> ``cuda:N``), the depth source (``auto`` -> ``sensor`` or ``body``) and the
    shape backend resolved, as run.json records them."""
    from cari4d.core.device import resolve_device
    from cari4d.perception.depth import resolve_depth_source
    from cari4d.run.object_masks import check_prompt

    cfg = replace(cfg, device=resolve_device(cfg.device), depth=resolve_depth_source(reader.has_depth, cfg.depth))
    if cfg.depth.backend == "body" and cfg.human_fit.w_root_depth == 0:
        # without depth the fit's own depth drifts in crouches: hold it to the PnP solve
        cfg = replace(cfg, human_fit=replace(cfg.human_fit, w_root_depth=BODY_ROOT_DEPTH_WEIGHT))
    check_prompt(reader, cfg.input)
    if cfg.object_shape.backend == "template" and template_path_of(reader, cfg) is None:
        # no mesh given: built from frame 0's RGB-D where there is object depth, else the silhouette
        shape = "silhouette" if cfg.depth.backend == "body" else "rgbd"
        cfg = replace(cfg, object_shape=replace(cfg.object_shape, backend=shape))
    if cfg.object_shape.backend == "hunyuan3d":
        from cari4d.perception.hunyuan3d import require_hy3dgen

        require_hy3dgen()
    if cfg.body_model != "anny":
        from cari4d.body import load_body_model

        load_body_model(cfg.body_model)  # raises BackendUnavailable with the expected path
    return cfg


# --------------------------------------------------------------------------------------- stages
@dataclass
class DepthOutput:
    maps: np.ndarray | None  # (T, H, W) float32 metres (0 = invalid), or None: the sequence's own depth/
    backend: str
    # The ``body`` source (docs/monocular.md): no maps (the body's depth is rendered on demand),
    # the metric rulers instead: each hand's centre (T, 2, 3) and the body's median depth (T,).
    hands: np.ndarray | None = None
    person_depth: np.ndarray | None = None
    ruler: str = ""  # "body", or "hands" when only an arm is in view (human/body_depth.py)
    body_vs_hands: float = float("nan")  # median depth ratio of the fit's hands to the hands' own


def body_rulers(ctx) -> DepthOutput:
    """The ``body`` source's rulers: the fitted body's hands and depth, or, when the fit's hands
    contradict the hands' own metric landmarks (an arm alone in view), the hands alone."""
    from cari4d.human.body_depth import choose_ruler, hand_centres, hand_pnp_centres, legs_seen

    track = fitted_track(ctx)
    hands = hand_centres(track, ctx.body)
    person = np.median(np.asarray(track.vertices)[..., 2], axis=1).astype(np.float64)
    obs = ctx.outputs["human_observe"]
    pnp = hand_pnp_centres(obs, ctx.camera)
    ruler, ratio = choose_ruler(hands, pnp, ctx.cfg.depth.body_hands_trust, legs=legs_seen(obs.pose_conf))
    if ruler == "hands":
        hands = pnp
        known = np.isfinite(pnp[..., 2]).any(axis=1)
        z = np.nanmedian(pnp[known, :, 2], axis=1)  # frames with a hand only: no all-NaN rows
        person = np.interp(np.arange(len(known)), np.flatnonzero(known), z)
    ctx.progress(1, 1)
    return DepthOutput(None, "body", hands, person, ruler, ratio)


def depth(ctx) -> DepthOutput:
    """Each frame's metric depth from the configured backend, computed once. The sensor backend's
    depth is the sequence's depth/, read with each frame: nothing to compute or to cache."""
    from cari4d.perception.depth import make_depth_backend

    if ctx.cfg.depth.backend == "body":
        return body_rulers(ctx)
    backend = make_depth_backend(ctx.cfg.depth)
    if backend.name == "sensor":
        return DepthOutput(None, backend.name)
    T = len(ctx.reader)
    maps = np.zeros((T, ctx.camera.height, ctx.camera.width), np.float32)
    for t in range(T):
        ctx.progress(t, T)
        maps[t] = backend.depth(ctx.reader[t], ctx.camera)
    ctx.progress(T, T)
    return DepthOutput(maps, backend.name)


def human_observe(ctx):
    from cari4d.perception.factory import make_human_estimator
    from cari4d.perception.human_pose import HAND_CONFIDENCE

    est = make_human_estimator(ctx.cfg.human_backend, ctx.cfg.human if ctx.cfg.human_backend == "mediapipe" else None)
    # the human estimators read colour only: the frames as the sequence has them
    obs = est.estimate(DepthFrames(ctx.reader, None), ctx.camera, progress=ctx.progress)
    if not obs.detected.any() and not (obs.hands_conf >= HAND_CONFIDENCE).any():
        raise InputError(f"No person and no hand was found in any frame of {ctx.reader.path}; the method needs a "
                         "person (or at least a hand) in view interacting with the object (check the video; for "
                         "small, distant people try --max-size 0 to keep the native resolution).")
    return obs


def template_path_of(reader, cfg) -> Path | None:
    """The object template: ``object_template`` (--object-mesh), else SEQ/object_mesh.*, else None."""
    if cfg.object_template:
        p = Path(cfg.object_template)
        if not p.is_file():
            raise InputError(f"Object mesh {p} does not exist; fix --object-mesh (object_template) or remove it "
                             "to reconstruct the object from the first frame's depth.")
        return p
    if not reader.path.is_dir():
        return None
    return next((reader.path / n for n in MESH_NAMES if (reader.path / n).is_file()), None)


def prompt_frame(ctx) -> int:
    """The frame the object's mask was given or proposed on (frame 0 for a masked sequence)."""
    masks = ctx.outputs.get("object_masks")
    return 0 if masks is None else masks.frame


def shape_frame(ctx, backend: str) -> int:
    """The frame a shape is built from: frame 0 for RGB-D (its pose is frame 0's), else the prompt's."""
    return 0 if backend == "rgbd" else prompt_frame(ctx)


def object_shape(ctx):
    from cari4d.perception.object_shape import build_object_mesh

    if ctx.carry is not None:  # a later window of a long video: the first window's metric mesh
        return ctx.carry.mesh
    template = template_path_of(ctx.reader, ctx.cfg)
    cfg = ctx.cfg.object_shape
    ctx.progress(0, 1)
    mesh = build_object_mesh(_frames(ctx, False)[shape_frame(ctx, cfg.backend)], ctx.camera, template, cfg)
    ctx.progress(1, 1)
    return mesh


def _generator(ctx):
    from cari4d.perception.factory import make_pose_generator

    return make_pose_generator(ctx.cfg.pose_backend, ctx.cfg.pose)


@dataclass
class ScaleOutput:
    mesh: object  # ObjectMesh, metric
    scale: float
    curve: list
    searched: bool
    # True with the ``body`` depth source: a scale from frame 0's anchor (the hand or the person),
    # made metric by the object_metric stage once the object is tracked
    provisional: bool = False
    info: dict = field(default_factory=dict)


def scale(ctx) -> ScaleOutput:
    from cari4d.object.scale_search import search_scale

    mesh = ctx.outputs["object_shape"]
    if not mesh.normalized:
        return ScaleOutput(mesh, 1.0, [], False)
    dep = ctx.outputs["depth"]
    if dep.hands is not None:
        from cari4d.object.metric_anchor import provisional_scale

        a = prompt_frame(ctx)
        s, info = provisional_scale(_frames(ctx, False)[a], ctx.camera, mesh, _generator(ctx), dep.hands[a],
                                    float(dep.person_depth[a]), ctx.cfg.metric)
        return ScaleOutput(mesh.scaled(s), s, [], False, True, info)
    ctx.progress(0, 1)
    res = search_scale(_frames(ctx, False)[prompt_frame(ctx)], ctx.camera, mesh, _generator(ctx), ctx.cfg.scale)
    ctx.progress(1, 1)
    return ScaleOutput(mesh.scaled(res.scale), float(res.scale), list(res.curve), True)


def camera_motion(ctx):
    """The camera's motion from the background (`cari4d.perception.camera_motion`): only a sensor's
    or a monocular network's depth covers the background (the ``body`` source's covers the person)."""
    from cari4d.perception.camera_motion import CameraMotion, estimate_camera_motion

    if ctx.outputs["depth"].backend == "body":
        return CameraMotion.still(len(ctx.reader), "none", {"reason": "no background depth"})
    return estimate_camera_motion(_frames(ctx), ctx.camera, ctx.cfg.camera_motion, ctx.progress)


def object_track(ctx):
    from cari4d.object.selection import select_object_track

    from cari4d.object.hand_cue import HandLandmarks

    mesh = ctx.outputs["scale"].mesh
    start = None if ctx.carry is None else ctx.carry.pose
    obs = ctx.outputs["human_observe"]
    hands = None if obs.hands3d is None else HandLandmarks(obs.hands2d, obs.hands3d, obs.hands_conf)
    return select_object_track(_frames(ctx), ctx.camera, mesh, _generator(ctx), ctx.cfg.selection,
                               human_masks=object_occluders(ctx), progress=ctx.progress, start_pose=start,
                               hands=hands, motion=ctx.outputs["camera_motion"])


@dataclass
class MetricObject:
    """The object at its metric scale: mesh, scale and its pose per frame (the object_track
    stage's poses, scaled about the camera with a provisional scale)."""

    mesh: object  # ObjectMesh, metric
    scale: float
    poses: np.ndarray  # (T, 4, 4)
    factor: float
    info: dict


def object_metric(ctx) -> MetricObject:
    sc, sel = ctx.outputs["scale"], ctx.outputs["object_track"]
    dep = ctx.outputs["depth"]
    if not sc.provisional:
        return MetricObject(sc.mesh, float(sc.scale), np.asarray(sel.poses), 1.0, {})
    from cari4d.object.metric_anchor import contact_factor, surface_samples

    cfg = ctx.cfg.metric
    pts = surface_samples(sc.mesh, cfg)
    seen = np.flatnonzero(np.asarray(sel.reliable, bool)) if sel.reliable is not None else None
    k, info = contact_factor(np.asarray(sel.poses), pts, dep.hands, ctx.camera, cfg, seen)
    poses = np.array(sel.poses, np.float64)
    poses[:, :3, 3] *= k
    if "kept" in info:
        log.warning("object scale kept at frame 0's %s anchor: %s", sc.info.get("anchor", "?"), info["kept"])
    return MetricObject(sc.mesh.scaled(k), float(sc.scale * k), poses, k, {**sc.info, **info})


@dataclass
class HumanOutput:
    params: dict  # body_model.params_to_numpy
    detected: np.ndarray
    info: dict


def human_fit(ctx) -> HumanOutput:
    from cari4d.human.fit import fit_body_to_observations

    obs = ctx.outputs["human_observe"]
    ctx.progress(0, 1)
    if not obs.detected.any():
        from cari4d.human.arm_only import body_at_the_hand

        params, side = body_at_the_hand(obs, ctx.camera, ctx.body)
        log.warning("no body in view in any frame, only a hand: the result's body is a stand-in placed at the %s "
                    "hand (human_detected is False in every frame)", side)
        return HumanOutput(ctx.body.params_to_numpy(params), np.asarray(obs.detected), {"stand_in": side})
    params, _track = fit_body_to_observations(obs, ctx.camera, ctx.body, ctx.cfg.human_fit)
    params, info = smoothed_in_time(ctx, params.detach(), obs.detected)
    ctx.progress(1, 1)
    return HumanOutput(ctx.body.params_to_numpy(params), np.asarray(obs.detected), info)


def smoothed_in_time(ctx, params, detected: np.ndarray):
    """The temporal model (`cari4d.human.temporal`) on a per-frame body estimate: frames where no
    person was detected are bridged from their neighbours."""
    from cari4d.human.temporal import temporal_body_fit

    return temporal_body_fit(params, ctx.body, np.asarray(detected, np.float64), ctx.cfg.temporal, ctx.camera.fps)


def body_in_view(ctx) -> bool:
    """False when no frame had a body (a stand-in at the hand): nothing to refine the object against."""
    return "stand_in" not in ctx.outputs["human_fit"].info


def human_align(ctx) -> HumanOutput:
    from cari4d.human.alignment import align_to_depth

    fit = ctx.outputs["human_fit"]
    if ctx.outputs["depth"].backend == "body":  # the body is its own depth: nothing to align to
        return HumanOutput(fit.params, fit.detected, {"scale": 1.0, "fell_back": False,
                                                      "reason": "body depth source: the fit is the metric estimate"})
    params = ctx.body.params_from_numpy(fit.params)
    ctx.progress(0, 1)
    res = align_to_depth(params, ctx.body, _frames(ctx), ctx.camera, ctx.cfg.alignment)
    info = {"offset_mean": np.asarray(res.offset).reshape(-1, 3).mean(0).tolist(), "scale": float(res.scale),
            "fell_back": bool(res.fell_back), "reason": res.reason}
    aligned = res.params.detach()
    if not res.fell_back:  # each frame's offset and refit have their own noise
        aligned, temporal = smoothed_in_time(ctx, aligned, fit.detected)
        info.update(temporal)
    ctx.progress(1, 1)
    return HumanOutput(ctx.body.params_to_numpy(aligned), fit.detected, info)


@dataclass
class RefineOutput:
    params: dict
    object_pose: np.ndarray
    contacts: np.ndarray | None
    applied: bool
    checkpoint: str | None


def refine(ctx) -> RefineOutput:
    from cari4d.coconet.refine import SequenceState, load_coconet, refine_sequence, resolve_checkpoint

    human = ctx.outputs["human_align"]
    obj = ctx.outputs["object_metric"]
    ckpt = resolve_checkpoint(ctx.cfg.refine) if ctx.cfg.refine.enabled and body_in_view(ctx) else None
    if ckpt is None:
        return RefineOutput(human.params, obj.poses, None, False, None)
    model, _ = load_coconet(ckpt, ctx.cfg.device)
    mesh = obj.mesh
    res = refine_sequence(model, _frames(ctx, body_depth=True), ctx.camera, ctx.body,
                          SequenceState(human.params, obj.poses),
                          mesh.vertices, mesh.faces, human_masks(ctx), ctx.cfg.refine, progress=ctx.progress)
    return RefineOutput(res.state.body_params, res.state.object_pose,
                        res.contacts if ctx.cfg.refine.use_contacts else None, True, str(ckpt))


def _object_track(ctx, poses: np.ndarray) -> ObjectTrack:
    mesh = ctx.outputs["object_metric"].mesh
    sel = ctx.outputs["object_track"]
    return ObjectTrack(vertices=mesh.vertices, faces=mesh.faces, pose=poses, visibility=sel.visibility,
                       reliable=sel.reliable, vertex_colors=mesh.vertex_colors)


def _human_track(ctx, params_np: dict):
    from cari4d.human.fit import make_track

    return make_track(ctx.body.params_from_numpy(params_np), ctx.body,
                      detected=ctx.outputs["human_fit"].detected)


def contacts(ctx) -> np.ndarray:
    from cari4d.joint.contacts import estimate_contacts

    ref = ctx.outputs["refine"]
    cfg = ctx.cfg.contacts
    if ref.contacts is not None:
        cfg = replace(cfg, backend="coconet")
    human = _human_track(ctx, ref.params)
    return estimate_contacts(human, _object_track(ctx, ref.object_pose), ctx.body, cfg, predicted=ref.contacts)


@dataclass
class JointOutput:
    params: dict
    object_pose: np.ndarray
    loss_log: dict
    timings: dict
    steps_run: int


def joint_opt(ctx) -> JointOutput:
    from cari4d.joint.optimization import optimize_joint

    ref = ctx.outputs["refine"]
    if ctx.cfg.joint_opt.n_steps <= 0 or not body_in_view(ctx):
        return JointOutput(ref.params, ref.object_pose, {}, {}, 0)
    obj_masks = [object_mask_at(ctx, t) for t in range(len(ctx.reader))]
    tied = resting_ties(ctx)
    res = optimize_joint(ctx.body.params_from_numpy(ref.params), ctx.body, _object_track(ctx, ref.object_pose),
                         ctx.outputs["contacts"], ctx.camera, obs2d=ctx.outputs["human_observe"],
                         object_masks=obj_masks, human_masks=object_occluders(ctx, obj_masks),
                         cfg=textured_rotation_prior(ctx.cfg.joint_opt, getattr(ctx.outputs["object_track"], "source", None)),
                         progress=ctx.progress, tied=tied, tie_motion=ties_motion(ctx, tied))
    return JointOutput(ctx.body.params_to_numpy(res.params.detach()), res.object.pose, res.loss_log,
                       res.timings, res.steps_run)


def textured_rotation_prior(cfg, source):
    """The joint optimisation's settings ``cfg`` with the rotation prior's weight scaled by the share
    of the object track's tracked frames that followed the object's texture (``source`` "flow"):
    the prior keeps the rotation that the texture tracked; where the track had only the silhouette
    and the depth (a plain object) the mask term may correct it (synth-bench 16: 5.59 deg mean with
    the prior, 4.36 without). Unchanged without a source record or tracked frames."""
    src = None if source is None else np.asarray(source, dtype=object)
    tracked = 0 if src is None else int(np.isin(src, ("flow", "track", "hand")).sum())
    if tracked == 0:
        return cfg
    return replace(cfg, w_rot_prior=cfg.w_rot_prior * float((src == "flow").sum()) / tracked)


def resting_ties(ctx) -> np.ndarray | None:
    """The object track's rest runs as ties for the joint optimisation (a resting object keeps one
    pose), or None when the track has no source record."""
    from cari4d.object.rest import rest_ties

    source = getattr(ctx.outputs["object_track"], "source", None)
    return None if source is None else rest_ties(source)


def ties_motion(ctx, tied) -> np.ndarray | None:
    """(T, 4, 4) the camera's motion from each frame's tie frame to it, or None (no ties, or a
    still camera)."""
    motion = ctx.outputs["camera_motion"]
    if tied is None or not motion.moving:
        return None
    return np.stack([motion.between(int(a), t) for t, a in enumerate(tied)])


# --------------------------------------------------------------------------------------- result
def assemble_result(ctx) -> HOITrack:
    final = ctx.outputs["joint_opt"]
    human = _human_track(ctx, final.params)
    obj = _object_track(ctx, final.object_pose)
    T = len(ctx.reader)
    extras = {"object_scale": np.asarray(ctx.outputs["object_metric"].scale), **camera_keys(ctx)}
    sel = ctx.outputs["object_track"]
    if getattr(sel, "iou", None) is not None:
        extras["object_iou"] = np.asarray(sel.iou)
    if getattr(sel, "ambiguous", None) is not None:
        extras["object_pose_ambiguous"] = np.asarray(sel.ambiguous, bool)
    return HOITrack(frames=np.arange(T), object=obj, human=human, contacts=np.asarray(ctx.outputs["contacts"]),
                    extras=extras)


def object_metric_info(ctx) -> dict:
    """How the object's metric scale was found, for run.json (the anchor, the hands' factor, and
    why a provisional scale was kept)."""
    m, dep = ctx.outputs["object_metric"], ctx.outputs["depth"]
    out = {"scale": float(m.scale), "factor": float(m.factor), **m.info}
    if dep.backend == "body":
        out.update(ruler=dep.ruler, body_vs_hands_depth=dep.body_vs_hands)
    return out


def camera_keys(ctx) -> dict:
    """The camera of the result (docs/formats.md): intrinsics of the working frames, their size
    and the frame rate, so that a result can be reprojected without the input; and where its
    motion was estimated from the background, frame 0's camera frame (the world) -> each frame's."""
    cam = ctx.camera
    out = {"camera_K": cam.K, "image_size": np.array([cam.width, cam.height]), "fps": np.asarray(cam.fps)}
    motion = ctx.outputs.get("camera_motion")
    if motion is not None and motion.method in ("background", "static"):  # measured, not assumed
        out[WORLD_CAMERA_KEY] = np.asarray(motion.extrinsics, np.float64)
    return out
