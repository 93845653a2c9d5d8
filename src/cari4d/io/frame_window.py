"""A window of a sequence: frames ``start .. stop-1`` of a `SequenceReader`, numbered from 0.

A long video is reconstructed window by window (run/windows.py); each window's stages see a reader
like any other. ``start_mask`` is the object's mask at the window's first frame when the sequence
has none there (the previous window's tracked mask), so that the window's object masks start
where the previous window's left off; a mask of the sequence's own wins over it.
"""

from __future__ import annotations

import functools

import numpy as np

from cari4d.core.types import Frame, LazyFrame


class FrameWindow:
    def __init__(self, reader, start: int, stop: int, start_mask: np.ndarray | None = None):
        if not 0 <= start < stop <= len(reader):
            raise ValueError(f"window {start}..{stop} outside the sequence's {len(reader)} frames")
        self.reader, self.start, self.stop = reader, int(start), int(stop)
        self._start_mask = None if start_mask is None else np.asarray(start_mask, bool)
        own = set(reader.object_mask_frames)
        self._own = [t - self.start for t in sorted(own) if self.start <= t < self.stop]
        if self._start_mask is not None and self.start in own:
            self._start_mask = None

    # the attributes the stages and outputs read, as the whole sequence has them
    path = property(lambda self: self.reader.path)
    name = property(lambda self: self.reader.name)
    folder = property(lambda self: self.reader.folder)
    camera = property(lambda self: self.reader.camera)
    camera_source = property(lambda self: self.reader.camera_source)
    original_size = property(lambda self: self.reader.original_size)
    options = property(lambda self: self.reader.options)
    has_depth = property(lambda self: self.reader.has_depth)
    has_human_masks = property(lambda self: self.reader.has_human_masks)

    def __len__(self) -> int:
        return self.stop - self.start

    def _global(self, t: int) -> int:
        if not -len(self) <= t < len(self):
            raise IndexError(f"frame {t} out of range for {len(self)} frames")
        return self.start + t % len(self)

    @property
    def object_mask_frames(self) -> list[int]:
        return sorted(set(self._own) | ({0} if self._start_mask is not None else set()))

    def rgb(self, t: int) -> np.ndarray:
        return self.reader.rgb(self._global(t))

    def object_mask(self, t: int) -> np.ndarray | None:
        if t % len(self) == 0 and self._start_mask is not None:
            return self._start_mask.copy()
        return self.reader.object_mask(self._global(t))

    def human_mask(self, t: int) -> np.ndarray | None:
        return self.reader.human_mask(self._global(t))

    def __getitem__(self, t: int) -> Frame:
        frame = self.reader[self._global(t)]
        local = t % len(self)
        # lazy as the reader's frames: a window's stages decode only what they read
        loaders = {name: functools.partial(getattr, frame, name)
                   for name in ("rgb", "depth", "object_mask", "human_mask")}
        if local == 0 and self._start_mask is not None:
            loaders["object_mask"] = self._start_mask.copy
        return LazyFrame(local, loaders=loaders)

    def __iter__(self):
        for t in range(len(self)):
            yield self[t]

    def ground_truth_path(self):
        """None: the ground truth covers the whole sequence; the stitched result is evaluated."""
        return None
