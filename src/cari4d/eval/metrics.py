"""Evaluation metrics of the paper's protocol (METHOD.md section 6), pure functions on `HOITrack`.

Protocol
- Frames are matched by index (``HOITrack.frames``); only frames present in both tracks count, so
  a 1 fps ground truth evaluates a 30 fps prediction on its key frames.
- Alignment ``"first_frame"`` (CARI4D): one similarity Procrustes from the predicted human of the
  first common frame onto the ground truth (on vertices when the topologies match, otherwise on the
  joints both bodies share by name), applied unchanged to every frame, human and object.
  ``"window"`` (VisTracker / RHOBIN tracking): one Procrustes per window of ``window`` frames on
  all human and object vertices of the window (object vertices only when the object topologies
  match). ``"none"``: no alignment.
- CD-h / CD-o / CD-c: mean unsquared nearest-neighbour distance each way, summed, in cm, between
  ``n_samples`` area-weighted surface samples of each mesh. Samples are drawn once per track on the
  template topology (fixed seed) and re-placed on every posed frame with their barycentrics.
  CD-c uses the union of the human and object samples, subsampled in proportion to their areas so
  that it equals sampling the combined mesh.
- Acc-h: mean over shared joints of |a_pred - a_gt| with a = x[t+1] - 2 x[t] + x[t-1], in
  cm/frame^2, only where three consecutive frame indices are present. Acc-o: the same on the object
  centroid (the mean of its surface samples, independent of the object-frame convention).
- Object rotation error (degrees, symmetry aware) and translation error (cm, centroid distance)
  are meaningful only when prediction and ground truth share the object frame (a given template).
- Contacts: a hand is in contact where its value is > ``contact_threshold`` (predicted
  probabilities and ground-truth labels alike).
- Penetration: object surface points inside the predicted body (negative signed distance), depth
  in cm: per frame the maximum and the mean over the inside points (0 when none is inside), and
  the share of the object's samples that is inside (%). The mean depth alone can rise when an
  optimisation pushes most points out and leaves a few shallow ones, so read it with the share.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from cari4d.types import HOITrack

M_TO_CM = 100.0

# Units of every metric, for tables and JSON.
UNITS: dict[str, str] = {
    "cd_h": "cm", "cd_o": "cm", "cd_c": "cm",
    "acc_h": "cm/frame^2", "acc_o": "cm/frame^2",
    "mpjpe": "cm", "rot_err": "deg", "trans_err": "cm",
    "pen_max": "cm", "pen_mean": "cm", "pen_inside": "%",
}
for _side in ("left", "right", "both"):
    for _m in ("acc", "precision", "recall", "f1"):
        UNITS[f"contact_{_m}_{_side}"] = "ratio"

# Joint names of common body models that denote the same anatomical point (SMPL / SMPL-H / SMPL-X
# names first, then anny's bone names). Matching is by these canonical names after exact matches.
JOINT_ALIASES: dict[str, tuple[str, ...]] = {
    "pelvis": ("pelvis", "root", "hips"),
    "left_hip": ("left_hip", "upperleg01.l"),
    "right_hip": ("right_hip", "upperleg01.r"),
    "left_knee": ("left_knee", "lowerleg01.l"),
    "right_knee": ("right_knee", "lowerleg01.r"),
    "left_ankle": ("left_ankle", "foot.l"),
    "right_ankle": ("right_ankle", "foot.r"),
    "left_shoulder": ("left_shoulder", "upperarm01.l"),
    "right_shoulder": ("right_shoulder", "upperarm01.r"),
    "left_elbow": ("left_elbow", "lowerarm01.l"),
    "right_elbow": ("right_elbow", "lowerarm01.r"),
    "left_wrist": ("left_wrist", "wrist.l"),
    "right_wrist": ("right_wrist", "wrist.r"),
    "neck": ("neck", "neck01"),
    "head": ("head",),
}
_CANONICAL = {alias: name for name, aliases in JOINT_ALIASES.items() for alias in aliases}


@dataclass
class EvalConfig:
    """Options of `evaluate`; the defaults are the paper's protocol."""

    alignment: str = "first_frame"  # "first_frame" | "window" | "none"
    window: int = 300  # frames per Procrustes window for alignment="window" (10 s at 30 fps)
    with_scale: bool = True  # similarity (True) or rigid (False) Procrustes
    n_samples: int = 10_000  # surface samples per mesh for chamfer
    seed: int = 0
    chamfer_stride: int = 1  # evaluate chamfer / penetration on every k-th common frame
    contact_threshold: float = 0.5
    penetration: bool = True
    penetration_samples: int = 2_000  # object surface points tested against the body per frame
    joint_map: dict[str, str] | None = None  # explicit pred joint name -> gt joint name
    # Different topologies and < 3 shared joints: align frame 0 by similarity ICP of the surfaces.
    surface_fallback: bool = True


@dataclass
class EvalResult:
    """Per-frame values (NaN where a metric is not defined for a frame) and their means."""

    frames: np.ndarray  # (T,) common frame indices
    per_frame: dict[str, np.ndarray]  # name -> (T,)
    means: dict[str, float]
    info: dict = field(default_factory=dict)  # alignment, shared joints, counts

    def to_dict(self, per_frame: bool = False) -> dict:
        out = {"means": dict(self.means), "units": {k: UNITS.get(k, "") for k in self.means},
               "info": dict(self.info), "num_frames": int(len(self.frames))}
        if per_frame:
            out["frames"] = [int(f) for f in self.frames]
            out["per_frame"] = {k: [None if not np.isfinite(x) else float(x) for x in v]
                                for k, v in self.per_frame.items()}
        return out


# ----------------------------------------------------------------------------------------------
# Frames, joints, alignment


def common_frames(pred: HOITrack, gt: HOITrack) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame indices present in both tracks and their positions ``(frames, idx_pred, idx_gt)``."""
    frames, ip, ig = np.intersect1d(np.asarray(pred.frames), np.asarray(gt.frames), return_indices=True)
    if len(frames) == 0:
        raise ValueError("prediction and ground truth share no frame index")
    return frames, ip, ig


def _canonical(name: str) -> str:
    n = name.strip().lower()
    return _CANONICAL.get(n, n)


def shared_joints(pred_names: list[str], gt_names: list[str],
                  joint_map: dict[str, str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(idx_pred, idx_gt)`` of the joints both bodies share.

    Names match exactly, else through `JOINT_ALIASES` (e.g. SMPL ``left_wrist`` = anny
    ``wrist.L``), else through the explicit ``joint_map`` (pred name -> gt name).
    """
    if joint_map:
        gt_pos = {n: i for i, n in enumerate(gt_names)}
        pairs = [(i, gt_pos[joint_map[n]]) for i, n in enumerate(pred_names)
                 if n in joint_map and joint_map[n] in gt_pos]
    else:
        gt_pos = {}
        for i, n in enumerate(gt_names):
            gt_pos.setdefault(n, i)
            gt_pos.setdefault(_canonical(n), i)
        pairs, used = [], set()
        for i, n in enumerate(pred_names):
            j = gt_pos.get(n, gt_pos.get(_canonical(n)))
            if j is not None and j not in used:
                pairs.append((i, j))
                used.add(j)
    if not pairs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    a = np.asarray(pairs, np.int64)
    return a[:, 0], a[:, 1]


def same_topology(faces_a: np.ndarray, faces_b: np.ndarray, nv_a: int, nv_b: int) -> bool:
    return nv_a == nv_b and faces_a.shape == faces_b.shape and bool(np.array_equal(faces_a, faces_b))


@dataclass(frozen=True)
class Similarity:
    """p -> s R p + t."""

    s: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.s * (points @ self.R.T) + self.t


def transform_track(track: HOITrack, sim: Similarity) -> HOITrack:
    """The whole track moved by one similarity (e.g. to view an aligned prediction).

    The object keeps a rigid pose: its mesh is scaled by s, its rotation becomes R R_o and its
    translation s R t_o + t, so the posed vertices are exactly ``sim.apply`` of the originals.
    """
    h, o = track.human, track.object
    pose = np.array(o.pose, dtype=np.float64, copy=True)
    pose[:, :3, :3] = sim.R @ pose[:, :3, :3]
    pose[:, :3, 3] = sim.apply(np.asarray(o.pose)[:, :3, 3])
    return HOITrack(
        track.frames,
        replace(o, vertices=np.asarray(o.vertices, np.float64) * sim.s, pose=pose),
        replace(h, vertices=sim.apply(np.asarray(h.vertices, np.float64)).astype(np.float32),
                joints=sim.apply(np.asarray(h.joints, np.float64))),
        track.contacts, dict(track.extras),
    )


def apply_per_frame(points: np.ndarray, sims: list[Similarity]) -> np.ndarray:
    """(T, N, 3) points, frame t moved by ``sims[t]``."""
    s = np.array([x.s for x in sims])[:, None, None]
    R = np.stack([x.R for x in sims])
    t = np.stack([x.t for x in sims])[:, None]
    return s * np.einsum("tij,tnj->tni", R, np.asarray(points, np.float64)) + t


def _procrustes(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> Similarity:
    from cari4d.geometry.procrustes import similarity_procrustes

    s, R, t = similarity_procrustes(src, dst, with_scale=with_scale)
    return Similarity(float(s), np.asarray(R), np.asarray(t))


def _human_correspondence(pred: HOITrack, gt: HOITrack, cfg: EvalConfig):
    """(pred (T, N, 3), gt (T, N, 3), kind) corresponding human points for Procrustes."""
    ph, gh = pred.human, gt.human
    if same_topology(ph.faces, gh.faces, ph.vertices.shape[1], gh.vertices.shape[1]):
        return ph.vertices, gh.vertices, "vertices"
    ip, ig = shared_joints(ph.joint_names, gh.joint_names, cfg.joint_map)
    if len(ip) >= 3:
        return ph.joints[:, ip], gh.joints[:, ig], f"joints ({len(ip)})"
    if not cfg.surface_fallback:
        raise ValueError(f"the predicted ({ph.body_model}) and ground-truth ({gh.body_model}) bodies "
                         f"share {len(ip)} joints by name, at least 3 are needed to align them; "
                         "pass EvalConfig.joint_map or allow surface_fallback")
    return None, None, f"surface ICP (shared joints: {len(ip)})"


def surface_icp(src: np.ndarray, dst: np.ndarray, with_scale: bool = True, iters: int = 30) -> Similarity:
    """Similarity ICP of point set ``src`` (N, 3) onto ``dst`` (M, 3) (no correspondences).

    Starts from matching centroids and RMS radii (the rotation from the identity: both bodies are
    in camera frames that roughly agree), then alternates nearest neighbours and Procrustes.
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(dst)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    s0 = np.sqrt(((dst - mu_d) ** 2).sum(1).mean() / ((src - mu_s) ** 2).sum(1).mean()) if with_scale else 1.0
    sim = Similarity(float(s0), np.eye(3), mu_d - s0 * mu_s)
    for _ in range(iters):
        moved = sim.apply(src)
        _, idx = tree.query(moved)
        new = _procrustes(src, dst[idx], with_scale)
        if np.abs(new.apply(src) - moved).max() < 1e-7:
            return new
        sim = new
    return sim


def align_first_frame(pred: HOITrack, gt: HOITrack, cfg: EvalConfig) -> tuple[list[Similarity], dict]:
    """Similarity of the first frame's human, applied to every frame. Tracks share frames."""
    src, dst, kind = _human_correspondence(pred, gt, cfg)
    if src is None:
        from cari4d.geometry.sampling import sample_surface

        a = sample_surface(np.asarray(pred.human.vertices[0], np.float64), pred.human.faces, 5000, cfg.seed)[0]
        b = sample_surface(np.asarray(gt.human.vertices[0], np.float64), gt.human.faces, 5000, cfg.seed)[0]
        sim = surface_icp(a, b, cfg.with_scale)
        return [sim] * pred.num_frames, {"alignment": "first_frame", "aligned_on": kind, "scale": sim.s}
    sim = _procrustes(np.asarray(src[0], np.float64), np.asarray(dst[0], np.float64), cfg.with_scale)
    return [sim] * pred.num_frames, {"alignment": "first_frame", "aligned_on": kind, "scale": sim.s}


def align_windows(pred: HOITrack, gt: HOITrack, cfg: EvalConfig) -> tuple[list[Similarity], dict]:
    """One similarity per window of ``cfg.window`` frames on the combined human+object points."""
    src_h, dst_h, kind = _human_correspondence(pred, gt, cfg)
    if src_h is None:
        raise ValueError("window alignment needs corresponding human points (same topology or >= 3 "
                         "shared joints)")
    use_obj = same_topology(pred.object.faces, gt.object.faces,
                            len(pred.object.vertices), len(gt.object.vertices))
    if use_obj:
        src_o, dst_o = pred.object.posed_vertices(), gt.object.posed_vertices()
        kind += " + object vertices"
    T, sims = pred.num_frames, []
    for start in range(0, T, cfg.window):
        sl = slice(start, min(T, start + cfg.window))
        src = [np.asarray(src_h[sl], np.float64).reshape(-1, 3)]
        dst = [np.asarray(dst_h[sl], np.float64).reshape(-1, 3)]
        if use_obj:
            src.append(src_o[sl].reshape(-1, 3))
            dst.append(dst_o[sl].reshape(-1, 3))
        sim = _procrustes(np.concatenate(src), np.concatenate(dst), cfg.with_scale)
        sims += [sim] * (sl.stop - sl.start)
    return sims, {"alignment": "window", "window": cfg.window, "aligned_on": kind,
                  "scale": [x.s for x in sims[:: cfg.window]]}


def align(pred: HOITrack, gt: HOITrack, cfg: EvalConfig) -> tuple[list[Similarity], dict]:
    """Per-frame similarities moving `pred` onto `gt` (tracks already restricted to common frames)."""
    if cfg.alignment == "first_frame":
        return align_first_frame(pred, gt, cfg)
    if cfg.alignment == "window":
        return align_windows(pred, gt, cfg)
    if cfg.alignment == "none":
        return [Similarity(1.0, np.eye(3), np.zeros(3))] * pred.num_frames, {"alignment": "none"}
    raise ValueError(f"unknown alignment {cfg.alignment!r}; use 'first_frame', 'window' or 'none'")


# ----------------------------------------------------------------------------------------------
# Surface samples and chamfer


@dataclass
class SurfaceSamples:
    """Surface samples of a track posed at some frame positions, and the object centroid everywhere."""

    human: np.ndarray  # (K, n, 3) at the requested positions
    object: np.ndarray  # (K, n, 3) at the requested positions
    object_centroid: np.ndarray  # (T, 3) mean of the object samples in every frame
    human_area: float
    object_area: float


def surface_samples(track: HOITrack, n: int, seed: int = 0, positions: np.ndarray | None = None,
                    sims: list[Similarity] | None = None) -> SurfaceSamples:
    """Sample the template topologies once (human on its first frame) and pose them at ``positions``.

    ``sims`` (one per frame) moves the posed samples, e.g. by the evaluation alignment.
    """
    from cari4d.geometry.sampling import face_areas, points_from_barycentric, sample_surface

    h, o = track.human, track.object
    T = track.num_frames
    pos = np.arange(T) if positions is None else np.asarray(positions)
    v0 = np.asarray(h.vertices[0], np.float64)
    _, fi, bary = sample_surface(v0, h.faces, n, seed=seed)
    human = points_from_barycentric(np.asarray(h.vertices[pos], np.float64), h.faces, fi, bary)
    obj_local, _, _ = sample_surface(np.asarray(o.vertices, np.float64), o.faces, n, seed=seed + 1)
    P = np.asarray(o.pose, np.float64)
    obj = np.einsum("tij,nj->tni", P[pos, :3, :3], obj_local) + P[pos, None, :3, 3]
    centroid = P[:, :3, :3] @ obj_local.mean(0) + P[:, :3, 3]
    if sims is not None:
        human = apply_per_frame(human, [sims[i] for i in pos])
        obj = apply_per_frame(obj, [sims[i] for i in pos])
        centroid = apply_per_frame(centroid[:, None], sims)[:, 0]
    return SurfaceSamples(human, obj, centroid, float(face_areas(v0, h.faces).sum()),
                          float(face_areas(o.vertices, o.faces).sum()))


def chamfer_cm(a: np.ndarray, b: np.ndarray) -> float:
    """Sum of the two mean nearest-neighbour distances between point sets, in cm."""
    from cari4d.geometry.chamfer import chamfer

    ab, ba = chamfer(a, b)
    return (ab + ba) * M_TO_CM


def _combined(s: SurfaceSamples, t: int) -> np.ndarray:
    # Prefixes of i.i.d. samples are i.i.d. samples: take counts proportional to the areas.
    n = s.human.shape[1]
    n_h = int(round(n * s.human_area / (s.human_area + s.object_area)))
    n_h = min(max(n_h, 1), n - 1)
    return np.concatenate([s.human[t, :n_h], s.object[t, : n - n_h]])


def chamfer_metrics(pred_s: SurfaceSamples, gt_s: SurfaceSamples, frame_pos: np.ndarray) -> dict[str, np.ndarray]:
    """CD-h, CD-o, CD-c (cm) at positions ``frame_pos`` (where the samples were placed); NaN elsewhere."""
    T = pred_s.object_centroid.shape[0]
    out = {k: np.full(T, np.nan) for k in ("cd_h", "cd_o", "cd_c")}
    for k, t in enumerate(frame_pos):
        out["cd_h"][t] = chamfer_cm(pred_s.human[k], gt_s.human[k])
        out["cd_o"][t] = chamfer_cm(pred_s.object[k], gt_s.object[k])
        out["cd_c"][t] = chamfer_cm(_combined(pred_s, k), _combined(gt_s, k))
    return out


# ----------------------------------------------------------------------------------------------
# Motion, pose and contact metrics


def acceleration(x: np.ndarray) -> np.ndarray:
    """(T, ..., 3) positions -> (T-2, ..., 3) second differences x[t+1] - 2 x[t] + x[t-1]."""
    return x[2:] - 2.0 * x[1:-1] + x[:-2]


def acceleration_error(pred: np.ndarray, gt: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Per-frame acceleration error in cm/frame^2 of (T, J, 3) or (T, 3) positions (metres).

    Value at t is the mean over points of |a_pred(t) - a_gt(t)|, defined where frames t-1, t, t+1
    are consecutive indices; NaN elsewhere (first, last and gap frames).
    """
    p = pred.reshape(len(pred), -1, 3)
    g = gt.reshape(len(gt), -1, 3)
    out = np.full(len(frames), np.nan)
    if len(frames) < 3:
        return out
    err = np.linalg.norm(acceleration(p) - acceleration(g), axis=-1).mean(-1) * M_TO_CM
    f = np.asarray(frames)
    ok = (f[1:-1] - f[:-2] == 1) & (f[2:] - f[1:-1] == 1)
    out[1:-1] = np.where(ok, err, np.nan)
    return out


def mpjpe_cm(pred_joints: np.ndarray, gt_joints: np.ndarray) -> np.ndarray:
    """(T, J, 3), (T, J, 3) -> (T,) mean per-joint position error in cm."""
    return np.linalg.norm(pred_joints - gt_joints, axis=-1).mean(-1) * M_TO_CM


def _axis_vector(axis: str) -> np.ndarray:
    if axis not in ("x", "y", "z"):
        raise ValueError(f"symmetry axis must be x, y or z, got {axis!r}")
    return np.eye(3)["xyz".index(axis)]


def parse_symmetry(symmetry: str) -> tuple[str, int, np.ndarray | None]:
    """``"none"`` | ``"discrete:N:axis"`` | ``"continuous:axis"`` -> (kind, N, axis vector)."""
    parts = (symmetry or "none").split(":")
    if parts[0] == "none":
        return "none", 1, None
    if parts[0] == "continuous" and len(parts) == 2:
        return "continuous", 0, _axis_vector(parts[1])
    if parts[0] == "discrete" and len(parts) == 3 and int(parts[1]) >= 1:
        return "discrete", int(parts[1]), _axis_vector(parts[2])
    raise ValueError(f"object symmetry {symmetry!r} is not 'none', 'discrete:N:axis' or 'continuous:axis'")


def rotation_error_deg(R_pred: np.ndarray, R_gt: np.ndarray, symmetry: str = "none") -> np.ndarray:
    """(T, 3, 3), (T, 3, 3) -> (T,) geodesic angle in degrees, minimised over the object symmetry.

    Discrete N-fold symmetry about an object axis a: min over k of angle(R_pred, R_gt Rot(a, 2 pi k / N)).
    Continuous symmetry: the angle between the axis directions R_pred a and R_gt a (spin ignored).
    """
    from cari4d.geometry.rotations import geodesic_angle

    R_pred, R_gt = np.asarray(R_pred, np.float64), np.asarray(R_gt, np.float64)
    kind, n, a = parse_symmetry(symmetry)
    if kind == "continuous":
        cos = np.einsum("ti,ti->t", R_pred @ a, R_gt @ a)
        return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    if kind == "none":
        return np.degrees(geodesic_angle(R_pred, R_gt))
    from scipy.spatial.transform import Rotation

    S = Rotation.from_rotvec(np.outer(2 * np.pi * np.arange(n) / n, a)).as_matrix()  # (N, 3, 3)
    cand = np.einsum("tij,kjl->tkil", R_gt, S)
    return np.degrees(geodesic_angle(R_pred[:, None], cand).min(1))


def binary_scores(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Accuracy, precision, recall, F1 of boolean arrays.

    With no predicted (resp. no true) positives precision (resp. recall) is 1 when there is nothing
    to find / nothing claimed wrongly, i.e. when the other count is also zero, else 0.
    """
    pred, gt = np.asarray(pred, bool).ravel(), np.asarray(gt, bool).ravel()
    tp = int(np.sum(pred & gt))
    fp = int(np.sum(pred & ~gt))
    fn = int(np.sum(~pred & gt))
    acc = float(np.mean(pred == gt)) if pred.size else float("nan")
    precision = tp / (tp + fp) if tp + fp else (1.0 if fn == 0 else 0.0)
    recall = tp / (tp + fn) if tp + fn else (1.0 if fp == 0 else 0.0)
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"acc": acc, "precision": float(precision), "recall": float(recall), "f1": float(f1)}


def contact_metrics(pred_contacts: np.ndarray, gt_contacts: np.ndarray, threshold: float = 0.5) -> dict[str, float]:
    """(T, 2), (T, 2) -> contact_{acc,precision,recall,f1}_{left,right,both}."""
    p = np.asarray(pred_contacts) > threshold
    g = np.asarray(gt_contacts) > threshold
    out = {}
    for name, sl in (("left", 0), ("right", 1), ("both", slice(None))):
        for k, v in binary_scores(p[:, sl], g[:, sl]).items():
            out[f"contact_{k}_{name}"] = v
    return out


def penetration_cm(object_points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray,
                   frame_pos: np.ndarray, num_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame (max, mean) depth in cm of object points inside the body and the percentage of
    the points that is inside; NaN at other frames.

    object_points (K, n, 3) and body_vertices (K, V, 3) at the K positions ``frame_pos``.
    The mean is over the inside points, 0 if none is inside.
    """
    from cari4d.geometry.mesh_query import signed_distance

    pmax, pmean, inside = (np.full(num_frames, np.nan) for _ in range(3))
    for k, t in enumerate(frame_pos):
        pts, body = object_points[k], body_vertices[k]
        # Points outside the body's bounding box cannot be inside it: skip the SDF query for them.
        near = np.all((pts >= body.min(0)) & (pts <= body.max(0)), axis=1)
        sd = np.asarray(signed_distance(pts[near], body, body_faces)) if near.any() else np.zeros(0)
        depth = -sd[sd < 0]
        pmax[t] = depth.max() * M_TO_CM if depth.size else 0.0
        pmean[t] = depth.mean() * M_TO_CM if depth.size else 0.0
        inside[t] = 100.0 * depth.size / max(len(pts), 1)
    return pmax, pmean, inside


# ----------------------------------------------------------------------------------------------
# Everything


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
    chamfer_pos = np.arange(0, T, max(1, int(cfg.chamfer_stride)))

    ps = surface_samples(pred, cfg.n_samples, cfg.seed, chamfer_pos, sims)
    gs = surface_samples(gt, cfg.n_samples, cfg.seed, chamfer_pos)
    per_frame = chamfer_metrics(ps, gs, chamfer_pos)

    jp, jg = shared_joints(pred.human.joint_names, gt.human.joint_names, cfg.joint_map)
    if len(jp):
        pj, gj = apply_per_frame(pred.human.joints[:, jp], sims), np.asarray(gt.human.joints[:, jg], np.float64)
        per_frame["mpjpe"] = mpjpe_cm(pj, gj)
        per_frame["acc_h"] = acceleration_error(pj, gj, frames)
    pc, gc = ps.object_centroid, gs.object_centroid
    per_frame["acc_o"] = acceleration_error(pc, gc, frames)
    per_frame["trans_err"] = np.linalg.norm(pc - gc, axis=-1) * M_TO_CM
    R_align = np.stack([x.R for x in sims])
    per_frame["rot_err"] = rotation_error_deg(R_align @ pred.object.pose[:, :3, :3], gt.object.pose[:, :3, :3],
                                              gt.object.symmetry)
    if cfg.penetration:
        step = max(1, cfg.n_samples // max(1, cfg.penetration_samples))
        body = apply_per_frame(pred.human.vertices[chamfer_pos], [sims[i] for i in chamfer_pos])
        per_frame["pen_max"], per_frame["pen_mean"], per_frame["pen_inside"] = penetration_cm(
            ps.object[:, ::step], body, pred.human.faces, chamfer_pos, T)

    means = {k: _nanmean(v) for k, v in per_frame.items()}
    means.update(contact_metrics(pred.contacts, gt.contacts, cfg.contact_threshold))
    info.update(shared_joints=int(len(jp)), chamfer_frames=int(len(chamfer_pos)), samples=cfg.n_samples,
                object_symmetry=gt.object.symmetry)
    return EvalResult(frames=frames, per_frame=per_frame, means=means, info=info)
