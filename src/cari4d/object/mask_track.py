"""The object's visible mask in every frame, propagated from its mask in one frame.

Frames are read in order, forward from the start frame to the end, then backward from it to 0; a
pass keeps only the previous frame. Per frame:

1. **Motion.** The last motion (a similarity) predicts the object's place. Its visible part, turned
   by that prediction, is template-matched in colour around it (downscaled to ``match_pixels``,
   within ``max_motion_px``, then at ``match_refine`` x that scale), which corrects the shift. From
   there Lucas-Kanade tracks corners of the previous mask that lie the window's reach
   (``lk_window / 2 * 2^lk_levels``) inside it and away from the person (forward-backward error <
   ``fb_max_error_px``), and RANSAC fits a similarity (``estimateAffinePartial2D``). Under
   ``min_features`` tracks, or an implausible fit, the match's shift stands. Without the match the
   flow followed a 6 px check pattern into the wrong period, or a hand's edge sliding over the object.
2. **Warp.** The object's *shape* (its visible mask plus the part the person covers, carried along,
   so that the mask grows back where a hand leaves) is warped; minus the person it is the expected
   mask E.
3. **Refine.** GrabCut in a box around the warp: E probable object, its part seen last frame, eroded,
   definite (unless the track is unsure); probable background a ring of ``ring_frac * sqrt(area)``
   px around the warp, the pixels the person has just left and, where the object comes into view, a
   band along the image edge; all else definite background, the person too (its outer
   ``person_edge_px`` only probable: person masks are a few pixels off). The colour mixtures go on
   from the last frame's. Components touching E are kept (never joined across the person), holes
   filled (a mug's handle too).
4. **Drift guard.** The refinement R is kept if ``|R & U| / |R | E| >= min_agreement`` and its area
   is within ``max_area_change`` of E's (below) and U's (above), U = E plus the pixels just freed;
   else the warp is kept and the confidence falls by ``fallback_confidence``. A colour model fixed at
   the start frame (RGB histograms of the object and the rest, as a per-bin likelihood ratio) scores
   every mask against the start mask's score.
5. **Lost.** A mask under ``lost_fraction`` of the reference area (a running mean over frames where
   all of the object is in view) or scoring under ``min_colour_ratio`` is *lost*: empty, confidence 0,
   the last shape and position kept. Lost frames look for a blob of the object's colours
   (back-projection) near the last position and the person; one of ``reacquire_fraction`` of the
   reference area that matches is refined as above and tracked on.

Defaults were chosen on the synthetic videos of tests/object/test_mask_track.py (a 50x30 checked
object moving 3-8 px and turning 2-3 deg a frame over a textured background, a hand covering half or
all of it, or the object leaving the image): IoU with the visible truth >= 0.975 in every frame
where >= 30 % of the object is in view. GrabCut dominates the time; boxes over ``max_grabcut_pixels``
are refined downscaled: 8-27 ms a 640x480 frame (objects of 50x30 to 200x120 px, 2 busy cores).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from cari4d.core.errors import InputError

Box = tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive), in pixels


@dataclass
class MaskTrackConfig:
    max_corners: int = 150  # corners tracked in the previous mask
    feature_quality: float = 0.01  # of the strongest corner's response
    feature_min_distance: int = 3  # px between corners
    min_features: int = 6  # fewer tracks (or RANSAC inliers): the template match's shift alone
    lk_window: int = 11  # the flow starts at the match: one pyramid level is enough and keeps its
    lk_levels: int = 1  # reach (lk_window / 2 * 2^levels), which must stay off the person, short
    fb_max_error_px: float = 1.0  # forward-backward error a track may have
    ransac_px: float = 2.0  # RANSAC's inlier distance
    max_scale_step: float = 1.08  # a fit scaling more than this in one frame is rejected ...
    max_turn_deg: float = 20.0  # ... and one turning more
    max_motion_px: int = 40  # the match searches this far from the last motion's prediction
    match_pixels: int = 1500  # the coarse match runs downscaled to about this template size ...
    match_max_scale: float = 0.5  # ... at this scale at most
    match_refine: float = 2.0  # the fine match's scale, x the coarse one's
    match_good: float = 0.8  # a fine correlation this good at the prediction skips the search
    match_margin: float = 0.05  # correlation the search must gain over the prediction
    ring_frac: float = 0.15  # probable-background ring, x sqrt(reference area) ...
    ring_min_px: int = 5  # ... and at least this wide
    freed_frac: float = 0.5  # pixels the person (or the image edge) left this close may be object
    bg_margin_px: int = 8  # definite background beyond the ring: GrabCut's background sample
    person_edge_px: int = 4  # the person's edge this wide is probable background, its inside definite
    core_frac: float = 0.12  # erosion of the definite-object core, x sqrt(reference area)
    definite_confidence: float = 0.6  # the core is definite after a frame this confident
    grabcut_iters: int = 2  # 1 or 3 score the same on the tests (+-0.002 IoU); ~3 ms each at 10^4 px
    max_grabcut_pixels: int = 10000  # larger boxes are refined downscaled to this many pixels
    max_area_change: float = 1.5  # refinement vs warp, per frame
    min_agreement: float = 0.6  # |R & U| / |R | E| (module docstring)
    fallback_confidence: float = 0.5  # confidence factor of a frame that keeps the warp
    colour_bins: int = 8  # per RGB channel, a power of two
    min_colour_ratio: float = 0.5  # of the start mask's colour score
    area_smoothing: float = 0.1  # the reference area's running mean
    lost_fraction: float = 0.1  # of the reference area
    reacquire_fraction: float = 0.3  # of the reference area
    reacquire_confidence: float = 0.5  # of a re-acquired frame, x its colour score
    search_margin: float = 1.0  # lost: search the last box grown by this x its size, and the person's


@dataclass
class MaskTrack:
    masks: np.ndarray  # (T, H, ceil(W / 8)) uint8, np.packbits along the last axis
    shape: tuple[int, int]  # (H, W)
    area: np.ndarray  # (T,) int64 pixels of each mask
    confidence: np.ndarray  # (T,) in [0, 1]: agreement with the warp x colour score; 1 at the start, 0 lost
    lost: np.ndarray  # (T,) bool: no object found, empty mask

    def mask(self, t: int) -> np.ndarray:  # (H, W) bool
        return np.unpackbits(self.masks[t], axis=-1, count=self.shape[1]).astype(bool)


# A distance transform takes linear time whatever the radius; morphology with a disk takes r^2.
def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    return mask if r <= 0 else cv2.distanceTransform((~mask).view(np.uint8), cv2.DIST_L2, 5) <= r


def _erode(mask: np.ndarray, r: int) -> np.ndarray:
    return mask if r <= 0 else cv2.distanceTransform(np.ascontiguousarray(mask).view(np.uint8), cv2.DIST_L2, 5) > r


def _bbox(mask: np.ndarray) -> Box | None:
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return None if not len(rows) else (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)


def _grow(box: Box, pad: int, shape: tuple[int, int]) -> Box | None:
    """``box`` grown by ``pad`` and clipped to an image of ``shape``; None if nothing is left."""
    x0, y0 = max(box[0] - pad, 0), max(box[1] - pad, 0)
    x1, y1 = min(box[2] + pad, shape[1]), min(box[3] + pad, shape[0])
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def _union(a: Box | None, b: Box | None) -> Box | None:
    return (a or b) if not (a and b) else (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))


def _crop(a: np.ndarray, box: Box) -> np.ndarray:
    return a[box[1]:box[3], box[0]:box[2]]


def _place(crop: np.ndarray, box: Box, shape: tuple[int, int]) -> np.ndarray:  # crop back into a frame
    return np.pad(crop, ((box[1], shape[0] - box[3]), (box[0], shape[1] - box[2])))


def _moved_box(box: Box, M: np.ndarray) -> Box:
    p = np.array([[box[0], box[1]], [box[2], box[1]], [box[0], box[3]], [box[2], box[3]]], float) @ M[:, :2].T + M[:, 2]
    (x0, y0), (x1, y1) = np.floor(p.min(0)).astype(int), np.ceil(p.max(0)).astype(int)
    return int(x0), int(y0), int(x1), int(y1)


def _warp_into(mask: np.ndarray, M: np.ndarray, box: Box) -> np.ndarray:
    """The crop ``box`` of full-frame ``mask`` warped by the frame-to-frame affine ``M``."""
    A = M - [[0, 0, box[0]], [0, 0, box[1]]]
    return cv2.warpAffine(mask.view(np.uint8) * np.uint8(255), A, (box[2] - box[0], box[3] - box[1])) > 127


def _padded_crop(image: np.ndarray, box: Box, fill: int | None = None) -> np.ndarray | None:
    """``image`` in ``box``, which may reach out of it (edge pixels replicated there, or ``fill``)."""
    inner = _grow(box, 0, image.shape[:2])
    if inner is None:
        return None
    border = (cv2.BORDER_REPLICATE,) if fill is None else (cv2.BORDER_CONSTANT, fill)
    return cv2.copyMakeBorder(_crop(image, inner), inner[1] - box[1], box[3] - inner[3], inner[0] - box[0],
                              box[2] - inner[2], *border)


def _edge_band(box: Box, width: int, size: tuple[int, int]) -> np.ndarray:
    """Pixels of crop ``box`` within ``width`` of the image's edge."""
    x, y = np.arange(box[0], box[2])[None], np.arange(box[1], box[3])[:, None]
    return (x < width) | (y < width) | (x >= size[1] - width) | (y >= size[0] - width)


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` with its holes (background not connected to the crop's border) set."""
    canvas = np.pad(mask.view(np.uint8), 1)
    cv2.floodFill(canvas, None, (0, 0), 1)
    return mask | (canvas[1:-1, 1:-1] == 0)


class _ColourModel:
    """Per-bin likelihood ratio p(object) / (p(object) + p(rest)) of RGB histograms of one frame."""

    def __init__(self, frame: np.ndarray, mask: np.ndarray, bins: int):
        self.shift, self.bins = 8 - int(round(np.log2(bins))), bins
        idx = self._index(frame)
        obj = np.bincount(idx[mask], minlength=bins ** 3) / max(np.count_nonzero(mask), 1)
        rest = np.bincount(idx[~mask], minlength=bins ** 3) / max(np.count_nonzero(~mask), 1)
        prior = 1e-4  # a colour seen in neither scores 0.5: no evidence either way
        self.lut = ((obj + prior) / (obj + rest + 2 * prior)).astype(np.float32)
        self.reference = max(float(self.lut[idx[mask]].mean()), 1e-3)

    def _index(self, image: np.ndarray) -> np.ndarray:
        q = (image >> self.shift).astype(np.int32)
        return (q[..., 0] * self.bins + q[..., 1]) * self.bins + q[..., 2]

    def ratio(self, image: np.ndarray) -> np.ndarray:
        return self.lut[self._index(image)]

    def relative(self, image: np.ndarray, mask: np.ndarray) -> float:
        """Mean ratio over the mask (0 if empty), relative to the start mask's."""
        return float(self.ratio(image[mask]).mean()) / self.reference if mask.any() else 0.0


def _turned_template(prev_frame: np.ndarray, visible: np.ndarray, guess: np.ndarray):
    """(template, weight, anchor, point): the visible object turned by ``guess`` about frame pixel
    ``point``, at ``anchor`` (x, y) of the template; None if nothing is left."""
    box = _bbox(visible)
    side = int(np.ceil(np.hypot(box[2] - box[0], box[3] - box[1]))) | 1  # holds the object turned any way
    corner = np.round((np.array(box[:2]) + box[2:]) / 2 - side / 2).astype(int)
    square = (corner[0], corner[1], corner[0] + side, corner[1] + side)
    c = (side - 1) / 2  # the turn's fixed point: the square's middle pixel
    turn = np.hstack([guess[:, :2], (c - guess[:, :2] @ [c, c])[:, None]])
    weight = cv2.warpAffine(_padded_crop(visible.view(np.uint8), square, 0) * np.float32(1), turn, (side, side),
                            flags=cv2.INTER_NEAREST)
    inner = _bbox(weight > 0)
    if inner is None:
        return None
    template = cv2.warpAffine(_padded_crop(prev_frame, square), turn, (side, side))
    return _crop(template, inner), _crop(weight, inner), c - np.array(inner[:2]), corner + c


def _match(template: np.ndarray, weight: np.ndarray, anchor: np.ndarray, frame: np.ndarray, to: np.ndarray,
           pad: int, f: float) -> tuple[np.ndarray, float, float]:
    """(where, score, score at ``to``): where in ``frame`` the template's ``anchor`` correlates best
    within ``pad`` px of ``to``, matched at scale ``f``."""
    h, w = template.shape[:2]
    size = max(int(round(w * f)), 3), max(int(round(h * f)), 3)
    fx, fy = size[0] / w, size[1] / h
    # only downscaled pixels wholly on the object: the others mix in background, which stays behind
    mask = (cv2.resize(weight, size, interpolation=cv2.INTER_AREA) > 0.99).view(np.uint8)
    x0, y0 = int(round(to[0] - anchor[0])) - pad, int(round(to[1] - anchor[1])) - pad
    region = _padded_crop(frame, (x0, y0, x0 + w + 2 * pad, y0 + h + 2 * pad))
    if region is None or not mask.any():
        return to, -1.0, -1.0
    region = cv2.resize(region, (int(round(region.shape[1] * fx)), int(round(region.shape[0] * fy))),
                        interpolation=cv2.INTER_AREA)
    small = cv2.resize(template, size, interpolation=cv2.INTER_AREA)
    score = np.nan_to_num(cv2.matchTemplate(region, small, cv2.TM_CCOEFF_NORMED, mask=mask), nan=-1.0)
    y, x = np.unravel_index(np.argmax(score), score.shape)
    py, px = min(int(round(pad * fy)), score.shape[0] - 1), min(int(round(pad * fx)), score.shape[1] - 1)
    return np.array([x / fx + x0, y / fy + y0]) + anchor, float(score[y, x]), float(score[py, px])


def _match_motion(prev_frame: np.ndarray, frame: np.ndarray, visible: np.ndarray, guess: np.ndarray,
                  cfg: MaskTrackConfig) -> np.ndarray:
    """``guess`` with its shift corrected by template matching (module docstring, step 1). Turned: a
    150 px checked box turned by 3 deg correlates 0.26 with itself unturned (0.98 turned); in colour:
    grey levels lose the outline of an object as grey as its background."""
    turned = _turned_template(prev_frame, visible, guess) if visible.any() else None
    if turned is None:
        return guess
    template, weight, anchor, point = turned
    to = guess[:, :2] @ point + guess[:, 2]
    f = min(cfg.match_max_scale, np.sqrt(cfg.match_pixels / np.count_nonzero(visible)))
    near, fine = int(np.ceil(1.5 / f)), min(1.0, cfg.match_refine * f)
    at, stay, _ = _match(template, weight, anchor, frame, to, near, fine)
    if stay < cfg.match_good:  # the prediction is off: search, then compare both at the fine scale
        coarse, _, _ = _match(template, weight, anchor, frame, to, cfg.max_motion_px, f)
        found, score, _ = _match(template, weight, anchor, frame, coarse, near, fine)
        at = found if score >= stay + cfg.match_margin else at
    out = guess.copy()
    out[:, 2] += at - to
    return out


def _flow_motion(prev_gray: np.ndarray, gray: np.ndarray, features: np.ndarray, near: np.ndarray,
                 box: Box, guess: np.ndarray, cfg: MaskTrackConfig) -> np.ndarray | None:
    """Similarity from the previous frame to this one (2x3, frame pixels), None if unreliable: corners
    where crop ``box`` of ``features`` is set, tracked from ``guess``, none starting or ending ``near``."""
    a, b = _crop(prev_gray, box), _crop(gray, box)
    pts = cv2.goodFeaturesToTrack(a, cfg.max_corners, cfg.feature_quality, cfg.feature_min_distance,
                                  mask=features.view(np.uint8))
    if pts is None or len(pts) < cfg.min_features:
        return None
    o = np.array(box[:2], np.float32)
    predicted = ((pts + o) @ guess[:, :2].T + guess[:, 2] - o).astype(np.float32)
    lk = dict(winSize=(cfg.lk_window, cfg.lk_window), maxLevel=cfg.lk_levels, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    nxt, ok, _ = cv2.calcOpticalFlowPyrLK(a, b, pts, predicted.copy(), **lk)
    back, ok_back, _ = cv2.calcOpticalFlowPyrLK(b, a, nxt, pts + (nxt - predicted), **lk)  # the guess undone
    good = (ok[:, 0] == 1) & (ok_back[:, 0] == 1) & (np.linalg.norm(back - pts, axis=2)[:, 0] < cfg.fb_max_error_px)
    for p in (pts, nxt):
        x, y = np.rint(p[:, 0]).astype(int).T
        inside = (x >= 0) & (y >= 0) & (x < near.shape[1]) & (y < near.shape[0])
        good &= inside
        good[inside] &= ~near[y[inside], x[inside]]
    if np.count_nonzero(good) < cfg.min_features:
        return None
    M, inliers = cv2.estimateAffinePartial2D(pts[good], nxt[good], method=cv2.RANSAC,
                                             ransacReprojThreshold=cfg.ransac_px)
    if M is None or np.count_nonzero(inliers) < cfg.min_features:
        return None
    scale, angle = np.hypot(M[0, 0], M[1, 0]), np.degrees(np.arctan2(M[1, 0], M[0, 0]))
    if not 1 / cfg.max_scale_step <= scale <= cfg.max_scale_step or abs(angle) > cfg.max_turn_deg:
        return None  # a fit on a few corners wandering off; no object does this in a frame
    M[:, 2] += o - M[:, :2] @ o  # crop -> frame coordinates
    return M


def _grabcut(image: np.ndarray, expected: np.ndarray, unsure: np.ndarray, sure: np.ndarray | None,
             person: np.ndarray, models: tuple[np.ndarray, np.ndarray], cfg: MaskTrackConfig) -> np.ndarray:
    """GrabCut of one crop (labels: module docstring, step 3); ``expected`` where it cannot run.
    ``models`` (colour mixtures) go on from the last frame's, in place, which saves the k-means (a
    third of the time), afresh once a component is empty (GrabCut never revives one)."""
    window = _grow(_bbox(unsure | expected), cfg.bg_margin_px, expected.shape)
    image, person = _crop(image, window), _crop(person, window)
    labels = np.full(person.shape, cv2.GC_BGD, np.uint8)
    labels[_crop(unsure, window)] = cv2.GC_PR_BGD
    labels[_crop(expected, window)] = cv2.GC_PR_FGD
    if sure is not None:
        labels[_crop(sure, window)] = cv2.GC_FGD
    labels[person] = cv2.GC_PR_BGD  # its edge: object colours there, definite, would be learnt as background
    labels[_erode(person, cfg.person_edge_px)] = cv2.GC_BGD
    n_fg = np.count_nonzero((labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD))
    if n_fg < 20 or labels.size - n_fg < 20:  # GrabCut's colour mixtures need samples of both
        return expected
    (h, w), scale = labels.shape, min(1.0, np.sqrt(cfg.max_grabcut_pixels / labels.size))
    if scale < 1.0:
        small = (max(int(w * scale), 8), max(int(h * scale), 8))
        image = cv2.resize(image, small, interpolation=cv2.INTER_AREA)
        labels = cv2.resize(labels, small, interpolation=cv2.INTER_NEAREST)
    fresh = min(models[0][0, :5].min(), models[1][0, :5].min()) <= 0  # the first 5 values: the weights
    try:
        cv2.grabCut(np.ascontiguousarray(image), labels, None, *models, cfg.grabcut_iters,
                    cv2.GC_INIT_WITH_MASK if fresh else cv2.GC_EVAL)
    except cv2.error:  # a degenerate colour sample (one flat colour): keep the warp
        models[0][:], models[1][:] = 0.0, 0.0
        return expected
    fg = ((labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)).view(np.uint8)
    if scale < 1.0:
        fg = cv2.resize(fg * np.uint8(255), (w, h)) > 127
    out = np.zeros_like(expected)
    out[window[1]:window[3], window[0]:window[2]] = fg.view(bool)
    return out


def _clean(fg: np.ndarray, seed: np.ndarray, person: np.ndarray) -> np.ndarray:
    """The components of ``fg`` without the person that touch ``seed``, holes filled."""
    fg = fg & ~person  # nothing joins the object across the person
    n, labels = cv2.connectedComponents(fg.view(np.uint8), connectivity=8)
    keep = np.isin(np.arange(n), labels[fg & seed]) & (np.arange(n) > 0)
    return _fill_holes(keep[labels]) & ~person


def _agreement(refined: np.ndarray, expected: np.ndarray, upper: np.ndarray, cfg: MaskTrackConfig) -> float:
    """|R & U| / |R | E|, or 0 when the area changed more than ``max_area_change``."""
    r, e, u = np.count_nonzero(refined), np.count_nonzero(expected), np.count_nonzero(upper)
    if r * cfg.max_area_change < e or r > cfg.max_area_change * u:
        return 0.0
    return np.count_nonzero(refined & upper) / max(np.count_nonzero(refined | expected), 1)


class _Tracker:
    """One pass (forward or backward) from the start frame."""

    def __init__(self, frame: np.ndarray, mask: np.ndarray, person: np.ndarray, colour: _ColourModel,
                 cfg: MaskTrackConfig):
        self.cfg, self.colour, self.size = cfg, colour, mask.shape
        self.prev_frame, self.prev_gray, self.prev_person = frame, cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY), person
        self.visible, self.shape = mask & ~person, mask.copy()  # shape: also the part under the person
        self.confidence, self.lost = 1.0, False
        self.ref_area, self.last_box = float(np.count_nonzero(mask)), _bbox(mask)
        self.velocity = np.eye(2, 3)  # the last motion
        self.models = np.zeros((1, 65)), np.zeros((1, 65))  # GrabCut's colour mixtures

    def step(self, frame: np.ndarray, person: np.ndarray) -> tuple[np.ndarray, float]:
        gray = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
        found = self._reacquire(frame, person) if self.lost else self._follow(frame, gray, person)
        if not found:
            self.lost, self.confidence, self.visible = True, 0.0, np.zeros(self.size, bool)
        self.prev_frame, self.prev_gray, self.prev_person = frame, gray, person
        return self.visible, self.confidence

    def _radii(self) -> tuple[int, int]:  # (ring, core)
        side, cfg = np.sqrt(self.ref_area), self.cfg
        return max(cfg.ring_min_px, int(round(cfg.ring_frac * side))), int(round(cfg.core_frac * side))

    def _motion(self, frame: np.ndarray, gray: np.ndarray, person: np.ndarray) -> np.ndarray:
        cfg, box = self.cfg, _bbox(self.visible)
        guess = _match_motion(self.prev_frame, frame, self.visible, self.velocity, cfg)
        search = _grow(_union(box, _moved_box(box, guess)), cfg.max_motion_px, self.size)
        # the flow's window must see neither the background, which stays, nor the person's edge
        reach = (cfg.lk_window // 2) << cfg.lk_levels
        features = _erode(_crop(self.visible, search), reach) & ~_dilate(_crop(self.prev_person, search), reach)
        M = _flow_motion(self.prev_gray, gray, features, _dilate(_crop(person, search), reach), search, guess, cfg)
        self.velocity = guess if M is None else M
        return self.velocity

    def _follow(self, frame: np.ndarray, gray: np.ndarray, person: np.ndarray) -> bool:
        cfg, shape_box = self.cfg, _bbox(self.shape)
        M = self._motion(frame, gray, person) if self.visible.any() else self.velocity  # start mask all covered
        ring, core = self._radii()
        reach = max(ring, int(round(cfg.freed_frac * np.sqrt(self.ref_area))))
        box = _grow(_moved_box(shape_box, M), reach + cfg.bg_margin_px, self.size)
        if box is None:
            return False
        warped, p = _warp_into(self.shape, M, box), _crop(person, box)
        expected = warped & ~p
        if np.count_nonzero(expected) < cfg.lost_fraction * self.ref_area:
            return False
        # a hand moving off the object, or the object coming into view, uncovers it faster than the
        # ring lets the mask grow
        freed = _dilate(warped, reach) & (_crop(self.prev_person, box) | _edge_band(box, reach, self.size)) & ~p
        image = _crop(frame, box)
        # the core seen last frame only: the shape's hidden part is object only if no person is in
        # front of it, and a frame without a person mask may still show a hand
        sure = None
        if self.confidence >= cfg.definite_confidence:
            sure = _erode(_warp_into(self.visible, M, box) & ~p, core)
        fg = _grabcut(image, expected, _dilate(warped, ring) | freed, sure, p, self.models, cfg)
        refined = _clean(fg, expected, p)
        agreement = _agreement(refined, expected, expected | freed, cfg)
        if agreement >= cfg.min_agreement:
            return self._accept(refined, warped, p, box, image, agreement)
        return self._accept(expected, warped, p, box, image, self.confidence * cfg.fallback_confidence)

    def _accept(self, visible: np.ndarray, warped: np.ndarray, person: np.ndarray, box: Box,
                image: np.ndarray, confidence: float) -> bool:
        cfg, area = self.cfg, np.count_nonzero(visible)
        colour = self.colour.relative(image, visible)
        if area < cfg.lost_fraction * self.ref_area or colour < cfg.min_colour_ratio:
            return False
        inside = box[0] > 0 and box[1] > 0 and box[2] < self.size[1] and box[3] < self.size[0]
        if inside and confidence >= cfg.definite_confidence and not (warped & _dilate(person, 2)).any():
            self.ref_area += cfg.area_smoothing * (area - self.ref_area)  # all of it in view
        self.visible = _place(visible, box, self.size)
        self.shape = _place(visible | (warped & person), box, self.size)
        self.confidence, self.lost = float(np.clip(confidence * min(colour, 1.0), 0.0, 1.0)), False
        self.last_box = _bbox(self.shape)
        return True

    def _candidate(self, frame: np.ndarray, person: np.ndarray) -> np.ndarray | None:
        """The largest blob of object colours near the last box or the person, if big and good."""
        cfg, (x0, y0, x1, y1), near = self.cfg, self.last_box, _bbox(person)
        box = _grow(self.last_box, int(cfg.search_margin * max(x1 - x0, y1 - y0)), self.size)  # inside: never None
        box = _union(box, near and _grow(near, int(np.sqrt(self.ref_area)), self.size))
        image, p = _crop(frame, box), _crop(person, box)
        blobs = ((cv2.blur(self.colour.ratio(image), (5, 5)) > 0.5) & ~p).view(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(blobs, connectivity=8)
        for i in np.argsort(-stats[1:, cv2.CC_STAT_AREA]) + 1:
            if stats[i, cv2.CC_STAT_AREA] < cfg.reacquire_fraction * self.ref_area:
                break
            blob = _fill_holes(labels == i) & ~p
            if self.colour.relative(image, blob) >= cfg.min_colour_ratio:
                return _place(blob, box, self.size)
        return None

    def _reacquire(self, frame: np.ndarray, person: np.ndarray) -> bool:
        seed = self._candidate(frame, person)
        if seed is None:
            return False
        cfg, (ring, _) = self.cfg, self._radii()
        box = _grow(_bbox(seed), ring + cfg.bg_margin_px, self.size)
        seed, p, image = _crop(seed, box), _crop(person, box), _crop(frame, box)
        self.models[0][:], self.models[1][:] = 0.0, 0.0  # somewhere else, maybe: colours afresh
        refined = _clean(_grabcut(image, seed, _dilate(seed, ring), None, p, self.models, cfg), seed, p)
        if np.count_nonzero(refined) < cfg.reacquire_fraction * self.ref_area:
            return False
        self.velocity = np.eye(2, 3)
        return self._accept(refined, refined, p, box, image, cfg.reacquire_confidence)


def _person(person_mask_at: Callable[[int], np.ndarray | None] | None, t: int, size: tuple[int, int]) -> np.ndarray:
    m = None if person_mask_at is None else person_mask_at(t)
    return np.zeros(size, bool) if m is None else np.asarray(m, bool)


def _frame(frame_at: Callable[[int], np.ndarray], t: int, size: tuple[int, int]) -> np.ndarray:
    frame = np.ascontiguousarray(frame_at(t), np.uint8)
    if frame.shape[:2] != size:
        raise InputError(f"Frame {t} is {frame.shape[1]}x{frame.shape[0]} px but the object mask is "
                         f"{size[1]}x{size[0]} px; all frames of a video and its mask must have one size.")
    return frame


def propagate_masks(frame_at: Callable[[int], np.ndarray], n_frames: int, start: int, start_mask: np.ndarray,
                    person_mask_at: Callable[[int], np.ndarray | None] | None = None,
                    cfg: MaskTrackConfig | None = None,
                    progress: Callable[[int, int], None] | None = None) -> MaskTrack:
    """The object's visible mask in frames 0..n_frames-1 from ``start_mask`` in frame ``start``.
    ``frame_at(t)``: frame t, (H, W, 3) uint8 RGB, read forward from ``start``, then backward from it;
    ``person_mask_at(t)``: the person's (H, W) bool mask or None; ``progress(done, n_frames)``."""
    cfg = cfg or MaskTrackConfig()
    if not 0 <= start < n_frames:
        raise InputError(f"The object mask's frame {start} is outside the video's {n_frames} frames.")
    mask = np.asarray(start_mask, bool)
    if not mask.any():
        raise InputError(f"The object mask of frame {start} is empty; mark the object in that frame.")
    size = mask.shape
    first = _frame(frame_at, start, size)
    person0 = _person(person_mask_at, start, size)
    colour = _ColourModel(first, mask & ~person0, cfg.colour_bins)
    packed = np.zeros((n_frames, size[0], (size[1] + 7) // 8), np.uint8)
    area, confidence, lost = np.zeros(n_frames, np.int64), np.zeros(n_frames), np.zeros(n_frames, bool)
    order = [start, *range(start + 1, n_frames), *range(start - 1, -1, -1)]
    for done, t in enumerate(order, 1):
        if t in (start + 1, start - 1):  # each pass starts afresh from the start frame
            tracker = _Tracker(first, mask, person0, colour, cfg)
        m, conf = (mask & ~person0, 1.0) if t == start else tracker.step(_frame(frame_at, t, size),
                                                                         _person(person_mask_at, t, size))
        packed[t] = np.packbits(m, axis=-1)
        area[t], confidence[t], lost[t] = np.count_nonzero(m), conf, not m.any()
        if progress is not None:
            progress(done, n_frames)
    return MaskTrack(packed, size, area, confidence, lost)
