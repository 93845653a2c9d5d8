"""How an input is opened: working size, intrinsics when camera.json is absent, a frame-0 mask file.

The CLI imports this module to build and check its flags, so it imports only numpy at module level
(OpenCV is loaded by the first resize).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cari4d.core.errors import InputError

# Containers a bare video file may have (compared case-insensitively).
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm")
MIN_FOV_DEG, MAX_FOV_DEG = 10.0, 170.0
# Below this long side the person and the object are a few pixels tall: a typo rather than a choice.
MIN_MAX_SIZE = 64


@dataclass(frozen=True)
class InputOptions:
    """Options of `open_sequence`.

    max_size: the long side of the working frames in pixels; larger frames are downscaled (colour
        with area averaging, depth and masks with nearest neighbour), 0 keeps the native size.
    fov_deg: horizontal field of view, used when there is no camera.json and no ``fx``.
    fx: focal length in pixels of the ORIGINAL frames (square pixels, centred principal point),
        used when there is no camera.json.
    object_mask: a PNG of frame 0's object mask, at the original or the working size; supplies it
        for a bare video file and replaces masks/object/000000.png of a folder.
    object_box: (x0, y0, x1, y1) around the object in frame ``object_frame``, pixels of the video
        as it plays (the original size); the object_masks stage turns it into a mask.
    object_point: (x, y) on the object in frame ``object_frame``, likewise.
    object_frame: the frame the box or point belongs to.
    """

    max_size: int = 960
    fov_deg: float | None = None
    fx: float | None = None
    object_mask: str | None = None
    object_box: tuple[float, float, float, float] | None = None
    object_point: tuple[float, float] | None = None
    object_frame: int = 0


# Library callers that pass no options get the frames as stored, as before these options existed.
NATIVE = InputOptions(max_size=0)


def validate_input_options(options: InputOptions) -> InputOptions:
    """Raise InputError (one sentence naming the flag) for a value no input can use; return ``options``."""
    fov = options.fov_deg
    if fov is not None and not (isinstance(fov, (int, float)) and MIN_FOV_DEG < fov < MAX_FOV_DEG):
        raise InputError(f"--fov {fov} is outside the usable range; give the horizontal field of view in degrees, "
                         f"between {MIN_FOV_DEG:g} and {MAX_FOV_DEG:g} (exclusive), e.g. --fov 60.")
    fx = options.fx
    if fx is not None and not (isinstance(fx, (int, float)) and math.isfinite(fx) and fx > 0):
        raise InputError(f"--fx {fx} is not a focal length; give a positive number of pixels of the original "
                         "video (e.g. --fx 1400 for a 1920-wide phone video).")
    frame = options.object_frame
    if not isinstance(frame, (int, np.integer)) or frame < 0:
        raise InputError(f"--object-frame {frame} is not a frame index; give the index (0, 1, ...) of the frame "
                         "that --object-box or --object-point marks.")
    if options.object_box is not None and options.object_point is not None:
        raise InputError("--object-box and --object-point both mark the object; give one of them.")
    size = options.max_size
    if not isinstance(size, (int, np.integer)) or (size != 0 and size < MIN_MAX_SIZE):
        raise InputError(f"--max-size {size} is too small; give the long side of the working frames in pixels, "
                         f"at least {MIN_MAX_SIZE} (e.g. --max-size 960), or 0 to keep the native size.")
    return options


def working_size(width: int, height: int, max_size: int) -> tuple[int, int]:
    """(width, height) of frames whose long side is at most ``max_size`` (0: unchanged), same aspect."""
    long_side = max(width, height)
    if max_size <= 0 or long_side <= max_size:
        return width, height
    k = max_size / long_side
    return max(1, round(width * k)), max(1, round(height * k))


def resize_to(arr: np.ndarray, size: tuple[int, int], nearest: bool) -> np.ndarray:
    """``arr`` (H, W[, C]) resampled to ``size = (width, height)``; returned as is when it has that size.

    Colour uses area averaging (no aliasing when shrinking); depth and masks use nearest neighbour so
    that no depth is invented across an edge and masks stay binary. NEAREST_EXACT samples at pixel
    centres, the convention `Camera.crop` scales the intrinsics with (plain NEAREST is off by up to
    half a source pixel).
    """
    if (arr.shape[1], arr.shape[0]) == tuple(size):
        return arr
    import cv2

    if arr.dtype == bool:
        return resize_to(arr.view(np.uint8), size, nearest=True).astype(bool)
    flag = cv2.INTER_NEAREST_EXACT if nearest else cv2.INTER_AREA
    return cv2.resize(np.ascontiguousarray(arr), tuple(int(s) for s in size), interpolation=flag)
