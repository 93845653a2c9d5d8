"""The object's mask in one frame from a user prompt (a box or a point), or proposed with no prompt.

Box (``--object-box X0,Y0,X1,Y1``, pixels): GrabCut (OpenCV, ``grabcut_iterations`` = 5) on a crop
of the box grown by ``crop_margin`` = 0.5 of its width / height on each side, at least
``crop_min_px`` = 24 px (clipped to the frame; a crop over ``grabcut_max_side`` = 480 px is cut
downscaled to it, for speed): outside the box definite background, inside probable foreground,
the person's pixels definite background, as the mask is the object's VISIBLE part (a hand over
it is not object). The largest 8-connected component is kept with any other of ``keep_fraction`` = 0.2 of its area (a hand across the object cuts it in
two); holes are filled, person pixels removed. A box partly outside the frame is clipped. Refused
(InputError): a box wholly outside, a side under ``min_box_side`` = 4 px after clipping, a box at
least ``max_person_fraction`` = 0.9 person, a result under ``min_pixels`` = 16 pixels.

Point (``--object-point X,Y``): the object's size is unknown, so GrabCut runs in square windows
centred on the point (half sides ``point_window_fracs`` = 0.03 ... 0.33 of the frame's diagonal,
crop margin ``point_crop_margin`` = 0.25), the disc of ``point_seed_radius`` = 3 px definite
foreground; each keeps the component under the point (and others of ``keep_fraction`` of it). A
window is too small when its result covers over ``max_border_touch`` = 5 % of the window's edge
(edges on the frame's border do not count), too large when the crop around it holds less than
``point_min_background`` = 0.5 of its area outside it (too little to learn the background from).
Of the others the result of largest boundary contrast wins: the Lab distance between the mean
colours of the ``contrast_ring_px`` = 3 px rings inside and outside its outline (a cut along the
object's own texture has little, its true outline much). The windows are compared on crops cut at
most ``point_search_side`` = 160 px large, the winner cut again at full resolution. Refused: a
point outside the frame or on the person, a result no larger than twice the seed (or under
``min_pixels``).

Proposal (no prompt; a static camera): the per-pixel median of frames sampled over the video (the
caller samples) is the background. In the frame proposed for (at most ``work_max_side`` = 640 px
long), the foreground is the Lab distance to it (both blurred 5x5) above Otsu's threshold of that
distance (floor ``diff_floor`` = 12), less the person dilated by ``person_dilation_frac`` = 0.01 of
the diagonal, opened and closed (kernel 0.01 of the diagonal, >= 3 px). Candidates: its components
of ``min_area_frac`` = 0.1 % to ``max_area_frac`` = 30 % of the frame, less ghosts (where something
stood in most sampled frames but not in this one: their boundary contrast is higher in the
background than in the frame). Each is scored

    hand_weight (2) x max(0, 1 - d / d_max) + compact_weight (1) x solidity
        + size_weight (0.5) x min(1, area / typical_area_frac (1 % of the frame))

with d its distance to the nearest hand point, d_max = ``max_hand_distance_frac`` = 0.15 of the
diagonal, solidity its area over its convex hull's. With hands, the best candidate within d_max
wins; with none known, only a clearly dominant one (the only one, or ``dominance_ratio`` = 3 times
the next one's area) of solidity >= ``min_solidity`` = 0.6. The winner is refined by GrabCut on its
box grown by ``refine_pad_frac`` = 0.15 (person excluded), kept where half of it lies in the
candidate and it covers half of the candidate.

An object held still in every sampled frame is in the background, so when no moving candidate is
near a hand the "neither person nor background" region is looked for in the frame itself: GrabCut
on the hand points' box grown by ``hand_box_frac`` = 0.2 of the diagonal, person excluded; its
component nearest to a hand is taken when within d_max of it, of ``min_area_frac`` of the frame to
half of the box, of solidity >= ``min_solidity``, on at most ``max_border_touch`` of the box's edge
and of boundary contrast >= ``min_contrast`` = 8. Else (None, info with a reason).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import cv2
import numpy as np
from scipy import ndimage

from cari4d.core.errors import InputError

BOX_EXAMPLE = "--object-box 120,80,260,210"
POINT_EXAMPLE = "--object-point 190,140"


@dataclass(frozen=True)
class PromptConfig:
    grabcut_iterations: int = 5
    crop_margin: float = 0.5  # of the box's width / height, each side
    crop_min_px: int = 24  # ... and at least this: a 15 x 41 px bottle grown by half kept 8 of 481 px
    min_box_side: float = 4.0  # px, after clipping
    grabcut_max_side: int = 480  # px; a larger crop is cut downscaled to this long side
    max_person_fraction: float = 0.9
    min_pixels: int = 16
    keep_fraction: float = 0.2  # of the main component's area
    point_seed_radius: int = 3  # px
    point_window_fracs: tuple[float, ...] = (0.03, 0.045, 0.07, 0.1, 0.15, 0.22, 0.33)  # half side / diagonal
    point_min_background: float = 0.5  # crop area outside a window / inside it
    point_search_side: int = 160  # px; the windows are compared on crops cut at most this large
    point_crop_margin: float = 0.25  # the windows already hold context
    max_border_touch: float = 0.05
    contrast_ring_px: int = 3
    work_max_side: int = 640
    diff_floor: float = 12.0  # Lab units
    person_dilation_frac: float = 0.01  # of the diagonal
    min_area_frac: float = 0.001  # of the frame
    max_area_frac: float = 0.3
    typical_area_frac: float = 0.01
    hand_weight: float = 2.0
    compact_weight: float = 1.0
    size_weight: float = 0.5
    max_hand_distance_frac: float = 0.15  # of the diagonal
    dominance_ratio: float = 3.0
    min_solidity: float = 0.6
    refine_pad_frac: float = 0.15
    hand_box_frac: float = 0.2  # of the diagonal
    min_contrast: float = 8.0  # Lab units


# ------------------------------------------------------------------------------------- parsing
def _parse_numbers(text: str, n: int, flag: str, example: str, shape: str) -> tuple[float, ...]:
    parts = "".join(str(text).split()).split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise InputError(f"{flag} {text!r} is not {n} numbers {shape}; give pixels of the frame, e.g. {example}.")
    return values


def parse_box(text: str) -> tuple[float, float, float, float]:
    """"X0,Y0,X1,Y1" (pixels, spaces allowed) -> (x0, y0, x1, y1) with x0 < x1 and y0 < y1."""
    x0, y0, x1, y1 = _parse_numbers(text, 4, "--object-box", BOX_EXAMPLE, "X0,Y0,X1,Y1")
    if x1 <= x0 or y1 <= y0:
        raise InputError(f"--object-box {text!r} has X1 <= X0 or Y1 <= Y0; give the top-left corner first, "
                         f"then the bottom-right one, e.g. {BOX_EXAMPLE}.")
    return x0, y0, x1, y1


def parse_point(text: str) -> tuple[float, float]:
    """"X,Y" (pixels, spaces allowed) -> (x, y)."""
    return _parse_numbers(text, 2, "--object-point", POINT_EXAMPLE, "X,Y")  # type: ignore[return-value]


# ------------------------------------------------------------------------------------- helpers
def _as_rgb(rgb) -> np.ndarray:
    image = np.asarray(rgb)
    if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 1:
        raise ValueError(f"expected an (H, W, 3) RGB frame, got shape {image.shape}")
    return np.ascontiguousarray(image if image.dtype == np.uint8 else np.clip(image, 0, 255).astype(np.uint8))


def _as_person(person_mask, shape: tuple[int, int]) -> np.ndarray:
    person = np.zeros(shape, bool) if person_mask is None else np.asarray(person_mask, bool)
    if person.shape != shape:
        raise ValueError(f"person mask {person.shape} does not match the frame {shape}")
    return person


def _lab(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)


def _diagonal(shape) -> float:
    return float(math.hypot(shape[0], shape[1]))


def _crop_of(rect, margin: float, W: int, H: int, min_px: int = 0) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = rect
    mx, my = (max(min_px, int(round(margin * side))) for side in (x1 - x0, y1 - y0))
    return max(0, x0 - mx), max(0, y0 - my), min(W, x1 + mx), min(H, y1 + my)


def _grabcut(image: np.ndarray, rect, person: np.ndarray, cfg: PromptConfig, seed=None,
             margin: float | None = None) -> np.ndarray:
    """Full-frame bool mask of GrabCut inside integer ``rect`` (x0, y0, x1, y1), run on a crop around it.

    The label map is built here rather than by GC_INIT_WITH_RECT so that person pixels (and ``seed``,
    definite foreground) can be marked; an empty mask where OpenCV cannot model the two sides.
    """
    (H, W), (x0, y0, x1, y1) = image.shape[:2], rect
    margin, min_px = (cfg.crop_margin, cfg.crop_min_px) if margin is None else (margin, 0)
    cx0, cy0, cx1, cy1 = _crop_of(rect, margin, W, H, min_px)
    labels = np.full((cy1 - cy0, cx1 - cx0), cv2.GC_BGD, np.uint8)
    labels[y0 - cy0:y1 - cy0, x0 - cx0:x1 - cx0] = cv2.GC_PR_FGD
    if not (labels == cv2.GC_BGD).any():  # the box is the whole frame: its own rim is the background sample
        for rim in (labels[0], labels[-1], labels[:, 0], labels[:, -1]):
            rim[:] = cv2.GC_PR_BGD
    crop = image[cy0:cy1, cx0:cx1]
    fixed_fg = np.zeros(labels.shape, bool) if seed is None else seed[cy0:cy1, cx0:cx1]
    fixed_bg = person[cy0:cy1, cx0:cx1]
    k = min(1.0, cfg.grabcut_max_side / max(labels.shape))
    if k < 1.0:  # GrabCut's time grows with the pixel count: a large crop is cut at a coarser scale
        size = (max(1, round(labels.shape[1] * k)), max(1, round(labels.shape[0] * k)))
        crop = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
        labels = cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)
        fixed_fg = cv2.resize(fixed_fg.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0
        fixed_bg = cv2.resize(fixed_bg.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.5
    labels[fixed_fg] = cv2.GC_FGD
    labels[fixed_bg] = cv2.GC_BGD
    out = np.zeros((H, W), bool)
    fg = np.isin(labels, (cv2.GC_FGD, cv2.GC_PR_FGD))
    if fg.sum() < 5 or (~fg).sum() < 5:  # fewer samples than GrabCut's 5 Gaussians: k-means fails
        return out
    try:
        cv2.grabCut(np.ascontiguousarray(crop), labels, None, np.zeros((1, 65)), np.zeros((1, 65)),
                    int(cfg.grabcut_iterations), cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return out
    cut = np.isin(labels, (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.float32)
    if k < 1.0:
        cut = cv2.resize(cut, (cx1 - cx0, cy1 - cy0), interpolation=cv2.INTER_LINEAR)
    out[cy0:cy1, cx0:cx1] = cut > 0.5
    return out


def _keep_main(mask: np.ndarray, person: np.ndarray, fraction: float, anchor=None) -> np.ndarray:
    """The main component (the largest, or the one under ``anchor`` (x, y)) and those of ``fraction`` of its
    area, holes filled, person pixels removed."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask)
    areas = stats[1:, cv2.CC_STAT_AREA]
    main = 1 + int(np.argmax(areas))
    if anchor is not None and labels[anchor[1], anchor[0]] > 0:
        main = int(labels[anchor[1], anchor[0]])
    keep = np.flatnonzero(areas >= fraction * areas[main - 1]) + 1
    return ndimage.binary_fill_holes(np.isin(labels, keep)) & ~person


def _border_touch(mask: np.ndarray, rect) -> float:
    """Fraction of the rectangle's inner edge pixels in ``mask``; edges on the frame's border do not count."""
    (H, W), (x0, y0, x1, y1) = mask.shape, rect
    edges = [e for inside, e in ((y0 > 0, mask[y0, x0:x1]), (y1 < H, mask[y1 - 1, x0:x1]),
                                 (x0 > 0, mask[y0:y1, x0]), (x1 < W, mask[y0:y1, x1 - 1])) if inside]
    return float(np.concatenate(edges).mean()) if edges else 0.0


def _boundary_contrast(lab: np.ndarray, mask: np.ndarray, person: np.ndarray, ring: int) -> float:
    """Lab distance between the mean colours just inside and just outside the mask's outline."""
    ys, xs = np.nonzero(mask)
    if len(ys) == 0:
        return 0.0
    H, W = mask.shape
    y0, y1 = max(0, ys.min() - ring - 1), min(H, ys.max() + ring + 2)
    x0, x1 = max(0, xs.min() - ring - 1), min(W, xs.max() + ring + 2)
    m = mask[y0:y1, x0:x1].astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * ring + 1, 2 * ring + 1))
    inner = m.astype(bool) & ~cv2.erode(m, kernel, borderType=cv2.BORDER_REPLICATE).astype(bool)
    outer = cv2.dilate(m, kernel).astype(bool) & ~m.astype(bool) & ~person[y0:y1, x0:x1]
    if not inner.any() or not outer.any():
        return 0.0
    crop = lab[y0:y1, x0:x1]
    return float(np.linalg.norm(crop[inner].mean(0) - crop[outer].mean(0)))


def _solidity(mask: np.ndarray) -> float:
    pts = cv2.findNonZero(mask.astype(np.uint8))
    return 0.0 if pts is None else float(min(1.0, mask.sum() / max(cv2.contourArea(cv2.convexHull(pts)), 1.0)))


# ----------------------------------------------------------------------------------------- box
def _clip_box(box, W: int, H: int, cfg: PromptConfig) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = parse_box(",".join(f"{float(v):g}" for v in box))
    given = f"{x0:g},{y0:g},{x1:g},{y1:g}"
    if x1 <= 0 or y1 <= 0 or x0 >= W or y0 >= H:
        raise InputError(f"--object-box {given} lies outside the {W}x{H} frame; coordinates are pixels of the "
                         f"frame as it plays, with x0 < x1 <= {W} and y0 < y1 <= {H}.")
    rect = (max(0, math.floor(x0)), max(0, math.floor(y0)), min(W, math.ceil(x1)), min(H, math.ceil(y1)))
    if min(rect[2] - rect[0], rect[3] - rect[1]) < cfg.min_box_side:
        raise InputError(f"--object-box {given} is under {cfg.min_box_side:g} px on a side inside the {W}x{H} "
                         f"frame; draw the box around the whole object, e.g. {BOX_EXAMPLE}.")
    return rect


def mask_from_box(rgb: np.ndarray, box, person_mask: np.ndarray | None = None,
                  cfg: PromptConfig = PromptConfig()) -> np.ndarray:
    """(H, W) bool mask of the visible object inside ``box`` (x0, y0, x1, y1 pixels); see the module docstring."""
    image = _as_rgb(rgb)
    (H, W), person = image.shape[:2], _as_person(person_mask, image.shape[:2])
    x0, y0, x1, y1 = rect = _clip_box(box, W, H, cfg)
    if person[y0:y1, x0:x1].mean() >= cfg.max_person_fraction:
        raise InputError(f"--object-box {x0},{y0},{x1},{y1} covers only the person "
                         f"({person[y0:y1, x0:x1].mean():.0%} of it); draw it around the object.")
    mask = _keep_main(_grabcut(image, rect, person, cfg), person, cfg.keep_fraction)
    if mask.sum() < cfg.min_pixels:
        raise InputError(f"GrabCut found no object inside --object-box {x0},{y0},{x1},{y1}; draw a tighter box "
                         "around the object or give its mask with --object-mask FILE.")
    return mask


# --------------------------------------------------------------------------------------- point
def _point_cut(image, person, seed, point, rect, cfg: PromptConfig) -> np.ndarray:
    return _keep_main(_grabcut(image, rect, person, cfg, seed, cfg.point_crop_margin) | seed, person,
                      cfg.keep_fraction, point)


def _point_search(image, person, point, cfg: PromptConfig):
    """(seed, [(window, touch, contrast)]) of every window size, each cut at the coarse search scale."""
    (H, W), (px, py) = image.shape[:2], point
    yy, xx = np.ogrid[:H, :W]
    seed = ((xx - px) ** 2 + (yy - py) ** 2 <= cfg.point_seed_radius ** 2) & ~person
    coarse = replace(cfg, grabcut_max_side=min(cfg.grabcut_max_side, cfg.point_search_side))
    lab, diag, results = _lab(image), _diagonal((H, W)), []
    for frac in cfg.point_window_fracs:
        half = max(cfg.point_seed_radius + 2, int(round(frac * diag)))
        rect = (max(0, px - half), max(0, py - half), min(W, px + half + 1), min(H, py + half + 1))
        cx0, cy0, cx1, cy1 = _crop_of(rect, cfg.point_crop_margin, W, H)
        inside = (rect[2] - rect[0]) * (rect[3] - rect[1])
        if (cx1 - cx0) * (cy1 - cy0) - inside < cfg.point_min_background * inside:
            break  # too little around the window to learn the background from
        mask = _point_cut(image, person, seed, point, rect, coarse)
        big_enough = mask.sum() > 2 * seed.sum()  # more than the seed, which GrabCut must keep
        contrast = _boundary_contrast(lab, mask, person, cfg.contrast_ring_px) if big_enough else 0.0
        results.append((rect, _border_touch(mask, rect), contrast))
    return seed, results


def mask_from_point(rgb: np.ndarray, point, person_mask: np.ndarray | None = None,
                    cfg: PromptConfig = PromptConfig()) -> np.ndarray:
    """(H, W) bool mask of the visible object under ``point`` (x, y pixels); see the module docstring."""
    image = _as_rgb(rgb)
    (H, W), person = image.shape[:2], _as_person(person_mask, image.shape[:2])
    x, y = parse_point(",".join(f"{float(v):g}" for v in point))
    given = f"{x:g},{y:g}"
    if not (0 <= x < W and 0 <= y < H):
        raise InputError(f"--object-point {given} lies outside the {W}x{H} frame; coordinates are pixels of the "
                         f"frame as it plays, with 0 <= x < {W} and 0 <= y < {H}.")
    px, py = int(x), int(y)
    if person[py, px]:
        raise InputError(f"--object-point {given} is on the person, not the object; put it on a visible part "
                         f"of the object, e.g. {POINT_EXAMPLE}.")
    seed, results = _point_search(image, person, (px, py), cfg)
    fitting = [r for r in results if r[1] <= cfg.max_border_touch] or results
    rect, _, contrast = max(fitting, key=lambda r: r[2]) if fitting else (None, 0, 0.0)
    mask = _point_cut(image, person, seed, (px, py), rect, cfg) if contrast > 0 else seed
    if mask.sum() < max(cfg.min_pixels, 2 * seed.sum()):  # the chosen window again, at full resolution
        raise InputError(f"GrabCut found no object around --object-point {given}; put the point inside the "
                         "object, draw a box with --object-box X0,Y0,X1,Y1 or give its mask with --object-mask FILE.")
    return mask


# ------------------------------------------------------------------------------------ proposal
def _working(frames: Sequence[np.ndarray], index: int, person_mask, hand_points, cfg: PromptConfig):
    """The sampled frames and the person mask at the working size, the valid hand points, the scale."""
    stack = [_as_rgb(f) for f in frames]
    if not stack or not 0 <= index < len(stack):
        raise ValueError(f"frame index {index} is not in the {len(stack)} sampled frames")
    H, W = stack[index].shape[:2]
    if any(f.shape != stack[index].shape for f in stack):
        raise ValueError("the sampled frames differ in size")
    person = _as_person(person_mask, (H, W))
    hands = np.asarray(hand_points if hand_points is not None else [], np.float64).reshape(-1, 2)
    hands = hands[np.isfinite(hands).all(1)]
    scale = min(1.0, cfg.work_max_side / max(H, W))
    if scale < 1.0:
        size = (max(1, round(W * scale)), max(1, round(H * scale)))
        stack = [cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in stack]
        person = cv2.resize(person.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
    return np.stack(stack), person, hands, scale


def _foreground(stack: np.ndarray, index: int, person: np.ndarray, cfg: PromptConfig):
    """(foreground bool, threshold, background): what differs from the median background and is not the person."""
    background = np.median(stack, axis=0).astype(np.uint8)
    blur = lambda im: cv2.GaussianBlur(im, (5, 5), 0)  # noqa: E731 -- sensor noise is not motion
    diff = np.linalg.norm(_lab(blur(stack[index])) - _lab(blur(background)), axis=2)
    diag = _diagonal(person.shape)
    grow = max(1, int(round(cfg.person_dilation_frac * diag)))
    near_person = cv2.dilate(person.astype(np.uint8), np.ones((2 * grow + 1,) * 2, np.uint8)).astype(bool)
    values = np.clip(diff[~near_person], 0, 255).astype(np.uint8)
    otsu = cv2.threshold(values.reshape(-1, 1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)[0] if values.size else 0
    threshold = max(float(otsu), cfg.diff_floor)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (max(3, int(round(0.01 * diag)) | 1),) * 2)
    fg = ((diff > threshold) & ~near_person).astype(np.uint8)
    fg = cv2.morphologyEx(cv2.morphologyEx(fg, cv2.MORPH_OPEN, kernel), cv2.MORPH_CLOSE, kernel)
    return fg.astype(bool) & ~near_person, threshold, background


def _hand_distance(mask: np.ndarray, hands: np.ndarray) -> float:
    ys, xs = np.nonzero(mask)
    if len(hands) == 0 or len(xs) == 0:
        return math.inf
    step = max(1, len(xs) // 4000)  # a subsample of the pixels is close enough for a ranking
    pts = np.stack([xs[::step], ys[::step]], 1).astype(np.float64)
    return float(np.sqrt(((pts[:, None, :] - hands[None]) ** 2).sum(-1)).min())


def _describe(mask: np.ndarray, labs, person: np.ndarray, hands: np.ndarray, cfg: PromptConfig,
              scale: float) -> dict:
    """A candidate's measures and score; lengths in pixels of the frame as given."""
    (H, W), (ys, xs) = mask.shape, np.nonzero(mask)
    d_max = cfg.max_hand_distance_frac * _diagonal((H, W))
    area, d, solidity = len(ys), _hand_distance(mask, hands), _solidity(mask)
    score = (cfg.hand_weight * (max(0.0, 1.0 - d / d_max) if math.isfinite(d) else 0.0) + cfg.compact_weight
             * solidity + cfg.size_weight * min(1.0, area / (cfg.typical_area_frac * H * W)))
    box = [round(float(v) / scale, 1) for v in (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)]
    return {"area_frac": round(area / (H * W), 5), "near_hand": bool(d <= d_max), "box": box,
            "hand_distance_px": round(d / scale, 1) if math.isfinite(d) else None,
            "solidity": round(solidity, 3), "score": round(float(score), 3),
            "contrast": round(_boundary_contrast(labs[0], mask, person, cfg.contrast_ring_px), 1),
            "background_contrast": round(_boundary_contrast(labs[1], mask, person, cfg.contrast_ring_px), 1)}


def _candidates(fg: np.ndarray, frame: np.ndarray, background: np.ndarray, person: np.ndarray, hands: np.ndarray,
                cfg: PromptConfig, scale: float):
    """(masks, descriptions) of the foreground components of plausible size."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=8)
    masks, infos, labs = [], [], (_lab(frame), _lab(background))
    for i in range(1, n):
        frac = stats[i, cv2.CC_STAT_AREA] / fg.size
        if cfg.min_area_frac <= frac <= cfg.max_area_frac:
            masks.append(labels == i)
            infos.append(_describe(masks[-1], labs, person, hands, cfg, scale))
    return masks, infos


def _choose(infos: list[dict], have_hands: bool, cfg: PromptConfig) -> tuple[int | None, str]:
    """(index of the winning candidate or None, why)."""
    if not infos:
        return None, "nothing but the person moves in the sampled frames"
    # a ghost (where something stood in the other frames) stands out in the background model, not the frame
    distinct = [i for i, c in enumerate(infos) if c["contrast"] > c["background_contrast"]]
    if not distinct:
        return None, "what moves is only the trace of where something stood in other frames"
    if have_hands:
        near = [i for i in distinct if infos[i]["near_hand"]]
        if not near:
            return None, f"no moving region lies within {cfg.max_hand_distance_frac:.0%} of the diagonal of a hand"
        return max(near, key=lambda i: infos[i]["score"]), "the best-scoring moving region near a hand"
    order = sorted(distinct, key=lambda i: -infos[i]["area_frac"])
    top = infos[order[0]]
    dominant = len(order) == 1 or top["area_frac"] >= cfg.dominance_ratio * infos[order[1]]["area_frac"]
    if dominant and top["solidity"] >= cfg.min_solidity:
        return order[0], "no hands detected: the one clearly dominant compact moving region"
    return None, "no hands were detected and no single moving region dominates"


def _refine(image: np.ndarray, rough: np.ndarray, person: np.ndarray, cfg: PromptConfig) -> tuple[np.ndarray, bool]:
    """GrabCut on the rough mask's padded box, kept when it agrees with the rough mask."""
    (ys, xs), (H, W) = np.nonzero(rough), rough.shape
    px, py = (int(round(cfg.refine_pad_frac * (v.max() - v.min() + 1))) + 2 for v in (xs, ys))
    rect = (max(0, xs.min() - px), max(0, ys.min() - py), min(W, xs.max() + 1 + px), min(H, ys.max() + 1 + py))
    refined = _keep_main(_grabcut(image, rect, person, cfg), person, cfg.keep_fraction)
    both = np.logical_and(refined, rough).sum()
    if refined.sum() >= cfg.min_pixels and both >= 0.5 * refined.sum() and both >= 0.5 * rough.sum():
        return refined, True
    return rough & ~person, False


def _static_near_hands(image: np.ndarray, person: np.ndarray, hands: np.ndarray, cfg: PromptConfig):
    """(mask or None, info): an object held still, found by GrabCut on a box around the hands."""
    (H, W), diag = image.shape[:2], _diagonal(image.shape[:2])
    lo, hi = hands.min(0) - cfg.hand_box_frac * diag, hands.max(0) + cfg.hand_box_frac * diag
    rect = (max(0, int(lo[0])), max(0, int(lo[1])), min(W, int(math.ceil(hi[0]))), min(H, int(math.ceil(hi[1]))))
    if rect[2] - rect[0] < cfg.min_box_side or rect[3] - rect[1] < cfg.min_box_side:
        return None, {"reason": "the hands lie outside the frame"}
    cut = _grabcut(image, rect, person, cfg)
    n, labels = cv2.connectedComponents(cut.astype(np.uint8), connectivity=8)
    parts = [labels == i for i in range(1, n) if (labels == i).sum() >= cfg.min_pixels]
    if not parts:
        return None, {"reason": "nothing but the person and the background lies near the hands"}
    mask = _keep_main(min(parts, key=lambda m: _hand_distance(m, hands)), person, cfg.keep_fraction)
    info = {"box": [int(v) for v in rect], "area_frac": round(float(mask.sum()) / (H * W), 5),
            "box_fraction": round(float(mask.sum()) / ((rect[2] - rect[0]) * (rect[3] - rect[1])), 3),
            "hand_distance_px": round(_hand_distance(mask, hands), 1), "solidity": round(_solidity(mask), 3),
            "border_touch": round(_border_touch(mask, rect), 3),
            "contrast": round(_boundary_contrast(_lab(image), mask, person, cfg.contrast_ring_px), 1)}
    checks = {"near a hand": info["hand_distance_px"] <= cfg.max_hand_distance_frac * diag,
              "of plausible size": cfg.min_area_frac <= info["area_frac"] and info["box_fraction"] <= 0.5,
              "compact": info["solidity"] >= cfg.min_solidity,
              "inside the box": info["border_touch"] <= cfg.max_border_touch,
              "distinct from its surroundings": info["contrast"] >= cfg.min_contrast}
    failed = [k for k, ok in checks.items() if not ok]
    if failed:
        return None, {**info, "reason": "the still region beside the hands is not " + " or ".join(failed)}
    return mask, info


def propose_object_mask(frames: Sequence[np.ndarray], index: int, person_mask: np.ndarray | None,
                        hand_points, cfg: PromptConfig = PromptConfig()) -> tuple[np.ndarray | None, dict]:
    """(mask or None, info) of the held object in ``frames[index]`` with no prompt; see the module docstring.

    ``info`` is JSON-ready: "candidates" (the moving regions' measures), "method" ("moving" or
    "static"), "chosen", "refined", "threshold" and, without a mask, "reason".
    """
    stack, person_small, hands, scale = _working(frames, index, person_mask, hand_points, cfg)
    image, hands_small = _as_rgb(frames[index]), hands * scale
    person = _as_person(person_mask, image.shape[:2])
    fg, threshold, background = _foreground(stack, index, person_small, cfg)
    masks, infos = _candidates(fg, stack[index], background, person_small, hands_small, cfg, scale)
    chosen, why = _choose(infos, len(hands) > 0, cfg)
    info: dict = {"threshold": round(threshold, 2), "candidates": infos, "chosen": chosen, "why": why}
    if chosen is not None:
        rough = masks[chosen]
        if scale < 1.0:
            rough = cv2.resize(rough.astype(np.uint8), image.shape[1::-1], interpolation=cv2.INTER_NEAREST) > 0
        mask, refined = _refine(image, rough, person, cfg)
        if mask.sum() >= cfg.min_pixels:
            return mask, {**info, "method": "moving", "refined": refined}
        why = "the moving region near the hand is all person"
    if len(hands) == 0:
        return None, {**info, "method": None, "reason": why}
    mask, static = _static_near_hands(image, person, hands, cfg)
    if mask is None:
        return None, {**info, "static": static, "method": None, "reason": f"{why}, and {static['reason']}"}
    return mask, {**info, "static": static, "method": "static", "why": "no moving region near a hand: a still one"}


def no_proposal_message(reason: str) -> str:
    """One sentence for the user when `propose_object_mask` found nothing, naming the flags that fix it."""
    reason = str(reason).strip().rstrip(".") or "no candidate region"
    return (f"No object could be found automatically ({reason}); draw a box around it in one frame with "
            "--object-box X0,Y0,X1,Y1 (pixels) and name that frame with --object-frame N.")
