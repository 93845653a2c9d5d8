"""Video reading and writing through PyAV, one frame in memory at a time."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np

from cari4d.core.errors import InputError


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


class VideoReader:
    """Random access to the frames of a video, decoding forward and keeping a small frame cache.

    Stages mostly read forwards; backward tracking re-reads recent frames, which the cache serves.
    """

    def __init__(self, path: str | Path, cache_frames: int = 48):
        self.path = Path(path)
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_frames = cache_frames
        self._container = None
        self._iter = None
        self._next = 0
        self._len = self._count_frames()

    def _count_frames(self) -> int:
        container = _open(self.path)
        try:
            stream = container.streams.video[0]
            self.fps = float(stream.average_rate) if stream.average_rate else 30.0
            self.width, self.height = stream.codec_context.width, stream.codec_context.height
            # Count decodable frames: container metadata is unreliable for truncated files.
            n = 0
            for _ in container.decode(stream):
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

    def __len__(self) -> int:
        return self._len

    def _restart(self) -> None:
        self.close()
        self._container = _open(self.path)
        self._iter = self._container.decode(self._container.streams.video[0])
        self._next = 0

    def __getitem__(self, t: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame t."""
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
            rgb = frame.to_ndarray(format="rgb24")
            self._cache[self._next] = rgb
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

    def __init__(self, path: str | Path, fps: float = 30.0, crf: int = 18):
        import av

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._container = av.open(str(self.path), mode="w")
        self._fps = fps
        self._crf = crf
        self._stream = None

    def write(self, rgb: np.ndarray) -> None:
        import av

        h, w = rgb.shape[:2]
        if self._stream is None:
            from fractions import Fraction

            self._stream = self._container.add_stream("libx264", rate=Fraction(self._fps).limit_denominator(1001))
            self._stream.width, self._stream.height = w - w % 2, h - h % 2
            self._stream.pix_fmt = "yuv420p"
            self._stream.options = {"crf": str(self._crf)}
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb[: h - h % 2, : w - w % 2]), format="rgb24")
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
