"""The object_masks stage: the object's visible mask in every frame, from whatever the user gave.

Where it starts (docs/object_from_video.md), in this order:

1. masks the sequence has for every frame (masks/object/): used as they are, nothing computed;
2. a mask of one frame (--object-mask, or masks/object/ for some frames): propagated to the rest;
3. ``--object-box X0,Y0,X1,Y1`` or ``--object-point X,Y`` on frame ``--object-frame N``
   (pixels of the video as it plays): GrabCut with the person excluded (`occluders`), then
   propagated;
4. nothing: an automatic proposal near the detected hands (a background model over the video);
   when nothing plausible is found, one sentence naming --object-box.

Propagation (`cari4d.object.mask_track`) follows the object with sparse optical flow and refines
each warped mask against the image; the frames the sequence masks itself keep their own masks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cari4d.core.errors import InputError
from cari4d.perception.human_pose import HAND_CONFIDENCE
from cari4d.run.frames import human_masks

PROPOSAL_SAMPLES = 20  # frames sampled over the video for the proposal's background model
HAND_GROW = 0.12  # a hand's landmark hull grown by this x its size covers the hand


@dataclass
class ObjectMasks:
    """Per-frame object masks of the stage; ``packed`` None: the sequence's own masks are used."""

    packed: np.ndarray | None  # (T, H, ceil(W / 8)) uint8, np.packbits along the last axis
    width: int
    frame: int  # the frame the masks start from (the prompt's, the given mask's)
    source: str  # "sequence", "mask", "box", "point" or "proposal"
    lost: np.ndarray | None = None  # (T,) bool: frames where the propagation found no object
    info: dict = field(default_factory=dict)

    def mask(self, t: int) -> np.ndarray | None:
        if self.packed is None:
            return None
        return np.unpackbits(self.packed[t], axis=-1, count=self.width).astype(bool)


def seen_hands(obs, t: int) -> list[np.ndarray]:
    """The confident 2D landmarks, (N, 2) px, of each hand detected in frame t."""
    out = []
    for s in range(obs.hands2d.shape[1]):
        ok = obs.hands_conf[t, s] >= HAND_CONFIDENCE
        if ok.any():
            out.append(np.asarray(obs.hands2d[t, s][ok], np.float64))
    return out


def hand_points(obs, t: int) -> np.ndarray:
    """(N, 2) pixel centres of the hands detected in frame t (mediapipe's hand landmarks)."""
    return np.asarray([pts.mean(0) for pts in seen_hands(obs, t)], np.float64).reshape(-1, 2)


def check_prompt(reader, opts) -> None:
    """One sentence, at start-up, for a box or point outside the video or a frame beyond it."""
    if opts.object_frame >= len(reader):
        raise InputError(f"--object-frame {opts.object_frame} is beyond the video's {len(reader)} frames; give a "
                         f"frame index between 0 and {len(reader) - 1}.")
    width, height = reader.original_size
    for flag, values in (("--object-box", opts.object_box), ("--object-point", opts.object_point)):
        if values is None:
            continue
        xs, ys = values[0::2], values[1::2]
        if max(xs) < 0 or min(xs) >= width or max(ys) < 0 or min(ys) >= height:
            raise InputError(f"{flag} {','.join(f'{v:g}' for v in values)} lies outside the video's "
                             f"{width}x{height} frames; give pixels of the frame as the video plays (x right, y "
                             "down from the top-left corner).")


def hand_mask(obs, t: int, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the detected hands of frame t, each the convex hull of its landmarks grown by
    ``HAND_GROW`` of its size (the landmarks lie on the finger bones, not on their outline)."""
    import cv2

    out = np.zeros(shape, bool)
    for pts in seen_hands(obs, t):
        if len(pts) < 3:
            continue
        hand = np.zeros(shape, np.uint8)
        cv2.fillConvexPoly(hand, np.round(cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2)).astype(np.int32), 1)
        grow = max(1, int(round(HAND_GROW * float(np.linalg.norm(np.ptp(pts, axis=0))))))
        out |= cv2.dilate(hand, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1))) > 0
    return out


def occluders(ctx) -> list:
    """Per frame, the pixels where the person may hide the object: the sequence's human masks
    (visible pixels), else the detected hands only. mediapipe's person segmentation takes in what
    the person holds (91 % of the box's pixels in frame 85 of synth-bench 00), so excluding it
    would cut the object out of its own mask."""
    if ctx.reader.has_human_masks:
        return human_masks(ctx)
    obs = ctx.outputs["human_observe"]
    return [hand_mask(obs, t, ctx.reader.camera.size) for t in range(len(ctx.reader))]


def _to_working(reader, values) -> tuple:
    """Pixel coordinates of the video as it plays -> the working frames' (``--max-size``)."""
    k = reader.camera.width / reader.original_size[0]
    return tuple(float(v) * k for v in values)


def _start_mask(ctx, persons: list) -> tuple[int, np.ndarray, str, dict]:
    """(frame, mask, source, info) the propagation starts from."""
    from cari4d.object import prompt

    reader, opts = ctx.reader, ctx.cfg.input
    given = reader.object_mask_frames
    if given and opts.object_box is None and opts.object_point is None:
        return given[0], reader.object_mask(given[0]), "mask", {}
    t = opts.object_frame
    rgb, person = reader.rgb(t), persons[t]
    if opts.object_box is not None:
        box = _to_working(reader, opts.object_box)
        return t, prompt.mask_from_box(rgb, box, person, ctx.cfg.prompt), "box", {}
    if opts.object_point is not None:
        point = _to_working(reader, opts.object_point)
        return t, prompt.mask_from_point(rgb, point, person, ctx.cfg.prompt), "point", {}
    sample = np.unique(np.linspace(0, len(reader) - 1, min(PROPOSAL_SAMPLES, len(reader))).round().astype(int))
    sample = np.union1d(sample, [t])
    frames = [reader.rgb(int(i)) for i in sample]
    hands = hand_points(ctx.outputs["human_observe"], t)
    mask, info = prompt.propose_object_mask(frames, int(np.flatnonzero(sample == t)[0]), person, hands,
                                            ctx.cfg.prompt)
    if mask is None:
        raise InputError(prompt.no_proposal_message(info.get("reason", "no candidate region")))
    return t, mask, "proposal", info


def object_masks(ctx) -> ObjectMasks:
    import cv2

    from cari4d.object.mask_track import propagate_masks

    cv2.setRNGSeed(0)  # GrabCut's colour models start from OpenCV's global generator: same input, same masks

    reader = ctx.reader
    T, W = len(reader), reader.camera.width
    own = np.zeros(T, bool)
    own[reader.object_mask_frames] = True
    no_prompt = ctx.cfg.input.object_box is None and ctx.cfg.input.object_point is None
    if all(own) and no_prompt:
        return ObjectMasks(None, W, 0, "sequence")
    persons = occluders(ctx)
    start, mask, source, info = _start_mask(ctx, persons)
    track = propagate_masks(reader.rgb, T, start, np.asarray(mask, bool), persons.__getitem__,
                            ctx.cfg.mask_track, progress=ctx.progress)
    packed = np.array(track.masks, np.uint8)
    packed[start] = np.packbits(np.asarray(mask, bool), axis=-1)
    if source == "mask":  # the user's own masks win where they exist
        for t in np.flatnonzero(own):
            packed[t] = np.packbits(reader.object_mask(int(t)), axis=-1)
    info = {**info, "lost_frames": int(np.count_nonzero(track.lost)),
            "start_area_px": int(np.count_nonzero(mask))}
    return ObjectMasks(packed, W, int(start), source, np.asarray(track.lost, bool), info)
