"""Object shape from one silhouette: the ``silhouette`` backend, for RGB alone with no template.

A single mask says nothing about depth, so the unseen dimension is a prior: the silhouette is
*inflated* as if every cross-section were round. For a pixel at distance ``d`` (pixels) from the
mask's boundary, with ``R`` the largest such distance (the mask's inscribed radius), the surface
lies ``sqrt(d (2R - d))`` pixels in front of and behind the silhouette's plane: a disc becomes a
sphere, a bar seen side-on becomes a cylinder (a bottle, a cup, a stick), a rectangle seen
face-on becomes a cylinder whose depth is its shorter side. The two surfaces are sampled on the
same grid as the ``rgbd`` backend and stitched along the silhouette into a closed mesh coloured
from the image (`object_mesh.closed_shell`).

The size is unknown too (a small near object and a large far one cast the same silhouette): the
mesh is returned *normalised* (longest half-extent 1, centred), and the metric scale comes later
from the hands (`cari4d.object.metric_anchor`) or the depth (`cari4d.object.scale_search`).
The object frame's axes are the camera's at the frame the mask belongs to.

What it cannot know: concavities (a bowl's inside), a depth unlike the round prior (a flat book
seen face-on comes out as thick as it is narrow), and parts the hand hides in that frame.
"""

from __future__ import annotations

import numpy as np

from cari4d.core.errors import InputError
from cari4d.core.types import Camera, Frame
from cari4d.perception.object_mesh import ObjectMesh, cell_corners, closed_shell, image_grid, remove_pinches

MIN_MASK_PIXELS = 16  # fewer mask pixels than this do not outline a shape


def _largest_blob(mask: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    lab, n = ndimage.label(mask)
    if n > 1:
        mask = lab == (np.argmax(np.bincount(lab.ravel())[1:]) + 1)
    return ndimage.binary_fill_holes(mask)


def inflation_depth(mask: np.ndarray) -> np.ndarray:
    """(H, W) half-thickness in pixels of the round-section prior, 0 outside ``mask``."""
    from scipy import ndimage

    d = ndimage.distance_transform_edt(mask)
    r = float(d.max())
    return np.sqrt(np.clip(d * (2.0 * r - d), 0.0, None)) * mask


def mesh_from_silhouette(frame: Frame, camera: Camera, grid_cells: int = 48, half_thickness=None) -> ObjectMesh:
    """A closed, normalised mesh inflated from ``frame.object_mask`` (see the module docstring).
    ``half_thickness`` (mask -> (H, W) pixels) replaces the round prior (benchmarks compare others)."""
    import trimesh

    if frame.object_mask is None or np.count_nonzero(frame.object_mask) < MIN_MASK_PIXELS:
        raise InputError(f"The object mask of frame {frame.index} has fewer than {MIN_MASK_PIXELS} pixels, too "
                         "few to outline the object's shape; mark the object (--object-box or --object-mask) in a "
                         "frame where it is clearly visible, or give its mesh with --object-mesh.")
    mask = _largest_blob(np.asarray(frame.object_mask, bool))
    half = (half_thickness or inflation_depth)(mask)
    gy, gx, step = image_grid(mask, grid_cells)
    inside = mask[np.ix_(gy, gx)]
    cells = remove_pinches(inside[:-1, :-1] & inside[:-1, 1:] & inside[1:, :-1] & inside[1:, 1:])
    if cells.sum() < 2:
        raise InputError(f"The object in frame {frame.index} is too small to build a mesh from its mask; mark it in "
                         "a frame where it is larger, raise --max-size, or give --object-mesh.")
    used, vid = cell_corners(cells)
    uu, vv = np.meshgrid(gx, gy)
    # On the plane z = 1 (any depth would do: the mesh is normalised below); the thickness is in
    # pixels, so it converts with the focal length, along the ray through the object's centre.
    plane = np.stack([(uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy, np.ones_like(uu, float)], -1)
    pts = plane[used]
    axis = pts.mean(0) / pts.mean(0)[2]
    h = (half[vv[used], uu[used]] / camera.fx)[:, None]
    h = np.maximum(h, 0.25 * step / camera.fx)  # the rim keeps a sliver of thickness: no zero-area walls
    vertices, faces = closed_shell(cells, vid, pts - h * axis, pts + h * axis)
    shell = trimesh.Trimesh(vertices, faces, process=False)
    trimesh.repair.fix_normals(shell)
    vertices, faces = np.asarray(shell.vertices), np.asarray(shell.faces, np.int64)
    col = np.asarray(frame.rgb)[vv[used], uu[used]][:, :3].astype(np.uint8)
    centre = (vertices.max(0) + vertices.min(0)) / 2.0
    vertices = vertices - centre
    vertices /= np.abs(vertices).max(0).max()
    return ObjectMesh(vertices, faces, np.concatenate([col, col]), normalized=True)
