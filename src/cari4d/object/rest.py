"""The rest hold of the object track (docs/object_track.md): when a resting object's image is
unchanged, and which frames then share one pose."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cari4d.perception.object_pose import PoseObservation


def at_rest(sel, t: int, prev: int) -> int | None:
    """The anchor frame whose pose frame t may keep because the object has not moved since, or
    None (the hold is off, the object moved, or too little of it is seen: frame t becomes the new
    anchor). ``sel``: the object track's selector, whose ``rest_anchor`` (frame, observation) this
    keeps up to date."""
    cfg = sel.cfg
    if cfg.rest_mask_iou <= 0:
        return None
    anchor = sel.rest_anchor
    if anchor is None or anchor[0] > prev:
        anchor = (prev, sel._frame(prev)[0])  # a rest starts at the last decided frame
    obs = sel._frame(t)[0]
    if anchor[0] == prev and _turned(sel, prev):  # an object turning a few deg per frame can pass
        sel.rest_anchor = (t, obs)  # one frame's image test (synth-bench 14 mid-turn)
        return None
    before, now, coloured, tol = anchor[1], obs, None, 0
    if sel.motion is not None:  # compare with the anchor's image as this frame's camera sees it
        if sel.rest_source is None or sel.rest_source[0] != anchor[0]:  # once per anchor
            sel.rest_source = (anchor[0], warp_source(anchor[1], cfg.rest_motion_blur_px))
        if sel.rest_source[1] is not None:
            before, coloured = seen_from(*sel.rest_source[1], sel.motion.between(anchor[0], t))
        now, tol = replace(obs, rgb=blurred(obs.rgb, cfg.rest_motion_blur_px)), cfg.rest_motion_tolerance_px
    if not object_unmoved(before, now, cfg, coloured, tol):
        sel.rest_anchor = (t, obs)
        return None
    sel.rest_anchor = anchor
    return anchor[0]


def _turned(sel, t: int) -> bool:
    """True when frame t's pose turned by more than ``rest_start_deg`` since frame t - 1's."""
    if t < 1 or not sel.done[t - 1]:
        return False
    from cari4d.geometry.rotations import geodesic_angle

    before = sel.still(sel.poses[t - 1], t - 1, t)
    return bool(np.degrees(geodesic_angle(sel.poses[t][:3, :3], before[:3, :3])) > sel.cfg.rest_start_deg)


def object_unmoved(before: PoseObservation, now: PoseObservation, cfg, coloured=None, tolerance_px: int = 0) -> bool:
    """True when the object's image in ``now`` is that of ``before``: where no person covers it
    in either frame, its masks overlap with IoU >= ``rest_mask_iou`` and its colour inside both
    (and inside ``coloured``, (H, W) bool, when given) differs by at most ``rest_rgb_diff`` levels
    on average (``cfg``: a `SelectionConfig`). With ``tolerance_px`` a pixel of either mask counts
    as shared when the other mask is within that distance (`tolerant_iou`)."""
    free = np.ones(now.mask.shape, bool)
    for o in (before, now):
        if o.human_mask is not None:
            free &= ~o.human_mask
    a, b = before.mask & free, now.mask & free
    both = a & b
    if both.sum() < cfg.rest_min_pixels:
        return False
    iou = both.sum() / max((a | b).sum(), 1) if tolerance_px <= 0 else tolerant_iou(a, b, tolerance_px)
    if iou < cfg.rest_mask_iou:
        return False
    if coloured is not None:
        both = both & coloured
        if not both.any():
            return False
    diff = np.abs(now.rgb[both].astype(np.float32) - before.rgb[both].astype(np.float32)).mean()
    return bool(diff <= cfg.rest_rgb_diff)


def tolerant_iou(a: np.ndarray, b: np.ndarray, px: int) -> float:
    """The share of the two masks' pixels that lie within ``px`` of the other mask: 1 for equal
    masks, like IoU for shifts much larger than ``px``. Under a moving camera an object's image
    moves by fractions of a pixel that a binary mask cannot show: a stool's 7 px legs seen 0.8 px
    further right lost 10 % of their IoU (synth-bench 04)."""
    import cv2

    k = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    near_a, near_b = (cv2.dilate(m.astype(np.uint8), k) > 0 for m in (a, b))
    return float(((a & near_b).sum() + (b & near_a).sum()) / max(a.sum() + b.sum(), 1))


def warp_source(obs: PoseObservation, blur: float) -> tuple[PoseObservation, np.ndarray] | None:
    """What `seen_from` carries of ``obs``, the same for every frame a rest's anchor is compared
    with: ``obs`` with its image blurred by ``blur`` px, and the (H, W) depth of its object pixels
    (`_inner_depth`); None without object depth."""
    z_map = _inner_depth(obs.mask, obs.depth)
    return None if z_map is None else (replace(obs, rgb=blurred(obs.rgb, blur)), z_map)


def seen_from(obs: PoseObservation, z_map: np.ndarray,
              motion: np.ndarray) -> tuple[PoseObservation, np.ndarray | None]:
    """``obs`` (a `warp_source`: its image and object depth ``z_map``) as a camera moved by
    ``motion`` (4, 4: this frame's camera frame -> the other's) would see it, were the scene
    still, and (H, W) bool where that image has the object's colour. Each object pixel is carried
    by its depth to where it lands (the mask closed over the splat's gaps); each pixel of the new
    mask then takes its colour from where it came from, sampled bilinearly (a nearest-pixel splat of
    a fine texture differed by 8 colour levels after 15 frames of a dolly, synth-bench 15, and ended
    the rest). The rest test under a moving camera compares this with the later frame."""
    import cv2
    from scipy.ndimage import distance_transform_edt

    cam = obs.camera
    H, W = obs.mask.shape
    v, u = np.nonzero(obs.mask)
    Y = cam.lift(u, v, z_map[v, u]) @ motion[:3, :3].T + motion[:3, 3]
    Y = Y[Y[:, 2] > 1e-6]
    u2, v2 = np.round(cam.project(Y)).astype(int).T
    inside = (u2 >= 0) & (u2 < W) & (v2 >= 0) & (v2 < H)
    if not inside.any():
        return PoseObservation(cam, np.zeros_like(obs.rgb), np.zeros((H, W), bool), None, None), None
    z_new = np.zeros((H, W))
    z_new[v2[inside], u2[inside]] = Y[inside, 2]
    landed = z_new > 0
    mask = cv2.morphologyEx(landed.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > 0
    iv, iu = distance_transform_edt(~landed, return_distances=False, return_indices=True)
    mv, mu = np.nonzero(mask)
    back = (cam.lift(mu, mv, z_new[iv[mv, mu], iu[mv, mu]]) - motion[:3, 3]) @ motion[:3, :3]  # R^T (y - t)
    ua, va = cam.project(back).astype(np.float32).T
    rgb = np.zeros_like(obs.rgb)
    sampled = cv2.remap(obs.rgb, ua[None], va[None], cv2.INTER_LINEAR)
    rgb[mv, mu] = sampled.reshape(rgb[mv, mu].shape)
    ri, ci = np.clip(np.round(va).astype(int), 0, H - 1), np.clip(np.round(ua).astype(int), 0, W - 1)
    coloured = np.zeros((H, W), bool)
    coloured[mv, mu] = obs.mask[ri, ci]  # sampled from the object, not beside it
    human = None
    if obs.human_mask is not None:  # moved as the object's image moved
        shift = np.float32([[1, 0, np.mean(u2[inside]) - np.mean(u)], [0, 1, np.mean(v2[inside]) - np.mean(v)]])
        human = cv2.warpAffine(obs.human_mask.astype(np.uint8), shift, (W, H), flags=cv2.INTER_NEAREST) > 0
    return PoseObservation(cam, rgb, mask, None, human), coloured


def blurred(rgb: np.ndarray, sigma: float) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(rgb, (0, 0), sigma).reshape(rgb.shape) if sigma > 0 else rgb


def _inner_depth(mask: np.ndarray, depth: np.ndarray, band_px: int = 3) -> np.ndarray | None:
    """(H, W) depth of the object's pixels: each pixel within ``band_px`` of the outline, or
    without depth, takes the depth of the nearest inner pixel that has one. Along the outline a
    depth estimate mixes in the background's depth (and a mask a pixel or two wide of the object
    sees the background itself): carried by those depths the outline slid against the object
    (synth-flip 00: the warped mask's centre 2 px off, the rest test failed at 30 frames). None
    without any depth on the object."""
    import cv2
    from scipy.ndimage import distance_transform_edt

    k = 2 * band_px + 1
    inner = cv2.erode(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    inner &= depth > 0
    if not inner.any():
        inner = mask & (depth > 0)
        if not inner.any():
            return None
    iv, iu = distance_transform_edt(~inner, return_distances=False, return_indices=True)
    return depth[iv, iu]


def rest_ties(source) -> np.ndarray:
    """(T,) for each frame the frame whose pose it keeps: the anchor (the frame before a run of
    ``"rest"`` sources) for the frames of that run, the frame itself elsewhere."""
    src = np.asarray(source, dtype=object)
    tie = np.arange(len(src))
    for t in range(1, len(src)):
        if src[t] == "rest":
            tie[t] = tie[t - 1]
    return tie


def mark_flipped(source: np.ndarray, flipped: np.ndarray) -> None:
    """Label the ``flipped`` frames ``"flip"`` in ``source`` (in place), except those of a rest run:
    a half turn moves a rest run with its anchor (one run of frames is turned as one), so they
    still keep the anchor's pose and `rest_ties` must still tie them to it."""
    source[np.asarray(flipped, bool) & (np.asarray(source, dtype=object) != "rest")] = "flip"


def rest_run_length(source, t: int) -> int:
    """The number of consecutive frames up to ``t`` that hold their anchor's pose (``"rest"``)."""
    n = 0
    while t - n >= 0 and source[t - n] == "rest":
        n += 1
    return n
