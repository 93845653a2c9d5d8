"""Sequence folders (layout in docs/formats.md): validated on open, frames decoded lazily.

Frame numbering (docs/formats.md): colour frames in rgb/ are numbered 0..T-1 without gaps, and
depth/ holds exactly those numbers; masks are optional per frame (frame 0's object mask is
required), and every mask number must be one of the frames. A hole or an extra file would pair a
colour frame with another frame's depth or mask, so it is an error naming the number. Every
image's header (size, and for depth the 16-bit PNG format) is checked on open, which costs a
fraction of a millisecond per file and saves finding a bad frame minutes into a run; the pixels
are decoded, and checked, when a frame is read.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from cari4d.core.errors import InputError
from cari4d.io.images import (
    check_depth_header, list_images, probe_image, read_depth, read_mask, read_rgb, write_depth, write_mask,
    write_png,
)
from cari4d.core.types import Camera, Frame, HOITrack

DEFAULT_HFOV_DEG = 60.0
VIDEO_NAMES = ("rgb.mp4", "rgb.mov", "rgb.avi", "rgb.mkv")
# The principal point may lie this fraction of the image size outside the image (decentred crops);
# further out, cx/cy are almost surely in other units or for another resolution.
PRINCIPAL_POINT_MARGIN = 0.1
# A focal length above this many image sizes is a field of view under 0.6 degrees: no camera that
# films a person handling an object; usually millimetres or a value for another unit.
MAX_FOCAL_IN_IMAGE_SIZES = 100.0


class MissingCameraWarning(UserWarning):
    """camera.json is absent and intrinsics were guessed."""


def _indexed_images(folder: Path) -> dict[int, Path]:
    """Frame index -> file, from names like 000012.png."""
    out: dict[int, Path] = {}
    try:
        files = list_images(folder)
    except PermissionError:
        raise InputError(f"{folder} cannot be listed (permission denied); make it readable (chmod a+rx).") from None
    for p in files:
        try:
            index = int(p.stem)
        except ValueError:
            raise InputError(f"{p} is not named by its frame index; name frames 000000.png, 000001.png, ...") from None
        if index in out:
            raise InputError(f"{folder} has two images for frame {index} ({out[index].name} and {p.name}); "
                             "keep one.")
        out[index] = p
    return out


def _first_gap(indices, count: int) -> int | None:
    """The smallest frame number in 0..count-1 that ``indices`` lacks."""
    return next((i for i in range(count) if i not in indices), None)


def _rgb_frames(folder: Path) -> list[Path]:
    """Colour frame files in frame order; numbered 0..T-1 without gaps."""
    files = _indexed_images(folder)
    if not files:
        raise InputError(f"{folder} holds no .png/.jpg frames; add the colour frames.")
    if min(files) != 0:
        raise InputError(f"{folder} starts at frame {min(files)} ({files[min(files)].name}); colour frames are "
                         "numbered from 000000 (rename them, e.g. ffmpeg -start_number 0).")
    gap = _first_gap(files, max(files) + 1)
    if gap is not None:
        raise InputError(f"{folder} has no frame {gap} ({gap:06d}.png) although later frames exist; colour frames "
                         "must be numbered without gaps (restore the frame or renumber the files).")
    return [files[i] for i in range(len(files))]


def _read_camera(path: Path, width: int, height: int) -> Camera:
    cam_file = path / "camera.json"
    if cam_file.exists() and not cam_file.is_file():
        raise InputError(f"{cam_file} is not a file; replace it with the camera's JSON file.")
    if not cam_file.is_file():
        warnings.warn(f"{cam_file} is missing; assuming a {DEFAULT_HFOV_DEG:.0f} degree horizontal field of "
                      "view and 30 fps. Add camera.json with fx, fy, cx, cy for metric accuracy.",
                      MissingCameraWarning, stacklevel=3)
        return Camera.from_fov(width, height, DEFAULT_HFOV_DEG)
    try:
        d = json.loads(cam_file.read_text())
        cam = Camera(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                     int(d.get("width", width)), int(d.get("height", height)), float(d.get("fps", 30.0)))
    except PermissionError:
        raise InputError(f"{cam_file} cannot be read (permission denied); make it readable (chmod a+r).") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"{cam_file} is invalid ({type(exc).__name__}: {exc}); it must be JSON with "
                         'numbers "fx", "fy", "cx", "cy" and optionally "width", "height", "fps".') from None
    except OSError as exc:
        raise InputError(f"{cam_file} cannot be read ({exc.strerror}); replace it with the camera's JSON file.") from None
    if (cam.width, cam.height) != (width, height):
        raise InputError(f"{cam_file} says {cam.width}x{cam.height} but the frames are {width}x{height}; "
                         "fix width/height in camera.json (or rescale the intrinsics with the frames).")
    _check_intrinsics(cam, cam_file)
    return cam


def _check_intrinsics(cam: Camera, cam_file: Path) -> None:
    """Intrinsics that the camera model can use: positive finite focal lengths of a plausible size,
    the principal point in (or near) the image, a positive frame rate."""
    size = max(cam.width, cam.height)
    for name in ("fx", "fy"):
        f = getattr(cam, name)
        if not np.isfinite(f) or f <= 0:
            raise InputError(f"{cam_file} has {name} = {f}; focal lengths must be positive numbers of pixels "
                             "(from the camera's calibration).")
        if f > MAX_FOCAL_IN_IMAGE_SIZES * size:
            raise InputError(f"{cam_file} has {name} = {f:g} px, over {MAX_FOCAL_IN_IMAGE_SIZES:g} times the image "
                             "size (a field of view under 0.6 degrees); give the focal length in pixels.")
    for name, extent in (("cx", cam.width), ("cy", cam.height)):
        c = getattr(cam, name)
        margin = PRINCIPAL_POINT_MARGIN * extent
        if not np.isfinite(c) or not -margin <= c <= extent + margin:
            raise InputError(f"{cam_file} has {name} = {c:g}, outside the {cam.width}x{cam.height} image; the "
                             "principal point must be in pixels of these frames (about width/2, height/2).")
    if not np.isfinite(cam.fps) or cam.fps <= 0:
        raise InputError(f"{cam_file} has fps = {cam.fps}; give the video's positive frame rate (or leave it out "
                         "for 30).")


class SequenceReader:
    """A sequence folder. ``reader[t]`` decodes frame t (colour, depth, masks) on demand."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise InputError(f"{self.path} is a file, not a sequence folder; give the folder that holds rgb.mp4 "
                             "(or rgb/) and camera.json.")
        if not self.path.is_dir():
            raise InputError(f"Sequence folder {self.path} does not exist; give the folder that holds "
                             "rgb.mp4 (or rgb/) and camera.json.")
        self.name = self.path.name
        self._video = None
        self._rgb_files: list[Path] | None = None
        video = next((self.path / n for n in VIDEO_NAMES if (self.path / n).is_file()), None)
        if video is not None:
            from cari4d.io.video import VideoReader

            self._video = VideoReader(video)
            n_frames = len(self._video)
            width, height = self._video.width, self._video.height
        elif (self.path / "rgb").is_dir():
            self._rgb_files = _rgb_frames(self.path / "rgb")
            n_frames = len(self._rgb_files)
            height, width = read_rgb(self._rgb_files[0]).shape[:2]
        else:
            raise InputError(f"{self.path} has no colour frames; add rgb.mp4 or a folder rgb/ with "
                             "000000.png, 000001.png, ...")
        self._len = n_frames
        self.camera = _read_camera(self.path, width, height)
        self._depth = self._optional_folder("depth", require_all=True)
        self._object_masks = self._optional_folder("masks/object", require_all=False)
        self._human_masks = self._optional_folder("masks/human", require_all=False)
        self._check_headers()
        self._validate_first_frame()

    # -- validation -------------------------------------------------------------------------
    def _optional_folder(self, rel: str, require_all: bool) -> dict[int, Path]:
        folder = self.path / rel
        if not folder.is_dir():
            return {}
        files = _indexed_images(folder)
        extra = sorted(i for i in files if not 0 <= i < self._len)
        if extra:
            raise InputError(f"{folder} has frame index {extra[0]} but the video has only {self._len} "
                             "frames (0..T-1); the files do not belong to this video.")
        gap = _first_gap(files, self._len) if require_all and files else None
        if gap is not None:
            raise InputError(f"{folder} has no image for frame {gap} ({gap:06d}.png; {len(files)} images for "
                             f"{self._len} frames); give one {rel} image per colour frame (or remove {rel}/).")
        return files

    def _check_headers(self) -> None:
        """Every image file is readable as an image of the frames' size (and depth a 16-bit PNG)."""
        folders = [(self._depth, True), (self._object_masks, False), (self._human_masks, False)]
        if self._rgb_files is not None:
            folders.insert(0, (dict(enumerate(self._rgb_files)), False))
        for files, is_depth in folders:
            for path in files.values():
                (w, h), mode, fmt = probe_image(path)
                if (w, h) != (self.camera.width, self.camera.height):
                    raise InputError(f"{path} is {w}x{h} but the frames are {self.camera.width}x"
                                     f"{self.camera.height}; resize it to match (all images share one size).")
                if is_depth:
                    check_depth_header(path, mode, fmt)

    def _check_size(self, arr: np.ndarray, file: Path) -> None:
        if arr.shape[:2] != self.camera.size:
            raise InputError(f"{file} is {arr.shape[1]}x{arr.shape[0]} but the frames are "
                             f"{self.camera.width}x{self.camera.height}; resize it to match.")

    def _validate_first_frame(self) -> None:
        if 0 not in self._object_masks:
            raise InputError(f"{self.path / 'masks/object/000000.png'} is missing; the first frame's object "
                             "mask is required (segment the object in frame 0, e.g. with SAM).")
        frame = self[0]
        if not frame.object_mask.any():
            raise InputError(f"{self._object_masks[0]} is empty; the object must be visible and masked "
                             "in frame 0.")

    # -- access -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._len

    @property
    def has_depth(self) -> bool:
        return bool(self._depth)

    @property
    def has_human_masks(self) -> bool:
        return bool(self._human_masks)

    def rgb(self, t: int) -> np.ndarray:
        if self._video is not None:
            return self._video[t]
        return read_rgb(self._rgb_files[t])

    def _read(self, files: dict[int, Path], t: int, reader):
        if t not in files:
            return None
        arr = reader(files[t])
        self._check_size(arr, files[t])
        return arr

    def object_mask(self, t: int) -> np.ndarray | None:
        """(H, W) bool object mask of frame t (None where absent), without decoding the frame."""
        return self._read(self._object_masks, t, read_mask)

    def human_mask(self, t: int) -> np.ndarray | None:
        return self._read(self._human_masks, t, read_mask)

    def __getitem__(self, t: int) -> Frame:
        if not -self._len <= t < self._len:
            raise IndexError(f"frame {t} out of range for {self._len} frames")
        t = t % self._len
        rgb = self.rgb(t)
        if rgb.shape[:2] != self.camera.size:
            raise InputError(f"Frame {t} of {self.path} is {rgb.shape[1]}x{rgb.shape[0]}, not "
                             f"{self.camera.width}x{self.camera.height}; all frames must share one size.")
        return Frame(
            index=t, rgb=rgb,
            depth=self._read(self._depth, t, read_depth),
            object_mask=self.object_mask(t),
            human_mask=self.human_mask(t),
        )

    def __iter__(self):
        for t in range(self._len):
            yield self[t]

    def ground_truth_path(self) -> Path | None:
        p = self.path / "gt" / "gt.npz"
        return p if p.is_file() else None


def open_sequence(path: str | Path) -> SequenceReader:
    """Open and validate a sequence folder."""
    return SequenceReader(path)


def write_camera(path: Path, camera: Camera) -> None:
    path.mkdir(parents=True, exist_ok=True)
    (path / "camera.json").write_text(json.dumps(camera.to_dict(), indent=2))


def write_sequence(
    path: str | Path,
    camera: Camera,
    frames: Iterable[Frame],
    gt: HOITrack | None = None,
    video: bool = False,
    object_mesh=None,
) -> Path:
    """Write frames in the sequence-folder layout; returns the folder.

    video=True stores colour as rgb.mp4 (H.264, lossy, compact); otherwise lossless PNGs.
    `object_mesh` (a trimesh.Trimesh) is saved as object_mesh.ply when given.
    """
    from cari4d.io.results import save_result

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    write_camera(path, camera)
    writer = None
    if video:
        from cari4d.io.video import VideoWriter

        writer = VideoWriter(path / "rgb.mp4", fps=camera.fps)
    name = "{:06d}.png".format
    try:
        for f in frames:
            if writer is not None:
                writer.write(f.rgb)
            else:
                write_png(path / "rgb" / name(f.index), f.rgb)
            if f.depth is not None:
                write_depth(path / "depth" / name(f.index), f.depth)
            if f.object_mask is not None:
                write_mask(path / "masks" / "object" / name(f.index), f.object_mask)
            if f.human_mask is not None:
                write_mask(path / "masks" / "human" / name(f.index), f.human_mask)
    finally:
        if writer is not None:
            writer.close()
    if gt is not None:
        save_result(path / "gt" / "gt.npz", gt)
    if object_mesh is not None:
        object_mesh.export(path / "object_mesh.ply")
    return path
