"""Object shape: a template mesh (normalised or metric), or a closed mesh built from the video.

Backends (``ObjectShapeConfig.backend``):

- ``template``: the user's mesh (obj / ply / glb through trimesh). A normalised mesh has its longest
  axis within [-1, 1] (docs/method.md §1) and touches it: a longest bounding-box half-extent within
  ``normalized_half_extent_tolerance`` of 1 is treated as normalised and needs
  :func:`cari4d.object.scale_search.search_scale`; any other mesh is taken as metric. ``metric``
  (True / False) overrides the guess. (A metric object exactly 2 m long would be mistaken for a
  normalised one: say ``metric=True`` for it.)
- ``rgbd``: no template. Frame 0's masked depth is back-projected into a front height field; the
  unseen back is the front mirrored about a plane at the silhouette's depth or, deeper, at
  ``z_min + thickness_ratio x (smaller lateral extent) / 2`` (a sphere comes out as a sphere, a box seen
  face-on as deep as it is narrow);
  front and back are stitched along the silhouette into a closed (watertight) mesh coloured from the
  image. The object frame is the camera frame of frame 0 shifted to the mesh's bounding-box centre,
  so the frame-0 pose is a pure translation (``ObjectMesh.frame0_pose``).
- ``silhouette``: no template and no depth: the mask inflated with round cross-sections, normalised
  (`cari4d.perception.silhouette_shape`).
- ``hunyuan3d``: Hunyuan3D-2's image-to-3D on the masked object crop, normalised
  (`cari4d.perception.hunyuan3d`; needs hy3dgen and its weights, not run here).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal
from pathlib import Path

import numpy as np

from cari4d.core.errors import InputError
from cari4d.core.types import Camera, Frame
from cari4d.perception.hunyuan3d import Hunyuan3DConfig
from cari4d.perception.object_mesh import ObjectMesh, cell_corners, closed_shell, image_grid, remove_pinches


@dataclass
class ObjectShapeConfig:
    # template: the given mesh; without one, rgbd where there is object depth, else silhouette
    backend: Literal["template", "rgbd", "silhouette", "hunyuan3d"] = "template"
    metric: bool | None = None  # None: decide from the extent; True/False: the user says so
    normalized_half_extent_tolerance: float = 0.05  # docs/method.md §1: normalised = longest axis spans [-1, 1]
    # rgbd backend
    grid_cells: int = 48  # the mask's longer bbox side is split into this many grid cells
    max_depth: float = 3.8  # far plane (docs/method.md §2: 3.8 m lab, 8 m otherwise)
    thickness_ratio: float = 1.0  # assumed depth extent, x the smaller lateral extent (at least)
    depth_jump: float = 0.05  # metres; grid neighbours further apart in depth are not one surface
    erode_px_at_1m: float = 2.0  # boundary erosion radius in px at 1 m; scales as 1/depth (small objects survive)
    hunyuan3d: Hunyuan3DConfig = field(default_factory=Hunyuan3DConfig)  # the hunyuan3d backend


def load_template(path: str | Path) -> ObjectMesh:
    """Read an obj / ply / glb mesh with trimesh (colours from vertex colours or the texture).

    The mesh is not marked normalised here; :func:`build_object_mesh` decides that.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise InputError(f"Object mesh file {path} does not exist.")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as err:  # trimesh raises many types for corrupt files
        raise InputError(f"Could not read the object mesh {path}: {err}.") from err
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"The object mesh {path} contains no triangles.")
    colors = None
    try:
        visual = mesh.visual if mesh.visual.kind == "vertex" else mesh.visual.to_color()
        vc = np.asarray(visual.vertex_colors)
        if vc.shape[0] == len(mesh.vertices):
            colors = vc[:, :3].astype(np.uint8)
    except Exception:  # no usable texture / colours: render grey
        colors = None
    return ObjectMesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), colors)


def _as_object_mesh(template) -> ObjectMesh:
    if isinstance(template, ObjectMesh):
        return replace(template)
    if isinstance(template, (str, Path)):
        return load_template(template)
    if hasattr(template, "vertices") and hasattr(template, "faces"):  # trimesh.Trimesh and friends
        colors = None
        vis = getattr(template, "visual", None)
        if vis is not None and getattr(vis, "kind", None) == "vertex":
            colors = np.asarray(vis.vertex_colors)[:, :3].astype(np.uint8)
        return ObjectMesh(np.asarray(template.vertices, np.float64), np.asarray(template.faces, np.int64), colors)
    if isinstance(template, tuple) and len(template) in (2, 3):
        v, f = template[:2]
        c = template[2] if len(template) == 3 else None
        return ObjectMesh(np.asarray(v, np.float64), np.asarray(f, np.int64), c)
    raise InputError(f"Unsupported object template of type {type(template).__name__}.")


def build_object_mesh(frame0: Frame, camera: Camera, template=None, cfg: ObjectShapeConfig | None = None) -> ObjectMesh:
    """The object's mesh: the template (path, trimesh, ObjectMesh or (V, F[, C])) or one built from frame 0.

    ``cfg.backend == "rgbd"`` (or no template given) builds the mesh from ``frame0.depth`` and
    ``frame0.object_mask``; the result is metric and carries ``frame0_pose``.
    """
    cfg = cfg or ObjectShapeConfig()
    if template is not None and cfg.backend == "template":
        mesh = _as_object_mesh(template)
        if cfg.metric is None:
            mesh.normalized = abs(mesh.half_extent - 1.0) <= cfg.normalized_half_extent_tolerance
        else:
            mesh.normalized = not cfg.metric
        return mesh
    if cfg.backend == "silhouette":
        from cari4d.perception.silhouette_shape import mesh_from_silhouette

        return mesh_from_silhouette(frame0, camera, cfg.grid_cells)
    if cfg.backend == "hunyuan3d":
        from cari4d.perception.hunyuan3d import mesh_from_hunyuan3d

        return mesh_from_hunyuan3d(frame0, camera, cfg.hunyuan3d)
    if cfg.backend not in ("template", "rgbd"):
        raise InputError(f"Unknown object shape backend '{cfg.backend}' (use 'template', 'rgbd', 'silhouette' or "
                         "'hunyuan3d').")
    return mesh_from_rgbd(frame0, camera, cfg)


# ----------------------------------------------------------------------------------------------- rgbd


def _depth_scaled_erosion(mask: np.ndarray, depth: np.ndarray, px_at_1m: float) -> np.ndarray:
    """Erode the valid-depth mask by a radius that shrinks with distance, never to nothing."""
    from scipy import ndimage

    z = float(np.median(depth[mask])) if mask.any() else 1.0
    r = int(round(px_at_1m / max(z, 1e-3)))
    if r <= 0:
        return mask
    out = ndimage.binary_erosion(mask, iterations=r)
    return out if out.sum() >= 0.3 * mask.sum() else mask


def mesh_from_rgbd(frame0: Frame, camera: Camera, cfg: ObjectShapeConfig | None = None) -> ObjectMesh:
    """Watertight mesh from frame 0's masked depth: front height field + mirrored back + side walls."""
    import trimesh
    from scipy import ndimage

    cfg = cfg or ObjectShapeConfig()
    if frame0.depth is None or frame0.object_mask is None:
        raise InputError("The rgbd object shape backend needs depth and an object mask in frame 0; give the "
                         "object's mesh (--object-mesh), or build it from the mask alone with --shape silhouette.")
    depth = np.asarray(frame0.depth, np.float64)
    support = frame0.object_mask.astype(bool) & (depth > 0) & (depth < cfg.max_depth)
    if support.sum() < 16:
        raise InputError("The object mask in frame 0 has too few pixels with valid depth to build a mesh.")
    lab, n = ndimage.label(support)
    if n > 1:  # keep the largest blob: stray mask pixels would become separate shells
        support = lab == (np.argmax(np.bincount(lab.ravel())[1:]) + 1)
    # The outline comes from the mask; depth values only from the eroded interior (no flying pixels).
    valid = _depth_scaled_erosion(support, depth, cfg.erode_px_at_1m)
    gy, gx, _ = image_grid(support, cfg.grid_cells)
    # Grid vertices at pixel centres y0 + i*step; a cell is kept when its corners have valid depth.
    # Fill depth at grid points from the nearest valid pixel (edges of the mask have holes).
    idx = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    filled = depth[idx[0], idx[1]]
    filled = ndimage.median_filter(filled, size=3)
    vmask = support[np.ix_(gy, gx)]
    zf = filled[np.ix_(gy, gx)]
    cells = vmask[:-1, :-1] & vmask[:-1, 1:] & vmask[1:, :-1] & vmask[1:, 1:]
    dz = np.maximum.reduce([np.abs(zf[:-1, :-1] - zf[1:, 1:]), np.abs(zf[:-1, 1:] - zf[1:, :-1])])
    cells &= dz < cfg.depth_jump
    cells = ndimage.binary_fill_holes(cells)
    cells = remove_pinches(cells)
    if cells.sum() < 2:
        raise InputError("The object in frame 0 is too small to build a mesh from depth.")
    lab, n = ndimage.label(cells)
    if n > 1:
        cells = lab == (np.argmax(np.bincount(lab.ravel())[1:]) + 1)

    used, vid = cell_corners(cells)
    uu, vv = np.meshgrid(gx, gy)
    rays = np.stack([(uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy, np.ones_like(uu, float)], -1)
    z_front = zf[used]
    front = rays[used] * z_front[:, None]
    lateral = np.ptp(front[:, :2], axis=0).min()
    # Mirror plane: the silhouette's depth, or deeper where the object is assumed about as deep as
    # its smaller lateral extent (the eroded rim of a round object lies in front of its centre).
    z_mirror = max(np.percentile(z_front, 90), z_front.min() + 0.5 * cfg.thickness_ratio * lateral)
    z_back = np.maximum(2.0 * z_mirror - z_front, z_front + 1e-3)
    # Extrude parallel to the ray through the object's centre (rays through each pixel would fan out
    # and make the back larger than the silhouette).
    axis = front.mean(0) / front.mean(0)[2]
    back = front + (z_back - z_front)[:, None] * axis
    vertices, faces = closed_shell(cells, vid, front, back)

    rgb = np.asarray(frame0.rgb)
    col = rgb[vv[used], uu[used]][:, :3].astype(np.uint8)
    colors = np.concatenate([col, col])
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    trimesh.repair.fix_normals(mesh)
    centre = (vertices.max(0) + vertices.min(0)) / 2.0
    pose = np.eye(4)
    pose[:3, 3] = centre
    return ObjectMesh(np.asarray(mesh.vertices) - centre, np.asarray(mesh.faces, np.int64), colors,
                      normalized=False, frame0_pose=pose)
