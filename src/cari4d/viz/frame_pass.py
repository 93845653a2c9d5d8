"""One pass over the input frames for every per-frame output (overlay.mp4, recording.rrd).

Each input frame is decoded once and handed to every sink: the overlay and the recording used to
decode the same PNGs twice (~8 ms a frame at 640 x 480). The track may come in consecutive pieces
(a long video's windows, run/stitch.py), each in memory only while it is drawn.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from contextlib import ExitStack
from typing import Protocol

from cari4d.core.types import Frame, HOITrack
from cari4d.viz._common import input_frame, input_rgb


class FrameSink(Protocol):
    """An output written frame by frame. ``needs_masks`` / ``needs_depth``: what it reads of a
    Frame beyond the colour. Used as a context manager: leaving it without an exception finishes
    the file, with one removes what was written."""

    needs_masks: bool
    needs_depth: bool

    def start_piece(self, track: HOITrack) -> None:
        """The next piece of the track (the first one before any frame)."""

    def frame(self, i: int, frame: Frame | None, shared: "PerFrame") -> None:
        """Frame ``i`` of the current piece; ``frame`` is its input (None without a reader);
        ``shared`` holds what the sinks compute of this frame for one another."""

    def __enter__(self): ...

    def __exit__(self, *exc) -> None: ...


class PerFrame(dict):
    """What more than one sink needs of a frame (e.g. the body's vertex normals), computed once."""

    def get_or(self, key: str, make: Callable[[], object]):
        if key not in self:
            self[key] = make()
        return self[key]


def body_normals(shared: PerFrame, track: HOITrack, i: int):
    """Frame ``i``'s body vertex normals (V, 3), computed once for every sink of the frame."""
    from cari4d.geometry.render import vertex_normals

    return shared.get_or("body_normals", lambda: vertex_normals(track.human.vertices[i], track.human.faces))


def _input(reader, t: int, masks: bool, depth: bool) -> Frame | None:
    if reader is None:
        return None
    if masks or depth:
        return input_frame(reader, t, depth)
    return Frame(index=t, rgb=input_rgb(reader, t))


def draw_frames(chunks: Iterable[HOITrack], reader, sinks: list[FrameSink], stride: int = 1,
                progress: Callable[[int], None] | None = None) -> int:
    """Feed frames 0, stride, 2 stride, ... of the whole track (positions counted across pieces) to
    every sink; ``progress(done)`` after each frame. Returns the number of frames drawn."""
    stride = max(1, int(stride))
    masks = any(s.needs_masks for s in sinks)
    depth = any(s.needs_depth for s in sinks)
    done = seen = 0
    with ExitStack() as stack:
        for sink in sinks:
            stack.enter_context(sink)
        for track in chunks:
            for sink in sinks:
                sink.start_piece(track)
            for i in range((-seen) % stride, track.num_frames, stride):
                frame, shared = _input(reader, int(track.frames[i]), masks, depth), PerFrame()
                for sink in sinks:
                    sink.frame(i, frame, shared)
                done += 1
                if progress is not None:
                    progress(done)
            seen += track.num_frames
    return done
