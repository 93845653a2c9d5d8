"""The evaluation protocol of the paper and of its reference code (docs/evaluation.md), on `HOITrack`.

- Frames are matched by index (``HOITrack.frames``); only frames present in both tracks count, so
  a 1 fps ground truth evaluates a 30 fps prediction on its key frames.
- Alignment (`cari4d.eval.alignment`): ``first_frame`` by default, the reference's similarity fit
  (trimesh Procrustes with scale) of the first frame's body, applied to every frame.
- CD-h / CD-o / CD-c (`cari4d.eval.surface`): ``n_samples`` (8 196) samples per human and per
  object mesh, drawn independently for prediction and ground truth; CD-c on their unions.
- Acc-h: mean over the shared body joints (`evaluated_joints`) of |a_pred - a_gt|, a = x[t+1] - 2 x[t] + x[t-1], in cm/frame^2.
  Acc-o: the same on the object's surface centroid (independent of the object-frame convention).
- MPJPE: root-relative over the shared body joints (the reference); ``mpjpe_abs`` without the root.
- Object rotation: ``rot_err`` (absolute, symmetry aware) when prediction and ground truth share
  the object frame (the same mesh topology: a template run), ``rot_err_rel`` (since frame 0)
  always.
- Contacts: label precision/recall/F1/accuracy, and the reference's geometric accuracy
  ``contact_acc_geom`` (a hand joint within 1.5 cm of the object, agreement with the truth).
- Penetration: object samples inside the predicted body, in the prediction's own camera frame.
- Every metric that depends on the alignment is also reported in the camera frame
  (`EvalResult.camera_means`).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from cari4d.eval.alignment import (IDENTITY, JOINT_ALIASES, Alignment, Procrustes, Similarity,  # noqa: F401
                                   align_first_frame, fit_similarity, align_windows, apply_per_frame, canonical_joint,
                                   same_topology, shared_joints, surface_icp, transform_track)
from cari4d.eval.measures import (acceleration, acceleration_error, binary_scores, contact_counts,  # noqa: F401
                                  contact_metrics, contact_metrics_from_counts, hand_object_contact,
                                  joint_errors_cm, parse_symmetry, penetration_cm,
                                  relative_rotation_error_deg, rotation_error_deg)
from cari4d.eval.surface import M_TO_CM, TrackSamples, chamfer_views, draw_samples
from cari4d.core.types import HOITrack

# Units of every metric, for tables and JSON.
UNITS: dict[str, str] = {
    "cd_h": "cm", "cd_o": "cm", "cd_c": "cm",
    "acc_h": "cm/frame^2", "acc_o": "cm/frame^2",
    "mpjpe": "cm", "mpjpe_abs": "cm", "rot_err": "deg", "rot_err_rel": "deg", "trans_err": "cm",
    "pen_max": "cm", "pen_mean": "cm", "pen_inside": "%", "contact_acc_geom": "ratio",
}
for _side in ("left", "right", "both"):
    for _m in ("acc", "precision", "recall", "f1"):
        UNITS[f"contact_{_m}_{_side}"] = "ratio"

BODY_JOINTS = frozenset(n for n in JOINT_ALIASES if "index" not in n)

# Metrics that move with the alignment: computed once aligned and once in the camera frame.
ALIGNED_METRICS = ("cd_h", "cd_o", "cd_c", "acc_h", "acc_o", "mpjpe", "mpjpe_abs", "rot_err",
                   "rot_err_rel", "trans_err", "contact_acc_geom")


@dataclass
class EvalConfig:
    """Options of `evaluate`; the defaults are the reference's protocol."""

    alignment: Alignment = "first_frame"
    procrustes: Procrustes = "reference"  # trimesh's fit (the reference) or the Umeyama optimum
    window: int = 300  # frames per Procrustes window for alignment="window" (10 s at 30 fps)
    with_scale: bool = True  # similarity (True) or rigid (False) Procrustes
    n_samples: int = 8196  # surface samples per human and per object mesh (the reference's N)
    seed: int = 0
    chamfer_stride: int = 1  # evaluate chamfer / penetration on every k-th common frame
    contact_threshold: float = 0.5
    contact_distance: float = 0.015  # m: a hand joint this near the object is in contact (reference)
    penetration: bool = True
    penetration_samples: int = 2_000  # object surface points tested against the body per frame
    joint_map: dict[str, str] | None = None  # explicit pred joint name -> gt joint name
    # Different topologies and < 3 shared joints: align frame 0 by similarity ICP of the surfaces.
    surface_fallback: bool = True
    camera_frame: bool = True  # also report the alignment-dependent metrics without alignment


@dataclass
class EvalResult:
    """Per-frame values (NaN where a metric is not defined for a frame) and their means.

    ``counts`` says how many frames entered each mean and ``contact_counts`` holds the confusion
    matrices of the contact labels, so that a benchmark can pool all frames as the reference does.
    """

    frames: np.ndarray  # (T,) common frame indices
    per_frame: dict[str, np.ndarray]  # name -> (T,)
    means: dict[str, float]
    info: dict = field(default_factory=dict)  # alignment, shared joints, counts
    camera_means: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    contact_counts: dict[str, list[int]] = field(default_factory=dict)

    def to_dict(self, per_frame: bool = False) -> dict:
        out = {"means": dict(self.means), "units": {k: UNITS.get(k, "") for k in self.means},
               "info": dict(self.info), "num_frames": int(len(self.frames)),
               "counts": dict(self.counts), "contact_counts": dict(self.contact_counts)}
        if self.camera_means:
            out["camera_frame"] = dict(self.camera_means)
        if per_frame:
            out["frames"] = [int(f) for f in self.frames]
            out["per_frame"] = {k: [None if not np.isfinite(x) else float(x) for x in v]
                                for k, v in self.per_frame.items()}
        return out


def common_frames(pred: HOITrack, gt: HOITrack) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame indices present in both tracks and their positions ``(frames, idx_pred, idx_gt)``."""
    frames, ip, ig = np.intersect1d(np.asarray(pred.frames), np.asarray(gt.frames), return_indices=True)
    if len(frames) == 0:
        raise ValueError("prediction and ground truth share no frame index")
    return frames, ip, ig


def align(pred: HOITrack, gt: HOITrack, cfg: EvalConfig) -> tuple[list[Similarity], dict]:
    """Per-frame similarities moving `pred` onto `gt` (tracks already restricted to common frames)."""
    if cfg.alignment == "first_frame":
        return align_first_frame(pred, gt, cfg.with_scale, cfg.procrustes, cfg.joint_map,
                                 cfg.surface_fallback, cfg.seed)
    if cfg.alignment == "window":
        return align_windows(pred, gt, cfg.window, cfg.with_scale, cfg.procrustes, cfg.joint_map)
    if cfg.alignment == "none":
        return [IDENTITY] * pred.num_frames, {"alignment": "none"}
    raise ValueError(f"unknown alignment {cfg.alignment!r}; use 'first_frame', 'window' or 'none'")


def surface_centroid_track(track: HOITrack) -> np.ndarray:
    """(T, 3) the posed centroid of the object's surface: the same material point in every frame and
    independent of where the mesh puts its origin, so it compares meshes with different frames."""
    from cari4d.geometry.sampling import face_areas

    v, f = np.asarray(track.object.vertices, np.float64), np.asarray(track.object.faces)
    w = face_areas(v, f)
    c = (w[:, None] * v[f].mean(1)).sum(0) / w.sum()
    P = np.asarray(track.object.pose, np.float64)
    return P[:, :3, :3] @ c + P[:, :3, 3]


def evaluated_joints(pred_names: list[str], gt_names: list[str],
                     joint_map: dict[str, str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Joints of MPJPE and Acc-h: the shared body joints of `JOINT_ALIASES` (pelvis, hips, knees,
    ankles, shoulders, elbows, wrists, neck, head), so that two anny bodies and anny against SMPL
    are scored on the same 15 points as the reference's body joints; all shared joints when fewer
    than 3 of those are shared, or exactly ``joint_map`` when one is given."""
    jp, jg = shared_joints(pred_names, gt_names, joint_map)
    if joint_map:
        return jp, jg
    body = np.array([canonical_joint(gt_names[j]) in BODY_JOINTS for j in jg], bool)
    return (jp[body], jg[body]) if body.sum() >= 3 else (jp, jg)


def _hand_joint(names: list[str], side: str) -> int | None:
    """Index of the hand joint of the reference's geometric contact (index finger base, else wrist)."""
    canon = [canonical_joint(n) for n in names]
    for name in (f"{side}_index1", f"{side}_wrist"):
        if name in canon:
            return canon.index(name)
    return None


def _geometric_contacts(track: HOITrack, object_points: np.ndarray, positions: np.ndarray,
                        sims: list[Similarity], distance: float) -> np.ndarray | None:
    """(K, 2) bool hand-joint contacts at ``positions`` of a track, or None without hand joints."""
    idx = [_hand_joint(track.human.joint_names, s) for s in ("left", "right")]
    if None in idx:
        return None
    hands = apply_per_frame(np.asarray(track.human.joints, np.float64)[positions][:, idx],
                            [sims[i] for i in positions])
    return hand_object_contact(hands, object_points, distance)


def _view_metrics(pred: HOITrack, gt: HOITrack, frames: np.ndarray, sims: list[Similarity],
                  pred_object: np.ndarray, gs: TrackSamples, pos: np.ndarray, cfg: EvalConfig) -> dict[str, np.ndarray]:
    """The alignment-dependent per-frame metrics besides the chamfers, of `pred` moved by ``sims``
    (``pred_object``: the prediction's object samples at ``pos`` moved likewise)."""
    T = len(frames)
    out = {}
    jp, jg = evaluated_joints(pred.human.joint_names, gt.human.joint_names, cfg.joint_map)
    if len(jp):
        pj = apply_per_frame(pred.human.joints[:, jp], sims)
        gj = np.asarray(gt.human.joints[:, jg], np.float64)
        shared = [canonical_joint(gt.human.joint_names[j]) for j in jg]
        root = shared.index("pelvis") if "pelvis" in shared else None
        out["mpjpe"] = joint_errors_cm(pj, gj, root) if root is not None else np.full(T, np.nan)
        out["mpjpe_abs"] = joint_errors_cm(pj, gj, None)
        out["acc_h"] = acceleration_error(pj, gj, frames)
    pc = apply_per_frame(surface_centroid_track(pred)[:, None], sims)[:, 0]
    gc = surface_centroid_track(gt)
    out["acc_o"] = acceleration_error(pc, gc, frames)
    out["trans_err"] = np.linalg.norm(pc - gc, axis=-1) * M_TO_CM
    R_pred = np.stack([x.R for x in sims]) @ pred.object.pose[:, :3, :3]
    R_gt = np.asarray(gt.object.pose[:, :3, :3], np.float64)
    if same_topology(pred.object.faces, gt.object.faces, len(pred.object.vertices), len(gt.object.vertices)):
        out["rot_err"] = rotation_error_deg(R_pred, R_gt, gt.object.symmetry)
    out["rot_err_rel"] = relative_rotation_error_deg(R_pred, R_gt, gt.object.symmetry)
    cp = _geometric_contacts(pred, pred_object, pos, sims, cfg.contact_distance)
    cg = _geometric_contacts(gt, gs.object, pos, [IDENTITY] * T, cfg.contact_distance)
    if cp is not None and cg is not None:
        out["contact_acc_geom"] = np.full(T, np.nan)
        out["contact_acc_geom"][pos] = (cp == cg).mean(1)
    return out


def _penetration(pred: HOITrack, ps: TrackSamples, pos: np.ndarray, T: int, cfg: EvalConfig):
    step = max(1, cfg.n_samples // max(1, cfg.penetration_samples))
    return penetration_cm(ps.object[:, ::step], np.asarray(pred.human.vertices, np.float64)[pos],
                          pred.human.faces, pos, T)


def _nanmean(x: np.ndarray) -> float:
    x = np.asarray(x, np.float64)
    return float(np.mean(x[np.isfinite(x)])) if np.isfinite(x).any() else float("nan")


def evaluate(pred: HOITrack, gt: HOITrack, cfg: EvalConfig | None = None) -> EvalResult:
    """All metrics of `pred` against `gt` on their common frames (see the module docstring)."""
    cfg = cfg or EvalConfig()
    frames, ip, ig = common_frames(pred, gt)
    pred, gt = pred.subset(ip), gt.subset(ig)
    sims, info = align(pred, gt, cfg)
    T = len(frames)
    pos = np.arange(0, T, max(1, int(cfg.chamfer_stride)))
    ps_camera, gs = draw_samples(pred, gt, cfg.n_samples, cfg.seed, pos)
    views = {"aligned": sims}
    if cfg.camera_frame and cfg.alignment != "none":
        views["camera"] = [IDENTITY] * T
    with ThreadPoolExecutor(1) as side:  # the penetration's BVH queries overlap the chamfers' KD-tree queries
        penetration = side.submit(_penetration, pred, ps_camera, pos, T, cfg) if cfg.penetration else None
        chamfers = chamfer_views(pred, gt, ps_camera, gs, pos, views)
        per_frame = {**chamfers["aligned"],
                     **_view_metrics(pred, gt, frames, sims, apply_per_frame(ps_camera.object, [sims[i] for i in pos]),
                                     gs, pos, cfg)}
        camera = {}
        if "camera" in views:
            camera = {**chamfers["camera"],
                      **_view_metrics(pred, gt, frames, views["camera"], ps_camera.object, gs, pos, cfg)}
        if penetration is not None:
            per_frame["pen_max"], per_frame["pen_mean"], per_frame["pen_inside"] = penetration.result()

    means = {k: _nanmean(v) for k, v in per_frame.items()}
    counts = {k: int(np.isfinite(v).sum()) for k, v in per_frame.items()}
    confusion = contact_counts(pred.contacts, gt.contacts, cfg.contact_threshold)
    means.update(contact_metrics_from_counts(confusion))
    camera_means = {k: _nanmean(v) for k, v in camera.items()}
    if cfg.alignment == "none" and cfg.camera_frame:
        camera_means = {k: means[k] for k in ALIGNED_METRICS if k in means}
    info.update(shared_joints=int(len(shared_joints(pred.human.joint_names, gt.human.joint_names,
                                                     cfg.joint_map)[0])),
                evaluated_joints=int(len(evaluated_joints(pred.human.joint_names, gt.human.joint_names,
                                                          cfg.joint_map)[0])),
                chamfer_frames=int(len(pos)), samples=cfg.n_samples, object_symmetry=gt.object.symmetry,
                object_frame="shared" if "rot_err" in per_frame else "own")
    return EvalResult(frames=frames, per_frame=per_frame, means=means, info=info, camera_means=camera_means,
                      counts=counts, contact_counts=confusion)
