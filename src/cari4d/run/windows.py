"""Long videos in windows: memory bounded by the window's length, not the video's.

A video longer than ``windows.frames`` is cut into windows of that many frames that overlap by
``windows.overlap`` (docs/long_videos.md). Each window is a run of its own in ``OUT/windows/NNN``
(its stage cache, result.npz, run.json, scene.glb, recording.rrd and report.html), so an
interrupted video resumes window by window. The first window builds the object's metric mesh and
the body's shape; every later window starts from what the one before it handed on (`Carry`): that
mesh (no new shape or scale search), the object's pose and mask at the window's first frame (the
object keeps its rotation across the cut) and the body shape. The windows' results are
cross-faded over each overlap and streamed into ``OUT/result.npz`` and one ``OUT/overlay.mp4``
(run/stitch.py).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace

import numpy as np

from cari4d.core.errors import InputError


@dataclass
class WindowConfig:
    # Peak memory grows ~2 MB per frame of a window at 640 x 480 (1.5 GB at 300 frames, 3.5 GB at
    # 1 200, docs/results.md): 900 frames keep a run under ~3 GB; 0 runs any length in one piece.
    frames: int = 900
    # Frames two windows share: the later one settles (its tracks and temporal filters start
    # there) and the result fades from one to the other over them.
    overlap: int = 30


def windowed(cfg, n_frames: int) -> bool:
    return 0 < cfg.windows.frames < n_frames


def plan_windows(n_frames: int, frames: int, overlap: int) -> list[tuple[int, int]]:
    """(start, stop) of each window: ``frames`` long, each starting ``frames - overlap`` after the
    one before; a last window shorter than twice the overlap is merged into the one before it."""
    if frames <= 0 or n_frames <= frames:
        return [(0, n_frames)]
    if not 0 <= overlap < frames // 2:
        raise InputError(f"windows.overlap {overlap} must be at least 0 and under half of windows.frames "
                         f"({frames}); set --set windows.overlap=30.")
    step = frames - overlap
    out = [(s, min(s + frames, n_frames)) for s in range(0, n_frames - overlap, step)]
    if len(out) > 1 and out[-1][1] - out[-1][0] < 2 * overlap:
        out[-2:] = [(out[-2][0], n_frames)]
    return out


@dataclass
class Carry:
    """What a window hands the next one, at the next one's first frame."""

    mesh: object  # ObjectMesh, metric: the first window's
    pose: np.ndarray  # (4, 4) the object's pose
    mask: np.ndarray | None  # (H, W) bool the object's tracked mask (None: the sequence masks it)
    shape: dict  # the body shape by name: the first window's fit

    def digest(self) -> str:
        h = hashlib.sha256()
        for a in (self.mesh.vertices, self.mesh.faces, self.pose, self.mask if self.mask is not None else []):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update(repr(sorted(self.shape.items())).encode())
        return h.hexdigest()[:16]


def carry_from(ctx, local: int, shape: dict) -> Carry:
    """The carry at frame ``local`` of the window run in ``ctx``."""
    masks = ctx.outputs["object_masks"]
    mesh = replace(ctx.outputs["object_metric"].mesh, frame0_pose=None, normalized=False)
    return Carry(mesh, np.asarray(ctx.outputs["joint_opt"].object_pose[local], np.float64),
                 masks.mask(local) if masks.packed is not None else None, shape)


def body_shape(ctx) -> dict:
    """The window's fitted body shape by name (what the later windows' fits start from and keep)."""
    values = np.asarray(ctx.outputs["human_fit"].params["shape"], np.float64).reshape(-1, len(ctx.body.shape_names))
    return {n: float(v) for n, v in zip(ctx.body.shape_names, values[0])}


def window_config(cfg, carry: Carry | None):
    """The first window runs the configuration as given; later ones start from the carried mask
    (no prompt, no --object-mask) and keep the carried body shape."""
    if carry is None:
        return cfg
    inp = replace(cfg.input, object_mask=None, object_box=None, object_point=None, object_frame=0)
    fit = replace(cfg.human_fit, shape_init=dict(carry.shape), fit_shape=False)
    return replace(cfg, input=inp, human_fit=fit)


def check_prompt_frame(cfg, plan: list[tuple[int, int]]) -> None:
    """A prompt must lie in the first window, before the frames it shares with the second."""
    if len(plan) > 1 and cfg.input.object_frame >= plan[1][0]:
        raise InputError(f"--object-frame {cfg.input.object_frame} lies beyond the first window of this long video "
                         f"(frames 0..{plan[1][0] - 1}); prompt an earlier frame, or raise --set windows.frames.")
