"""Image files of a sequence: colour, 16-bit millimetre depth, 8-bit masks."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cari4d.core.errors import InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
# A depth map whose valid pixels have a median below this many millimetres is almost surely
# stored in metres (0..8 as integers), which would silently destroy every metric result.
_MIN_PLAUSIBLE_MEDIAN_MM = 50
# ... and one whose median is beyond this (20 m) is not millimetres of a scene a person handles
# an object in (e.g. tenths of millimetres, or a saturated sensor).
_MAX_PLAUSIBLE_MEDIAN_MM = 20000
DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I;16N", "I")  # PIL's modes of 16-bit grey PNGs


def _open_image(path: Path, load: bool = True):
    from PIL import Image

    try:
        img = Image.open(path)
        if load:
            img.load()
    except FileNotFoundError:
        raise InputError(f"Image {path} does not exist; check the sequence folder.") from None
    except PermissionError:
        raise InputError(f"Image {path} cannot be read (permission denied); make it readable "
                         "(e.g. chmod a+r).") from None
    except IsADirectoryError:
        raise InputError(f"{path} is a folder, not an image; remove it or replace it with the image.") from None
    except Exception as exc:
        raise InputError(f"Image {path} cannot be read ({type(exc).__name__}); it is corrupt, "
                         "re-export it.") from None
    return img


def probe_image(path: Path) -> tuple[tuple[int, int], str, str]:
    """((width, height), PIL mode, format) from the file's header, without decoding the pixels."""
    img = _open_image(path, load=False)
    try:
        return img.size, img.mode, img.format or ""
    finally:
        img.close()


def check_depth_header(path: Path, mode: str, fmt: str) -> None:
    """Depth files must be 16-bit grey PNGs (what `write_depth` writes)."""
    if fmt != "PNG" or mode not in DEPTH_MODES:
        raise InputError(f"Depth image {path} is a {fmt or 'non-image'} file in mode {mode}; depth must be a "
                         "16-bit PNG in millimetres (0 = invalid): save it as (depth_m * 1000).astype(uint16).")


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"
_PNG_GREY, _PNG_RGB = 0, 2  # IHDR colour types


def _png_fast(path: Path, colour_type: int) -> np.ndarray | None:
    """The pixels of an 8-bit PNG of the given colour type, decoded by OpenCV (a fifth to a half
    faster than PIL on our frames and masks, the same pixels: PNG is lossless); None for anything
    else (another format, depth or colour type, a truncated or unreadable file), which the PIL
    path then reads or explains."""
    import cv2

    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    if len(data) < 45 or data[:8] != _PNG_SIGNATURE or data[-8:] != _PNG_END:
        return None
    if data[12:16] != b"IHDR" or data[24] != 8 or data[25] != colour_type:
        return None
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        return None
    return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB) if colour_type == _PNG_RGB else arr


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8."""
    fast = _png_fast(path, _PNG_RGB)
    return fast if fast is not None else np.asarray(_open_image(path).convert("RGB"))


def read_depth(path: Path) -> np.ndarray:
    """(H, W) float32 metres from a 16-bit millimetre PNG (0 = invalid)."""
    img = _open_image(path)
    check_depth_header(path, img.mode, img.format or "")
    arr = np.asarray(img)
    # The unit check needs a rough median only: every 4th pixel each way (5 ms less per frame).
    valid = arr[::4, ::4][arr[::4, ::4] > 0]
    if valid.size < 100:  # sparse depth (e.g. projected lidar): all of it
        valid = arr[arr > 0]
    median = float(np.median(valid)) if valid.size else None
    if median is not None and median < _MIN_PLAUSIBLE_MEDIAN_MM:
        raise InputError(f"Depth image {path} has a median of {median:.0f} mm, which looks like "
                         "metres stored as integers; depth PNGs must be in millimetres (depth_m * 1000).")
    if median is not None and median > _MAX_PLAUSIBLE_MEDIAN_MM:
        raise InputError(f"Depth image {path} has a median of {median / 1000:.1f} m, beyond any scene this method "
                         "handles; depth PNGs must be in millimetres (depth_m * 1000), 0 where invalid.")
    return arr.astype(np.float32) / 1000.0


def read_mask(path: Path) -> np.ndarray:
    """(H, W) bool, non-zero = inside."""
    arr = _png_fast(path, _PNG_GREY)
    if arr is None:
        arr = np.asarray(_open_image(path))
    if arr.ndim == 3:
        arr = arr[..., :3].max(-1)
    return arr > 0


def write_png(path: Path, arr: np.ndarray) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr).save(path)


def write_depth(path: Path, depth_m: np.ndarray) -> None:
    """Save metres as a 16-bit millimetre PNG; non-finite and out-of-range values become 0 (invalid)."""
    mm = np.where(np.isfinite(depth_m), np.round(depth_m * 1000.0), 0)
    mm = np.where((mm > 0) & (mm < 65535), mm, 0).astype(np.uint16)
    write_png(path, mm)


def write_mask(path: Path, mask: np.ndarray) -> None:
    write_png(path, (np.asarray(mask) > 0).astype(np.uint8) * 255)


def list_images(folder: Path) -> list[Path]:
    """Image files of a folder in name order."""
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
