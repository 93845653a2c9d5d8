"""Small helpers shared by the visual outputs: colours, hand joints, frame access."""

from __future__ import annotations

import re

import numpy as np

from cari4d.core.types import Frame, HOITrack

HUMAN_COLOR = (80, 150, 235)  # blue
OBJECT_COLOR = (245, 130, 40)  # orange
CONTACT_COLOR = (40, 230, 70)  # green
SIDES = ("left", "right")

_SIDE_PATTERNS = {
    "left": re.compile(r"(^|[._\-])(l|left)([._\-]|$)|^left|\.l$", re.IGNORECASE),
    "right": re.compile(r"(^|[._\-])(r|right)([._\-]|$)|^right|\.r$", re.IGNORECASE),
}


def hand_joint_indices(joint_names: list[str]) -> dict[str, int | None]:
    """Joint index of each hand's marker point ("left"/"right" -> index or None).

    The palm centre (anny's ``kp_palm.L``) sits where the hand touches, so it is preferred; the
    wrist (anny ``wrist.L``, SMPL-H ``left_wrist``) otherwise.
    """
    out: dict[str, int | None] = {}
    for side in SIDES:
        pick = None
        for key in ("palm", "wrist"):
            cands = [i for i, n in enumerate(joint_names) if key in n.lower() and _SIDE_PATTERNS[side].search(n)]
            if cands:
                pick = cands[0]
                break
        out[side] = pick
    return out


def hand_positions(track: HOITrack) -> np.ndarray:
    """(T, 2, 3) left/right hand marker positions in the camera frame (NaN where no such joint)."""
    idx = hand_joint_indices(track.human.joint_names)
    T = track.num_frames
    out = np.full((T, 2, 3), np.nan)
    for s, side in enumerate(SIDES):
        if idx[side] is not None:
            out[:, s] = track.human.joints[:, idx[side]]
    return out


def solid_colors(n: int, color) -> np.ndarray:
    """(n, 3) uint8 copies of one colour."""
    return np.broadcast_to(np.asarray(color, np.uint8), (n, 3)).copy()


def object_colors(track: HOITrack) -> np.ndarray:
    """(M, 3) uint8: the object's own vertex colours when it has them, else the object colour."""
    c = track.object.vertex_colors
    if c is not None and len(c) == len(track.object.vertices):
        return np.asarray(c, np.uint8)[:, :3]
    return solid_colors(len(track.object.vertices), OBJECT_COLOR)


def frame_times(track: HOITrack, fps: float) -> np.ndarray:
    """(T,) seconds of each track frame from the first one."""
    f = np.asarray(track.frames, np.float64)
    return (f - f[0]) / float(fps)


def pad_even(img: np.ndarray) -> np.ndarray:
    """(H, W, 3) -> image padded by one edge row/column where H or W is odd (H.264 needs even sizes)."""
    h, w = img.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return img
    return np.pad(img, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


def input_frame(reader, t: int, depth: bool = True) -> Frame:
    """Frame t of the input. Without ``depth``, a sequence reader decodes only the colour and the
    masks (``reader[t]`` also decodes the 16-bit depth PNG, which the viewers do not always show)."""
    if depth or not all(callable(getattr(reader, a, None)) for a in ("rgb", "object_mask", "human_mask")):
        return reader[t]
    return Frame(index=t, rgb=reader.rgb(t), object_mask=reader.object_mask(t), human_mask=reader.human_mask(t))


def input_rgb(reader, t: int) -> np.ndarray:
    """Frame t's colour image, decoding nothing else when the reader allows it."""
    rgb = getattr(reader, "rgb", None)
    return rgb(t) if callable(rgb) else reader[t].rgb


def body_is_stand_in(track: HOITrack) -> bool:
    """True when no frame has a detected person: the body is then the arm-only stand-in
    (human/arm_only.py), kept in result.npz for the format's sake, which the viewers do not draw."""
    detected = track.human.detected
    return detected is not None and len(detected) > 0 and not np.any(detected)
