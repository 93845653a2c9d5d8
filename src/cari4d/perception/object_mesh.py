"""The object's mesh type, and the closed shell that the shape backends build from two height
fields over one image grid (the ``rgbd`` and ``silhouette`` backends of `object_shape`)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass
class ObjectMesh:
    """Object mesh in its own frame. ``normalized`` meshes still need a metric scale."""

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    vertex_colors: np.ndarray | None = None  # (V, 3) uint8
    normalized: bool = False
    frame0_pose: np.ndarray | None = None  # (4, 4) object -> camera at frame 0, when known (rgbd backend)

    def scaled(self, scale: float) -> "ObjectMesh":
        """The mesh with vertices multiplied by ``scale`` about the object origin, marked metric."""
        pose = None
        if self.frame0_pose is not None:
            pose = self.frame0_pose.copy()
        return replace(self, vertices=self.vertices * float(scale), normalized=False, frame0_pose=pose)

    @property
    def half_extent(self) -> float:
        """Longest half side of the axis-aligned bounding box."""
        return float((self.vertices.max(0) - self.vertices.min(0)).max() / 2.0)

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, vertex_colors=self.vertex_colors, process=False)


def remove_pinches(cells: np.ndarray) -> np.ndarray:
    """Fill cells until no two cells touch only at a corner (keeps the stitched surface manifold)."""
    cells = cells.copy()
    for _ in range(64):
        a, b, c, d = cells[:-1, :-1], cells[:-1, 1:], cells[1:, :-1], cells[1:, 1:]
        diag1 = a & d & ~b & ~c
        diag2 = b & c & ~a & ~d
        if not (diag1.any() or diag2.any()):
            break
        ii, jj = np.nonzero(diag1 | diag2)
        cells[ii, jj + 1] = True  # fill the upper-right cell of each offending 2x2 block
        cells[ii, jj] = True
    return cells


def closed_shell(cells: np.ndarray, vid: np.ndarray, front: np.ndarray, back: np.ndarray):
    """(vertices, faces) of the front height field's kept ``cells`` (two triangles each, corners
    ``vid``), its mirrored back and the side walls joining them along the boundary."""
    nv = len(front)
    ci, cj = np.nonzero(cells)
    a, b = vid[ci, cj], vid[ci, cj + 1]
    c, d = vid[ci + 1, cj], vid[ci + 1, cj + 1]
    tri_front = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    tri_back = tri_front[:, ::-1] + nv
    # Side walls along the boundary: directed edges of the front that no other front face uses.
    e = np.concatenate([tri_front[:, [0, 1]], tri_front[:, [1, 2]], tri_front[:, [2, 0]]])
    key = np.minimum(e[:, 0], e[:, 1]) * (2 * nv) + np.maximum(e[:, 0], e[:, 1])
    uniq, counts = np.unique(key, return_counts=True)
    boundary = e[np.isin(key, uniq[counts == 1])]
    i0, i1 = boundary[:, 0], boundary[:, 1]
    walls = np.concatenate([np.stack([i1, i0, i0 + nv], 1), np.stack([i1, i0 + nv, i1 + nv], 1)])
    return np.concatenate([front, back]), np.concatenate([tri_front, tri_back, walls])


def image_grid(mask: np.ndarray, grid_cells: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(rows, cols, step): grid lines at pixel centres over ``mask``'s bounding box, its longer side
    split into ``grid_cells`` cells."""
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = ys.min(), ys.max(), xs.min(), xs.max()
    step = max(1, int(np.ceil(max(y1 - y0 + 1, x1 - x0 + 1) / grid_cells)))
    gy = np.arange(y0, y1 + step, step)
    gx = np.arange(x0, x1 + step, step)
    return gy[gy < mask.shape[0]], gx[gx < mask.shape[1]], step


def cell_corners(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(used, vid): the grid points that are a corner of a kept cell, and their vertex numbers."""
    used = np.zeros((cells.shape[0] + 1, cells.shape[1] + 1), bool)
    for di in (0, 1):
        for dj in (0, 1):
            used[di : di + cells.shape[0], dj : dj + cells.shape[1]] |= cells
    vid = -np.ones(used.shape, np.int64)
    vid[used] = np.arange(used.sum())
    return used, vid

