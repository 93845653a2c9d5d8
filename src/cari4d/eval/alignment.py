"""Alignment of a predicted track onto the ground truth before the errors are measured.

``first_frame`` (the paper, docs/evaluation.md): one similarity from the predicted human of the
first common frame onto the ground truth, applied unchanged to every frame, human and object.
``window`` (VisTracker / RHOBIN tracking): one similarity per window of frames on all human (and,
when the object meshes share a topology, object) points. ``none``: camera-frame errors.

Two similarity fits: ``reference`` is the reference implementation's, trimesh's Procrustes
(scale = ratio of the RMS radii about the centroids, reflections allowed, as called there with
its defaults); ``umeyama`` is the least-squares optimal scale with a proper rotation (roma).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from cari4d.core.types import HOITrack

Alignment = Literal["first_frame", "window", "none"]
Procrustes = Literal["reference", "umeyama"]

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
    "left_index1": ("left_index1", "finger2-1.l"),
    "right_index1": ("right_index1", "finger2-1.r"),
    "neck": ("neck", "neck01"),
    "head": ("head",),
}
_CANONICAL = {alias: name for name, aliases in JOINT_ALIASES.items() for alias in aliases}


def canonical_joint(name: str) -> str:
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
            gt_pos.setdefault(canonical_joint(n), i)
        pairs, used = [], set()
        for i, n in enumerate(pred_names):
            j = gt_pos.get(n, gt_pos.get(canonical_joint(n)))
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
    """p -> s R p + t (R orthogonal; a reflection only if the reference fit chose one)."""

    s: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.s * (points @ self.R.T) + self.t


IDENTITY = Similarity(1.0, np.eye(3), np.zeros(3))


def reference_similarity(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Similarity:
    """The reference's fit, `trimesh.registration.procrustes(src, dst)` with its defaults (written
    here from its definition, so that `cari4d eval` need not import trimesh; a test checks that the
    two agree): both point sets centred, divided by their RMS radii, R = U V^T from the SVD of
    their cross-covariance (reflections allowed) and s = RMS(dst) / RMS(src)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    rms_s, rms_d = (np.sqrt((a * a).sum(1).mean()), np.sqrt((b * b).sum(1).mean())) if with_scale else (1.0, 1.0)
    u, _, vt = np.linalg.svd((b / rms_d).T @ (a / rms_s))
    R = u @ vt
    s = float(rms_d / rms_s)
    return Similarity(s, R, mu_d - s * R @ mu_s)


def fit_similarity(src: np.ndarray, dst: np.ndarray, with_scale: bool = True,
                   method: Procrustes = "reference") -> Similarity:
    """Similarity from corresponding points ``src`` (N, 3) onto ``dst`` (N, 3)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if method == "reference":
        return reference_similarity(src, dst, with_scale)
    if method == "umeyama":
        from cari4d.geometry.procrustes import similarity_procrustes

        s, R, t = similarity_procrustes(src, dst, with_scale=with_scale)
        return Similarity(float(s), np.asarray(R), np.asarray(t))
    raise ValueError(f"unknown Procrustes method {method!r}; use 'reference' or 'umeyama'")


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
    return s * (np.asarray(points, np.float64) @ R.transpose(0, 2, 1)) + t  # matmul: ~8x einsum here


def human_correspondence(pred: HOITrack, gt: HOITrack, joint_map: dict[str, str] | None = None,
                         surface_fallback: bool = True):
    """(pred (T, N, 3), gt (T, N, 3), kind) corresponding human points, or (None, None, kind)."""
    ph, gh = pred.human, gt.human
    if same_topology(ph.faces, gh.faces, ph.vertices.shape[1], gh.vertices.shape[1]):
        return ph.vertices, gh.vertices, "vertices"
    ip, ig = shared_joints(ph.joint_names, gh.joint_names, joint_map)
    if len(ip) >= 3:
        return ph.joints[:, ip], gh.joints[:, ig], f"joints ({len(ip)})"
    if not surface_fallback:
        raise ValueError(f"the predicted ({ph.body_model}) and ground-truth ({gh.body_model}) bodies "
                         f"share {len(ip)} joints by name, at least 3 are needed to align them; "
                         "pass EvalConfig.joint_map or allow surface_fallback")
    return None, None, f"surface ICP (shared joints: {len(ip)})"


def surface_icp(src: np.ndarray, dst: np.ndarray, with_scale: bool = True, iters: int = 30,
                method: Procrustes = "reference") -> Similarity:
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
        new = fit_similarity(src, dst[idx], with_scale, method)
        if np.abs(new.apply(src) - moved).max() < 1e-7:
            return new
        sim = new
    return sim


def align_first_frame(pred: HOITrack, gt: HOITrack, with_scale: bool = True,
                      method: Procrustes = "reference", joint_map=None, surface_fallback: bool = True,
                      seed: int = 0) -> tuple[list[Similarity], dict]:
    """The first frame's human similarity, applied to every frame. Tracks share frames."""
    src, dst, kind = human_correspondence(pred, gt, joint_map, surface_fallback)
    if src is None:
        from cari4d.geometry.sampling import sample_surface

        a = sample_surface(np.asarray(pred.human.vertices[0], np.float64), pred.human.faces, 5000, seed)[0]
        b = sample_surface(np.asarray(gt.human.vertices[0], np.float64), gt.human.faces, 5000, seed)[0]
        sim = surface_icp(a, b, with_scale, method=method)
    else:
        sim = fit_similarity(src[0], dst[0], with_scale, method)
    info = {"alignment": "first_frame", "procrustes": method, "aligned_on": kind, "scale": sim.s}
    return [sim] * pred.num_frames, info


def align_windows(pred: HOITrack, gt: HOITrack, window: int, with_scale: bool = True,
                  method: Procrustes = "reference", joint_map=None) -> tuple[list[Similarity], dict]:
    """One similarity per window of ``window`` frames on the combined human+object points."""
    src_h, dst_h, kind = human_correspondence(pred, gt, joint_map, surface_fallback=False)
    use_obj = same_topology(pred.object.faces, gt.object.faces,
                            len(pred.object.vertices), len(gt.object.vertices))
    if use_obj:
        src_o, dst_o = pred.object.posed_vertices(), gt.object.posed_vertices()
        kind += " + object vertices"
    T, sims = pred.num_frames, []
    for start in range(0, T, window):
        sl = slice(start, min(T, start + window))
        src = [np.asarray(src_h[sl], np.float64).reshape(-1, 3)]
        dst = [np.asarray(dst_h[sl], np.float64).reshape(-1, 3)]
        if use_obj:
            src.append(src_o[sl].reshape(-1, 3))
            dst.append(dst_o[sl].reshape(-1, 3))
        sim = fit_similarity(np.concatenate(src), np.concatenate(dst), with_scale, method)
        sims += [sim] * (sl.stop - sl.start)
    return sims, {"alignment": "window", "procrustes": method, "window": window, "aligned_on": kind,
                  "scale": [x.s for x in sims[::window]]}
