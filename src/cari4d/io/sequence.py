"""Sequence folders (layout in docs/formats.md): validated on open, frames decoded lazily."""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from cari4d.errors import InputError
from cari4d.io.images import (
    list_images, read_depth, read_mask, read_rgb, write_depth, write_mask, write_png,
)
from cari4d.types import Camera, Frame, HOITrack

DEFAULT_HFOV_DEG = 60.0
VIDEO_NAMES = ("rgb.mp4", "rgb.mov", "rgb.avi", "rgb.mkv")


class MissingCameraWarning(UserWarning):
    """camera.json is absent and intrinsics were guessed."""


def _indexed_images(folder: Path) -> dict[int, Path]:
    """Frame index -> file, from names like 000012.png."""
    out: dict[int, Path] = {}
    for p in list_images(folder):
        try:
            out[int(p.stem)] = p
        except ValueError:
            raise InputError(f"{p} is not named by its frame index; name frames 000000.png, 000001.png, ...") from None
    return out


def _read_camera(path: Path, width: int, height: int) -> Camera:
    cam_file = path / "camera.json"
    if not cam_file.is_file():
        warnings.warn(f"{cam_file} is missing; assuming a {DEFAULT_HFOV_DEG:.0f} degree horizontal field of "
                      "view and 30 fps. Add camera.json with fx, fy, cx, cy for metric accuracy.",
                      MissingCameraWarning, stacklevel=3)
        return Camera.from_fov(width, height, DEFAULT_HFOV_DEG)
    try:
        d = json.loads(cam_file.read_text())
        cam = Camera(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                     int(d.get("width", width)), int(d.get("height", height)), float(d.get("fps", 30.0)))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{cam_file} is invalid ({type(exc).__name__}: {exc}); it must be JSON with "
                         'numbers "fx", "fy", "cx", "cy" and optionally "width", "height", "fps".') from None
    if (cam.width, cam.height) != (width, height):
        raise InputError(f"{cam_file} says {cam.width}x{cam.height} but the frames are {width}x{height}; "
                         "fix width/height in camera.json (or rescale the intrinsics with the frames).")
    return cam


class SequenceReader:
    """A sequence folder. ``reader[t]`` decodes frame t (colour, depth, masks) on demand."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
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
            self._rgb_files = list_images(self.path / "rgb")
            if not self._rgb_files:
                raise InputError(f"{self.path / 'rgb'} holds no .png/.jpg frames; add the colour frames.")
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
        self._validate_first_frame()

    # -- validation -------------------------------------------------------------------------
    def _optional_folder(self, rel: str, require_all: bool) -> dict[int, Path]:
        folder = self.path / rel
        if not folder.is_dir():
            return {}
        files = _indexed_images(folder)
        if require_all and files and len(files) != self._len:
            raise InputError(f"{folder} has {len(files)} images but the video has {self._len} frames; "
                             f"give one {rel} image per frame (or remove {rel}/).")
        extra = [i for i in files if not 0 <= i < self._len]
        if extra:
            raise InputError(f"{folder} has frame index {extra[0]} but the video has only {self._len} "
                             "frames (0..T-1); the files do not belong to this video.")
        return files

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
