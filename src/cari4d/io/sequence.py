"""Inputs (docs/formats.md): a sequence folder, a folder with only colour frames, or a plain video
file; validated on open, frames decoded lazily and handed out at the working size (`InputOptions`).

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
from cari4d.io.input_options import (
    NATIVE, VIDEO_SUFFIXES, InputOptions, resize_to, validate_input_options, working_size,
)
from cari4d.core.types import Camera, Frame, HOITrack, LazyFrame

DEFAULT_HFOV_DEG = 60.0
VIDEO_NAMES = tuple(f"rgb{suffix}" for suffix in VIDEO_SUFFIXES)  # rgb.mp4 ... rgb.webm
# The method fits a track over time; a shorter clip is refused rather than run to a meaningless result.
MIN_FRAMES = 3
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


def _json_camera(cam_file: Path, width: int, height: int, fps: float) -> Camera:
    """The camera of camera.json, which describes the original (upright, not resized) frames."""
    try:
        d = json.loads(cam_file.read_text())
        cam = Camera(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                     int(d.get("width", width)), int(d.get("height", height)), float(d.get("fps", fps)))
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


def _read_camera(folder: Path | None, video: Path | None, size: tuple[int, int], fps: float,
                 options: InputOptions) -> tuple[Camera, str]:
    """Intrinsics at the original size and where they came from: camera.json > --fx > --fov > default."""
    width, height = size
    cam_file = folder / "camera.json" if folder is not None else None
    if cam_file is not None and cam_file.exists() and not cam_file.is_file():
        raise InputError(f"{cam_file} is not a file; replace it with the camera's JSON file.")
    if cam_file is not None and cam_file.is_file():
        if options.fx is not None or options.fov_deg is not None:
            warnings.warn(f"{cam_file} gives the intrinsics, so --fx/--fov is ignored; remove camera.json to "
                          "use them.", UserWarning, stacklevel=4)
        return _json_camera(cam_file, width, height, fps), "camera.json"
    if options.fx is not None:
        if options.fx > MAX_FOCAL_IN_IMAGE_SIZES * max(width, height):
            raise InputError(f"--fx {options.fx:g} is over {MAX_FOCAL_IN_IMAGE_SIZES:g} times the {width}x{height} "
                             "frames (a field of view under 0.6 degrees); give the focal length in pixels of the "
                             "original video.")
        return Camera(options.fx, options.fx, (width - 1) / 2.0, (height - 1) / 2.0, width, height, fps), "--fx"
    if options.fov_deg is not None:
        return Camera.from_fov(width, height, options.fov_deg, fps), "--fov"
    if cam_file is not None:
        guess = "" if video is not None else f" and {fps:g} fps"
        warnings.warn(f"{cam_file} is missing; assuming a {DEFAULT_HFOV_DEG:.0f} degree horizontal field of "
                      f"view{guess}. Add camera.json with fx, fy, cx, cy, or give --fx (pixels) or --fov "
                      "(degrees), for metric accuracy.", MissingCameraWarning, stacklevel=4)
    else:
        warnings.warn(f"{video} has no camera intrinsics; assuming a {DEFAULT_HFOV_DEG:.0f} degree horizontal "
                      "field of view. Give --fx (pixels) or --fov (degrees), or put the video in a folder as "
                      f"rgb{video.suffix.lower()} beside a camera.json, for metric accuracy.",
                      MissingCameraWarning, stacklevel=4)
    return Camera.from_fov(width, height, DEFAULT_HFOV_DEG, fps), "default"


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


def _input_kind(path: Path) -> Path | None:
    """The folder of a sequence folder, None for a video file; InputError for anything else."""
    if path.is_file():
        if path.suffix.lower() in VIDEO_SUFFIXES:
            return None
        accepted = ", ".join(VIDEO_SUFFIXES[:-1]) + " or " + VIDEO_SUFFIXES[-1]
        raise InputError(f"{path} is a file, not a sequence folder or a video ({accepted}, any case); give the "
                         "folder that holds rgb.mp4 (or rgb/) and camera.json, or a video file with one of these "
                         "extensions.")
    if path.exists() and not path.is_dir():
        raise InputError(f"{path} is a file, not a sequence folder; give the folder that holds rgb.mp4 "
                         "(or rgb/) and camera.json.")
    if not path.is_dir():
        raise InputError(f"Sequence folder {path} does not exist; give the folder that holds "
                         "rgb.mp4 (or rgb/) and camera.json.")
    return path


class SequenceReader:
    """A sequence folder, a folder with only colour frames, or a video file.

    ``reader[t]`` decodes frame t (colour, depth, masks) on demand, at the working size (frames
    larger than ``options.max_size`` are downscaled, and ``camera`` is scaled with them).
    ``original_size`` is (width, height) as stored (upright for a rotated video), which camera.json
    and every image file of the folder must have; ``camera_source`` says where the intrinsics came
    from: "camera.json", "--fx", "--fov" or "default". ``folder`` is None for a bare video file,
    which has no camera.json, depth or masks beside it (frame 0's mask comes from ``--object-mask``).
    ``options=None`` opens as before these options existed: at the stored size, with no overrides
    (`NATIVE`) and no minimum length, for tools that convert or inspect short clips; with options
    (the CLI's path) a clip shorter than `MIN_FRAMES` is refused.
    """

    def __init__(self, path: str | Path, options: InputOptions | None = None):
        self.options = validate_input_options(options if options is not None else NATIVE)
        self._min_frames = MIN_FRAMES if options is not None else 1
        self.path = Path(path)
        self.folder = _input_kind(self.path)
        self.name = self.path.name if self.folder is not None else self.path.stem
        self._video = None
        self._rgb_files: list[Path] | None = None
        self._len, self.original_size, fps = self._open_colour()
        width, height = self.original_size
        camera, self.camera_source = _read_camera(
            self.folder, self._video.path if self._video is not None else None, self.original_size, fps,
            self.options)
        work = working_size(width, height, self.options.max_size)
        self._work = work
        # Camera.crop keeps pixel centres: the full image resampled to the working size.
        self.camera = camera if work == self.original_size else camera.crop((0, 0, width, height), work[::-1])
        self._depth = self._optional_folder("depth", require_all=True)
        self._object_masks = self._optional_folder("masks/object", require_all=False)
        self._human_masks = self._optional_folder("masks/human", require_all=False)
        self._check_headers()
        self._mask0 = self._object_mask_option()
        self._validate_first_frame()

    def _open_colour(self) -> tuple[int, tuple[int, int], float]:
        """(frame count, original (width, height), frames per second of the container or 30)."""
        from cari4d.io.video import DEFAULT_FPS

        if self.folder is None:
            video = self.path
        else:
            video = next((self.folder / n for n in VIDEO_NAMES if (self.folder / n).is_file()), None)
        if video is not None:
            from cari4d.io.video import VideoReader

            self._video = VideoReader(video, max_size=self.options.max_size)
            n_frames, size, fps, source = len(self._video), self._video.original_size, self._video.fps, video
        elif (self.folder / "rgb").is_dir():
            self._rgb_files = _rgb_frames(self.folder / "rgb")
            height, width = read_rgb(self._rgb_files[0]).shape[:2]
            n_frames, size, fps, source = len(self._rgb_files), (width, height), DEFAULT_FPS, self.folder / "rgb"
        else:
            raise InputError(f"{self.path} has no colour frames; add rgb.mp4 or a folder rgb/ with "
                             "000000.png, 000001.png, ...")
        if n_frames < self._min_frames:
            raise InputError(f"{source} has {n_frames} frame(s); the method needs at least {MIN_FRAMES} frames "
                             "to track anything, so give a longer clip.")
        return n_frames, size, fps

    # -- validation -------------------------------------------------------------------------
    def _optional_folder(self, rel: str, require_all: bool) -> dict[int, Path]:
        if self.folder is None:
            return {}
        folder = self.folder / rel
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
        """Every image file is readable as an image of the original size (and depth a 16-bit PNG)."""
        folders = [(self._depth, True), (self._object_masks, False), (self._human_masks, False)]
        if self._rgb_files is not None:
            folders.insert(0, (dict(enumerate(self._rgb_files)), False))
        width, height = self.original_size
        for files, is_depth in folders:
            for path in files.values():
                (w, h), mode, fmt = probe_image(path)
                if (w, h) != (width, height):
                    raise InputError(f"{path} is {w}x{h} but the frames are {width}x{height}; resize it to "
                                     "match (all images share one size).")
                if is_depth:
                    check_depth_header(path, mode, fmt)

    def _check_size(self, arr: np.ndarray, file: Path) -> None:
        width, height = self.original_size
        if arr.shape[:2] != (height, width):
            raise InputError(f"{file} is {arr.shape[1]}x{arr.shape[0]} but the frames are "
                             f"{width}x{height}; resize it to match.")

    def _object_mask_option(self) -> np.ndarray | None:
        """Frame 0's mask from ``options.object_mask`` at the working size (the original or working size)."""
        if self.options.object_mask is None:
            return None
        file = Path(self.options.object_mask)
        if not file.is_file():
            raise InputError(f"--object-mask {file} does not exist or is not a file; give the PNG of the object's "
                             "mask in frame 0 (non-zero = object).")
        mask = read_mask(file)
        sizes = dict.fromkeys([self.original_size, self._work])
        if (mask.shape[1], mask.shape[0]) not in sizes:
            expected = " or ".join(f"{w}x{h}" for w, h in sizes)
            raise InputError(f"--object-mask {file} is {mask.shape[1]}x{mask.shape[0]} but the frames are "
                             f"{expected}; give the mask of frame 0 at the video's size.")
        return resize_to(mask, self._work, nearest=True)

    def _validate_first_frame(self) -> None:
        """A frame-0 mask that was given must mark something. Without one the run's object_masks
        stage starts from --object-box / --object-point or proposes the object itself."""
        if 0 not in self._object_masks and self._mask0 is None:
            return
        frame = self[0]
        if not frame.object_mask.any():
            file = Path(self.options.object_mask) if self._mask0 is not None else self._object_masks[0]
            if read_mask(file).any():
                raise InputError(f"{file} masks so few pixels that none is left at the working size "
                                 f"{self.camera.width}x{self.camera.height}; mask the whole object or raise "
                                 "--max-size.")
            raise InputError(f"{file} is empty; the object must be visible and masked in frame 0.")

    # -- access -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._len

    @property
    def has_depth(self) -> bool:
        return bool(self._depth)

    @property
    def object_mask_frames(self) -> list[int]:
        """The frames with an object mask of their own (a file, or --object-mask for frame 0)."""
        return sorted(set(self._object_masks) | ({0} if self._mask0 is not None else set()))

    @property
    def has_human_masks(self) -> bool:
        return bool(self._human_masks)

    def rgb(self, t: int) -> np.ndarray:
        """(H, W, 3) uint8 colour of frame t at the working size."""
        if self._video is not None:
            return self._video[t]
        rgb = read_rgb(self._rgb_files[t])
        if (rgb.shape[1], rgb.shape[0]) != self.original_size:
            raise InputError(f"Frame {t} of {self.path} is {rgb.shape[1]}x{rgb.shape[0]}, not "
                             f"{self.original_size[0]}x{self.original_size[1]}; all frames must share one size.")
        return resize_to(rgb, self._work, nearest=False)

    def _read(self, files: dict[int, Path], t: int, reader):
        if t not in files:
            return None
        arr = reader(files[t])
        self._check_size(arr, files[t])
        return resize_to(arr, self._work, nearest=True)

    def object_mask(self, t: int) -> np.ndarray | None:
        """(H, W) bool object mask of frame t (None where absent), without decoding the frame."""
        if t == 0 and self._mask0 is not None:
            return self._mask0.copy()
        return self._read(self._object_masks, t, read_mask)

    def human_mask(self, t: int) -> np.ndarray | None:
        return self._read(self._human_masks, t, read_mask)

    def __getitem__(self, t: int) -> Frame:
        if not -self._len <= t < self._len:
            raise IndexError(f"frame {t} out of range for {self._len} frames")
        t = t % self._len
        return LazyFrame(t, loaders={"rgb": lambda: self._checked_rgb(t),
                                     "depth": lambda: self._read(self._depth, t, read_depth),
                                     "object_mask": lambda: self.object_mask(t),
                                     "human_mask": lambda: self.human_mask(t)})

    def _checked_rgb(self, t: int) -> np.ndarray:
        rgb = self.rgb(t)
        if rgb.shape[:2] != self.camera.size:
            raise InputError(f"Frame {t} of {self.path} is {rgb.shape[1]}x{rgb.shape[0]}, not "
                             f"{self.camera.width}x{self.camera.height}; all frames must share one size.")
        return rgb

    def __iter__(self):
        for t in range(self._len):
            yield self[t]

    def ground_truth_path(self) -> Path | None:
        if self.folder is None:
            return None
        p = self.folder / "gt" / "gt.npz"
        return p if p.is_file() else None


def open_sequence(path: str | Path, options: InputOptions | None = None) -> SequenceReader:
    """Open and validate a sequence folder, a folder with only rgb/ (or rgb.mp4), or a video file."""
    return SequenceReader(path, options)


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
