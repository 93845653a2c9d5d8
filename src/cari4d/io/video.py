"""Video reading and writing through PyAV, one frame in memory at a time.

`VideoReader` hands out frames as they are meant to be shown and at the working size: a display
rotation stored in the container (phone videos) is applied, in steps of 90 degrees, and frames
larger than ``max_size`` are downscaled, so every consumer (stages, overlays) sees the same frames.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np

from cari4d.core.errors import InputError
from cari4d.io.input_options import resize_to, working_size

DEFAULT_FPS = 30.0
# FFmpeg applies a display rotation within one degree of a right angle as that right angle.
_ROTATION_TOLERANCE_DEG = 1.0


def _open(path: Path):
    import av

    try:
        container = av.open(str(path))
    except Exception as exc:  # PyAV raises one of many FFmpeg error classes
        raise InputError(f"Video {path} cannot be opened ({type(exc).__name__}); it is not a video "
                         "file or is corrupt: re-encode it (e.g. ffmpeg -i in.mp4 -c:v libx264 rgb.mp4) "
                         "or give an image folder rgb/000000.png ...") from None
    if not container.streams.video:
        container.close()
        raise InputError(f"{path} contains no video stream; give a video with frames or an image folder.")
    return container


def stream_fps(stream) -> float:
    """Frames per second of a PyAV video stream: its average rate, else FFmpeg's guess, else 30."""
    for rate in (stream.average_rate, stream.guessed_rate):
        if rate and float(rate) > 0:
            return float(rate)
    return DEFAULT_FPS


def display_rotation(frame, stream) -> float:
    """Counter-clockwise degrees by which a decoded frame must be turned to be shown upright.

    FFmpeg attaches the container's display matrix to every decoded frame (``frame.rotation``,
    counter-clockwise); an old-style ``rotate`` tag (clockwise degrees) is the fallback for
    containers whose matrix FFmpeg does not export.
    """
    rotation = float(getattr(frame, "rotation", 0) or 0)
    if rotation == 0:
        tag = stream.metadata.get("rotate")
        try:
            rotation = -float(tag) if tag else 0.0
        except ValueError:
            rotation = 0.0
    return rotation


def quarter_turns(rotation_deg: float, path: Path) -> int:
    """The number of counter-clockwise quarter turns of a display rotation; InputError if it is none."""
    turns = rotation_deg / 90.0
    if abs(turns - round(turns)) * 90.0 > _ROTATION_TOLERANCE_DEG:
        raise InputError(f"Video {path} is tagged to be shown rotated by {rotation_deg:g} degrees and only "
                         "multiples of 90 degrees can be applied; re-encode it upright, e.g. ffmpeg -i in.mp4 "
                         "-c:v libx264 out.mp4 (FFmpeg applies the tag while re-encoding).")
    return round(turns) % 4


def upright(rgb: np.ndarray, turns: int) -> np.ndarray:
    """``rgb`` turned counter-clockwise by ``turns`` quarter turns, as a contiguous array.

    np.rot90 turns an image counter-clockwise as displayed, the direction of ``frame.rotation``
    (checked against OpenCV's FFmpeg autorotation); the copy keeps strides positive for torch.
    """
    return np.ascontiguousarray(np.rot90(rgb, turns)) if turns % 4 else rgb


class VideoReader:
    """Random access to the frames of a video, decoding forward and keeping a small frame cache.

    Stages mostly read forwards; backward tracking re-reads recent frames, which the cache serves.
    Frames come upright (display rotation applied) and at most ``max_size`` pixels on the long side
    (0: native size). ``original_size`` is the upright (width, height) before resizing, ``width`` and
    ``height`` the size of the frames handed out, ``rotation`` the counter-clockwise degrees applied.
    """

    def __init__(self, path: str | Path, cache_frames: int = 48, max_size: int = 0):
        self.path = Path(path)
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_frames = cache_frames
        self._max_size = max_size
        self._container = None
        self._iter = None
        self._next = 0
        self._len = self._count_frames()

    def _count_frames(self) -> int:
        container = _open(self.path)
        n = 0
        try:
            stream = container.streams.video[0]
            self.fps = stream_fps(stream)
            self._coded_size = (stream.codec_context.width, stream.codec_context.height)
            # Count decodable frames: container metadata is unreliable for truncated files.
            for frame in container.decode(stream):
                if n == 0:
                    self._coded_size = (frame.width, frame.height)
                    self._set_geometry(display_rotation(frame, stream))
                n += 1
        except InputError:
            raise
        except Exception as exc:
            raise InputError(f"Video {self.path} is truncated or corrupt after frame {n} "
                             f"({type(exc).__name__}); re-encode or re-export it.") from None
        finally:
            container.close()
        if n == 0:
            raise InputError(f"Video {self.path} has no decodable frames; re-export it.")
        return n

    def _set_geometry(self, rotation_deg: float) -> None:
        self._turns = quarter_turns(rotation_deg, self.path)
        self.rotation = 90 * self._turns
        w, h = self._coded_size
        self.original_size = (h, w) if self._turns % 2 else (w, h)
        self.width, self.height = working_size(*self.original_size, self._max_size)

    def __len__(self) -> int:
        return self._len

    def _restart(self) -> None:
        self.close()
        self._container = _open(self.path)
        self._iter = self._container.decode(self._container.streams.video[0])
        self._next = 0

    def _working_frame(self, frame) -> np.ndarray:
        rgb = frame.to_ndarray(format="rgb24")
        if (rgb.shape[1], rgb.shape[0]) != self._coded_size:
            # Resizing would silently stretch a frame of another size into place.
            raise InputError(f"Frame {self._next} of {self.path} is {rgb.shape[1]}x{rgb.shape[0]}, not "
                             f"{self._coded_size[0]}x{self._coded_size[1]}; all frames must share one size "
                             "(re-encode the video at one resolution).")
        return resize_to(upright(rgb, self._turns), (self.width, self.height), nearest=False)

    def __getitem__(self, t: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame t, upright and at the working size."""
        if not 0 <= t < self._len:
            raise IndexError(t)
        if t in self._cache:
            self._cache.move_to_end(t)
            return self._cache[t]
        if self._iter is None or t < self._next:
            self._restart()
        while self._next <= t:
            try:
                frame = next(self._iter)
            except Exception as exc:
                raise InputError(f"Video {self.path} stopped decoding at frame {self._next} "
                                 f"({type(exc).__name__}); re-encode it.") from None
            self._cache[self._next] = self._working_frame(frame)
            if len(self._cache) > self._cache_frames:
                self._cache.popitem(last=False)
            self._next += 1
        return self._cache[t]

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
        self._container, self._iter = None, None

    def __del__(self):
        self.close()


class VideoWriter:
    """H.264 (yuv420p) mp4 writer; frames are (H, W, 3) uint8 RGB with even sizes."""

    def __init__(self, path: str | Path, fps: float = 30.0, crf: int = 18, preset: str = "medium"):
        import av

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._container = av.open(str(self.path), mode="w")
        self._fps = fps
        self._crf = crf
        self._preset = preset  # libx264's speed / size trade-off
        self._stream = None

    def write(self, rgb: np.ndarray) -> None:
        import av

        h, w = rgb.shape[:2]
        if self._stream is None:
            from fractions import Fraction

            self._stream = self._container.add_stream("libx264", rate=Fraction(self._fps).limit_denominator(1001))
            self._stream.width, self._stream.height = w - w % 2, h - h % 2
            self._stream.pix_fmt = "yuv420p"
            self._stream.options = {"crf": str(self._crf), "preset": self._preset}
        import cv2

        # OpenCV's BT.601 conversion is libswscale's to within 0.1 of a grey level on average, and
        # takes a fifth of the encoder's CPU time less (measured on overlay frames).
        yuv = cv2.cvtColor(np.ascontiguousarray(rgb[: h - h % 2, : w - w % 2]), cv2.COLOR_RGB2YUV_I420)
        frame = av.VideoFrame.from_ndarray(yuv, format="yuv420p")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)

    def close(self) -> None:
        if self._stream is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
        self._container.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
