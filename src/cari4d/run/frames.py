"""The sequence's frames as the stages see them: each frame's depth and masks taken from the
earlier stages' outputs where they made them (`cari4d.run.stages._frames` builds these)."""

from __future__ import annotations

import numpy as np

from cari4d.core.types import Frame


class DepthFrames:
    """The sequence with each frame's depth taken from the depth stage: its estimate when it made
    one (``maps``), the fitted body's depth with the ``body`` source (``body``: a BodyDepth; no
    object depth then), the sequence's own depth/ otherwise."""

    def __init__(self, reader, maps, body=None, no_depth: bool = False, object_masks=None):
        self.reader, self.maps, self.body, self.no_depth = reader, maps, body, no_depth
        self.object_masks = object_masks  # the object_masks stage's ObjectMasks, or None

    def __len__(self):
        return len(self.reader)

    def __getitem__(self, t: int) -> Frame:
        f = self.reader[t]
        if self.maps is not None:
            f.depth = self.maps[t]
        elif self.body is not None:
            f.depth = self.body.depth(t)
        elif self.no_depth:  # the body source ignores a depth/ folder the sequence may have
            f.depth = None
        if self.object_masks is not None and self.object_masks.packed is not None:
            f.object_mask = self.object_masks.mask(t)
        return f


class HumanMaskedFrames(DepthFrames):
    """Frames whose missing human masks are filled from the human estimator's person masks."""

    def __init__(self, reader, maps, person_masks, body=None, no_depth: bool = False, object_masks=None):
        super().__init__(reader, maps, body, no_depth, object_masks)
        self.person_masks = person_masks

    def __getitem__(self, t: int) -> Frame:
        f = super().__getitem__(t)
        if f.human_mask is None and self.person_masks is not None:
            f.human_mask = self.person_masks[t]
        return f


def human_masks(ctx) -> list:
    """Per-frame (H, W) bool human masks (the sequence's own, else the estimator's), None if unknown."""
    if ctx.reader.has_human_masks:
        return [ctx.reader.human_mask(t) for t in range(len(ctx.reader))]
    masks = ctx.outputs["human_observe"].person_mask
    return [None if masks is None else masks[t] for t in range(len(ctx.reader))]


def object_mask_at(ctx, t: int) -> np.ndarray | None:
    """Frame t's object mask: the object_masks stage's, else the sequence's own."""
    masks = ctx.outputs.get("object_masks")
    if masks is not None and masks.packed is not None:
        return masks.mask(t)
    return ctx.reader.object_mask(t)


def object_occluders(ctx, object_masks: list | None = None) -> list:
    """Per frame, where the person may hide the object: the human mask without the object's own
    mask (``object_masks``, else `object_mask_at`; a segmenter's person mask takes in what the
    person holds, and pixels seen as object are not hidden by the person), None where unknown."""
    if object_masks is None:
        object_masks = [object_mask_at(ctx, t) for t in range(len(ctx.reader))]
    return [person if person is None or obj is None else person & ~obj
            for person, obj in zip(human_masks(ctx), object_masks)]
