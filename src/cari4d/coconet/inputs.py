"""The two input branches of CoCoNet for one frame, shared by training and inference.

Channels of each (8, S, S) branch: RGB in [0, 1] (3), xyz centred on the human translation and
scaled by 2 / body diameter (3), human mask, object mask. The crop is the square box around the
human and object masks enlarged by ``margin`` (docs/method.md §4: 1.1).
"""

from __future__ import annotations

import numpy as np

from cari4d.geometry.render import MeshInstance, render
from cari4d.perception.object_pose import sample_into_roi
from cari4d.core.types import Camera


def square_roi(masks: list[np.ndarray | None], margin: float = 1.1, min_side: float = 32.0):
    """Square (x0, y0, x1, y1) around the union of the given (H, W) masks; None if all are empty."""
    union = None
    for m in masks:
        if m is not None and m.any():
            union = m.copy() if union is None else union | m
    if union is None:
        return None
    ys, xs = np.nonzero(union)
    cx, cy = (xs.min() + xs.max() + 1) / 2.0, (ys.min() + ys.max() + 1) / 2.0
    side = max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1, min_side) * margin
    return (cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2)


def roi_from_points(camera: Camera, points: np.ndarray, margin: float = 1.1, min_side: float = 32.0):
    """Square ROI around the projection of (N, 3) camera-frame points (when no mask is available)."""
    uv = camera.project(points[points[:, 2] > 1e-3])
    lo, hi = uv.min(0), uv.max(0) + 1
    c = (lo + hi) / 2
    side = max(float((hi - lo).max()), min_side) * margin
    return (c[0] - side / 2, c[1] - side / 2, c[0] + side / 2, c[1] + side / 2)


def normalise_xyz(xyz: np.ndarray, valid: np.ndarray, centre: np.ndarray, diameter: float) -> np.ndarray:
    """(S, S, 3) camera-frame points -> centred, scaled by 2 / diameter, 0 where invalid."""
    out = (xyz - centre) * (2.0 / diameter)
    return np.where(valid[..., None], out, 0.0).astype(np.float32)


def _stack(rgb01, xyz, hmask, omask) -> np.ndarray:
    return np.concatenate([rgb01, xyz, hmask[..., None], omask[..., None]], -1).transpose(2, 0, 1).astype(np.float32)


def observed_input(camera: Camera, roi, size: int, rgb: np.ndarray, depth: np.ndarray | None,
                   human_mask: np.ndarray | None, object_mask: np.ndarray | None,
                   centre: np.ndarray, diameter: float) -> np.ndarray:
    """(8, S, S) observed branch: masked RGB, xyz from depth, masks (missing masks are all zero)."""
    zeros = np.zeros(camera.size, bool)
    hm = sample_into_roi(human_mask if human_mask is not None else zeros, roi, size, False)
    om = sample_into_roi(object_mask if object_mask is not None else zeros, roi, size, False)
    fg = hm | om
    rgb01 = sample_into_roi(rgb, roi, size, 0).astype(np.float32) / 255.0 * fg[..., None]
    if depth is not None:
        crop = camera.crop(roi, (size, size))
        d = sample_into_roi(depth, roi, size, 0.0).astype(np.float32)
        xyz = crop.backproject(d)
        xyz = normalise_xyz(xyz, fg & (d > 0), centre, diameter)
    else:
        xyz = np.zeros((size, size, 3), np.float32)
    return _stack(rgb01, xyz, hm.astype(np.float32), om.astype(np.float32))


def rendered_input(camera: Camera, roi, size: int, body_vertices: np.ndarray, body_faces: np.ndarray,
                   body_colors: np.ndarray, object_vertices: np.ndarray, object_faces: np.ndarray,
                   centre: np.ndarray, diameter: float) -> np.ndarray:
    """(8, S, S) rendered branch at the current poses (camera-frame vertices), mutual occlusion."""
    crop = camera.crop(roi, (size, size))
    grey = np.full((len(object_vertices), 3), 200, np.uint8)
    out = render(crop, [MeshInstance(body_vertices, body_faces, body_colors),
                        MeshInstance(object_vertices, object_faces, grey)])
    hm, om = out.instance[0] == 0, out.instance[0] == 1
    xyz = normalise_xyz(out.xyz[0], hm | om, centre, diameter)
    return _stack(out.rgb[0].astype(np.float32) / 255.0, xyz, hm.astype(np.float32), om.astype(np.float32))
