"""The object's motion between two frames from its texture: feature tracks lifted onto the mesh.

The silhouette and the depth of a compact or near-symmetric object barely change while it turns,
so a tracker that follows them lags behind a turn or slides into a symmetric twin. The image
texture does move with the object. `flow_pose` predicts the object's pose in the next frame:

1. the mesh rendered at the previous pose gives, for every pixel of its visible surface, the
   object-frame point seen there (where the observed mask, not covered by the person, agrees);
2. corners there (``cv2.goodFeaturesToTrack``, up to ``max_points``) are tracked into the next
   frame by pyramidal Lucas-Kanade and back (forward-backward error <= ``fb_max_px``);
3. ``cv2.solvePnPRansac`` from those object points to their tracked pixels, started at the previous
   pose, and a Levenberg-Marquardt polish on the inliers (reprojection <= ``ransac_px``).

No prediction (None) with fewer than ``min_inliers`` inliers, or under ``min_inlier_ratio`` of the
tracks: a plain-coloured object, one hidden by the hand, or a cut. The selection then tries the
holding hand's turn (`cari4d.object.hand_cue`), else tracks from the previous pose as before
(`cari4d.object.selection`, docs/object_track.md). `texture_agreement`, `polish_by_texture` and
`pick_by_texture` choose among the candidates tracked from the prediction.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cari4d.core.types import Camera


@dataclass
class FlowConfig:
    enabled: bool = True
    max_points: int = 150
    min_distance_px: int = 4
    quality: float = 0.01  # of goodFeaturesToTrack's strongest corner
    erode_px: int = 2  # features this far inside the visible surface (its outline is not texture)
    # A small window: on a small object a large one takes in the outline, which does not move
    # with a turning object and drags the tracks towards no motion (a spinning cylinder 40 px
    # wide: 2.1 deg mean error per 6 deg step with 15 px and 3 levels, 0.9 with 9 px and 2).
    lk_window: int = 9
    lk_levels: int = 2
    fb_max_px: float = 1.0
    ransac_px: float = 2.0
    min_inliers: int = 12
    min_inlier_ratio: float = 0.5
    # The candidates tracked from the prediction (and the prediction) whose IoU is within this of
    # the best one's are compared by their texture's agreement with the image (`pick_by_texture`).
    iou_slack: float = 0.02
    # Then a pattern search over small turns about the object's axes (through its centre), one
    # move per step size, kept when the texture agrees better and the IoU stays within the slack.
    polish_steps_deg: tuple[float, ...] = (4.0, 2.0, 1.0)


def _gray(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    if rgb.ndim == 3 and rgb.shape[-1] >= 3:
        return cv2.cvtColor(np.ascontiguousarray(rgb[..., :3]), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(rgb.reshape(rgb.shape[:2]))


def surface_points(camera: Camera, pose: np.ndarray, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(N, 3) object-frame points seen at pixels ``uv`` (N, 2) of a render of depth ``depth`` (H, W)."""
    z = depth[np.clip(np.round(uv[:, 1]).astype(int), 0, depth.shape[0] - 1),
              np.clip(np.round(uv[:, 0]).astype(int), 0, depth.shape[1] - 1)]
    return (camera.lift(uv[:, 0], uv[:, 1], z) - pose[:3, 3]) @ pose[:3, :3]  # R^T (x - t), row-wise


def _seen_surface(camera: Camera, mesh, pose: np.ndarray, observed: np.ndarray | None,
                  person: np.ndarray | None, erode_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(mask (H, W) uint8 of pixels whose texture belongs to the object, depth (H, W) of the render)."""
    from cari4d.geometry.render import render_object_poses

    out = render_object_poses(camera, mesh.vertices, mesh.faces, pose[None], maps=("instance", "depth"))
    seen = out.instance[0] >= 0
    if observed is not None:
        seen &= np.asarray(observed, bool)
    if person is not None:
        seen &= ~np.asarray(person, bool)
    mask = seen.astype(np.uint8) * 255
    if erode_px > 0:
        mask = cv2.erode(mask, np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8))
    return mask, out.depth[0]


def _tracks(prev_gray: np.ndarray, gray: np.ndarray, mask: np.ndarray, cfg: FlowConfig):
    """(points in the previous frame (N, 2), the same tracked into the next (N, 2)) that pass the
    forward-backward check, or None."""
    corners = cv2.goodFeaturesToTrack(prev_gray, cfg.max_points, cfg.quality, cfg.min_distance_px, mask=mask)
    if corners is None or len(corners) < cfg.min_inliers:
        return None
    lk = dict(winSize=(cfg.lk_window, cfg.lk_window), maxLevel=cfg.lk_levels,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    p0 = corners.astype(np.float32)
    p1, ok1, _ = cv2.calcOpticalFlowPyrLK(prev_gray, gray, p0, None, **lk)
    back, ok2, _ = cv2.calcOpticalFlowPyrLK(gray, prev_gray, p1, None, **lk)
    good = (ok1[:, 0] == 1) & (ok2[:, 0] == 1) & (np.linalg.norm(back - p0, axis=-1)[:, 0] <= cfg.fb_max_px)
    if good.sum() < cfg.min_inliers:
        return None
    return p0[good, 0].astype(np.float64), p1[good, 0].astype(np.float64)


def flow_pose(camera: Camera, mesh, prev_pose: np.ndarray, prev_rgb: np.ndarray, rgb: np.ndarray,
              prev_mask: np.ndarray | None = None, prev_person: np.ndarray | None = None,
              cfg: FlowConfig | None = None) -> np.ndarray | None:
    """The object's pose (4, 4) in the frame of ``rgb`` predicted from its pose ``prev_pose`` in the
    frame of ``prev_rgb`` by its texture's motion, or None (see the module docstring)."""
    cfg = cfg or FlowConfig()
    prev_pose = np.asarray(prev_pose, np.float64)
    mask, depth = _seen_surface(camera, mesh, prev_pose, prev_mask, prev_person, cfg.erode_px)
    tracks = _tracks(_gray(prev_rgb), _gray(rgb), mask, cfg)
    if tracks is None:
        return None
    p0, p1 = tracks
    model = surface_points(camera, prev_pose, p0, depth)
    rvec0, _ = cv2.Rodrigues(prev_pose[:3, :3])
    K = camera.K
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            model, p1, K, None, rvec0.copy(), prev_pose[:3, 3].reshape(3, 1).copy(), useExtrinsicGuess=True,
            iterationsCount=100, reprojectionError=cfg.ransac_px, confidence=0.99, flags=cv2.SOLVEPNP_ITERATIVE)
    except cv2.error:
        return None
    if not ok or inliers is None or len(inliers) < max(cfg.min_inliers, cfg.min_inlier_ratio * len(p0)):
        return None
    idx = inliers[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(model[idx], p1[idx], K, None, rvec, tvec)
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(rvec)[0]
    pose[:3, 3] = tvec[:, 0]
    return pose if np.all(np.isfinite(pose)) and pose[2, 3] > 0 else None


def local_ncc(a: np.ndarray, b: np.ndarray, weight: np.ndarray, win: int, min_std: float) -> float:
    """Mean over the pixels of the windowed normalised cross-correlation of images ``a`` and ``b``
    (float64, same shape), counting only pixels where ``weight`` (0/1) is set; a window counts when
    at least 60 % of it is weighted and both images vary there by more than ``min_std``; -1 when
    fewer than 10 windows count. Per window, unlike one correlation over the whole object: the
    light shades each face of an object differently, which a render of its colours does not."""
    box = lambda x: cv2.boxFilter(x, -1, (win, win), normalize=False, borderType=cv2.BORDER_CONSTANT)  # noqa: E731
    n = box(weight)
    ok = n >= 0.6 * win * win
    n = np.maximum(n, 1.0)
    ma, mb = box(a * weight) / n, box(b * weight) / n
    va = box(a * a * weight) / n - ma * ma
    vb = box(b * b * weight) / n - mb * mb
    ok &= (va > min_std ** 2) & (vb > min_std ** 2)
    if ok.sum() < 10:
        return -1.0
    cov = box(a * b * weight) / n - ma * mb
    return float((cov[ok] / np.sqrt(va[ok] * vb[ok])).mean())


def texture_agreement(camera: Camera, mesh, poses: np.ndarray, rgb: np.ndarray, mask: np.ndarray,
                      person: np.ndarray | None = None, side: int = 96, win: int = 11,
                      min_std: float = 2.0) -> np.ndarray:
    """(K,) how well the brightness of the mesh rendered with its colours at each pose agrees with
    the image's (`local_ncc` in ``win`` px windows), over the pixels the render and the observed mask
    share (and the person does not cover), in a crop of the mask's box at most ``side`` px; -1 where
    too little textured surface is shared. Brightness, not colour: it tells apart the rotations of a
    symmetric object whose silhouette, depth and mean colour are all alike."""
    from cari4d.geometry.render import render_object_poses

    poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    ys, xs = np.nonzero(mask)
    if len(ys) < 20 or getattr(mesh, "vertex_colors", None) is None:
        return np.full(len(poses), -1.0)
    x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
    k = min(1.0, side / max(x1 - x0, y1 - y0))
    size = (max(1, round((y1 - y0) * k)), max(1, round((x1 - x0) * k)))
    crop = camera.crop((float(x0), float(y0), float(x1), float(y1)), size)
    out = render_object_poses(crop, mesh.vertices, mesh.faces, poses, vertex_colors=mesh.vertex_colors,
                              maps=("instance", "rgb"))
    resize = lambda a, interp: cv2.resize(a, size[::-1], interpolation=interp)  # noqa: E731
    observed = resize(_gray(rgb[y0:y1, x0:x1]).astype(np.float32), cv2.INTER_AREA).astype(np.float64)
    free = resize(np.asarray(mask[y0:y1, x0:x1], np.uint8), cv2.INTER_NEAREST) > 0
    if person is not None:
        free &= resize(np.asarray(person[y0:y1, x0:x1], np.uint8), cv2.INTER_NEAREST) == 0
    scores = np.full(len(poses), -1.0)
    for i in range(len(poses)):
        both = free & (out.instance[i] >= 0)
        if both.sum() >= 20:
            scores[i] = local_ncc(_gray(out.rgb[i]).astype(np.float64), observed, both.astype(np.float64), win, min_std)
    return scores


def _turns(pose: np.ndarray, centre: np.ndarray, step_deg: float) -> np.ndarray:
    """(6, 4, 4): ``pose`` turned by +-``step_deg`` about each object axis through ``centre``."""
    from cari4d.geometry.rotations import turn_about
    from cari4d.perception.object_pose import rotvec_to_matrix

    steps = np.radians(step_deg) * np.concatenate([np.eye(3), -np.eye(3)])[[0, 3, 1, 4, 2, 5]]
    return pose[None] @ turn_about(np.stack([rotvec_to_matrix(rv) for rv in steps]), centre)


def polish_by_texture(pose: np.ndarray, agreement: float, iou_of, agree_of, min_iou: float,
                      centre: np.ndarray, steps_deg=(4.0, 2.0, 1.0), min_gain: float = 0.005) -> np.ndarray:
    """``pose`` turned, one step of each size, to where the rendered texture agrees better with the
    image (``agree_of(poses) -> (K,)``, by more than ``min_gain``) while the silhouette still
    explains the mask (``iou_of(poses) -> (K,)`` >= ``min_iou``); ``agreement``: the start's own.
    Bounded (at most the sum of the steps per frame): a mesh whose colours are only roughly right
    (one built from a single frame) must not be turned far by them."""
    best, best_agree = np.asarray(pose, np.float64), agreement
    for step in steps_deg:  # one move per step size: the polish turns the pose by at most their sum
        cand = _turns(best, centre, step)
        ok = iou_of(cand) >= min_iou
        if not ok.any():
            continue
        agree = np.full(len(cand), -np.inf)
        agree[ok] = agree_of(cand[ok])
        k = int(np.argmax(agree))
        if agree[k] > best_agree + min_gain:
            best, best_agree = cand[k], float(agree[k])
    return best


def pick_by_texture(camera: Camera, mesh, obs, hyps, iou: np.ndarray, ok: np.ndarray, cfg: FlowConfig, iou_of,
                    centre: np.ndarray):
    """(candidates, index): of the passing candidates ``ok`` whose IoU is within ``cfg.iou_slack``
    of the best, the one whose texture agrees best with the observation ``obs``, polished by
    `polish_by_texture` (the polished pose is put first, mode "polished"; ``iou_of(poses)`` scores
    its steps, turning about the object point ``centre``). ``hyps.poses[0]`` is the predicted start. Without texture to compare, the start
    itself while it explains the mask as well (what the mask and the depth cannot see, it keeps),
    else the refined candidate nearest it."""
    from cari4d.perception.object_pose import PoseHypotheses

    min_iou = iou[ok].max() - cfg.iou_slack
    idx = np.nonzero(ok & (iou >= min_iou))[0]

    def agree_of(poses):
        return texture_agreement(camera, mesh, poses, obs.rgb, obs.mask, obs.human_mask)

    agree = agree_of(hyps.poses[idx])
    if agree.max() <= -1.0:  # no texture to compare: the start, else the candidate nearest it
        if idx[0] == 0:
            return hyps, 0
        from cari4d.geometry.rotations import geodesic_angle

        angle = geodesic_angle(hyps.poses[idx, :3, :3], hyps.poses[:1, :3, :3])
        return hyps, int(idx[np.argmin(angle)])
    j = int(idx[np.argmax(agree)])
    if not cfg.polish_steps_deg:
        return hyps, j
    best = polish_by_texture(hyps.poses[j], float(agree.max()), iou_of, agree_of, min_iou, centre, cfg.polish_steps_deg)
    return PoseHypotheses.concat([PoseHypotheses(best[None], [np.inf], ["polished"]), hyps]), 0

