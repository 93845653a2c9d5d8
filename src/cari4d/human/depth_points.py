"""Point clouds of the human depth alignment: the human mask's depth pixels back-projected (with
normals), voxel centroids, translation ICP, and which body points the camera sees (a z-buffer of
the rendered body).
"""

from __future__ import annotations

import numpy as np

from cari4d.core.types import Camera, Frame


def voxel_down(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N, 3) -> one point (the centroid) per occupied voxel, in lexicographic voxel order."""
    if len(points) == 0 or voxel <= 0:
        return points
    inv, n = voxel_ids(points, voxel)
    counts = np.bincount(inv, minlength=n)
    out = np.stack([np.bincount(inv, weights=points[:, i], minlength=n) for i in range(3)], -1)
    return out / counts[:, None]


def voxel_ids(points: np.ndarray, voxel: float) -> tuple[np.ndarray, int]:
    """(N,) voxel id of each point (ids sorted like the voxels' integer coordinates) and the
    number of voxels. One int64 key per point: a 1-D unique is ~10x faster than unique(axis=0)."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(0)
    dims = keys.max(0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    uniq, inv = np.unique(flat, return_inverse=True)
    return inv.reshape(-1), len(uniq)


def icp_translation(src: np.ndarray, dst_tree, iterations, max_dists, t0=None, tol: float = 1e-5) -> np.ndarray:
    """Translation t minimising |src + t - nn(dst)| by point-to-point ICP (trimmed by distance).

    src (N, 3) are the observed depth points, dst_tree a cKDTree of body points; returns the
    translation to apply to the *body* (i.e. minus the shift of the observations).
    """
    t = np.zeros(3) if t0 is None else np.asarray(t0, float).copy()
    for iters, dmax in zip(iterations, max_dists):
        for _ in range(iters):
            d, j = dst_tree.query(src - t, distance_upper_bound=dmax)
            ok = np.isfinite(d)
            if ok.sum() < 10:
                break
            step = np.mean(src[ok] - t - dst_tree.data[j[ok]], axis=0)
            t = t + step
            if np.linalg.norm(step) < tol:
                break
    return t


def mask_crop(frame: Frame, pad: int):
    """(mask, depth, row offset, column offset) of the human mask's bounding box grown by ``pad``
    pixels (mask = human mask with valid depth); None without depth, mask or mask pixels."""
    if frame.depth is None or frame.human_mask is None:
        return None
    m = frame.human_mask.astype(bool) & (frame.depth > 0)
    rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    if len(rows) == 0:
        return None
    H, W = m.shape
    r0, r1 = max(rows[0] - pad, 0), min(rows[-1] + pad + 1, H)
    c0, c1 = max(cols[0] - pad, 0), min(cols[-1] + pad + 1, W)
    return m[r0:r1, c0:c1], np.asarray(frame.depth[r0:r1, c0:c1], np.float64), r0, c0


def backproject_crop(camera: Camera, depth: np.ndarray, r0: int, c0: int) -> np.ndarray:
    """(h, w) depth of the crop starting at pixel (r0, c0) -> (h, w, 3) camera-frame points (float64)."""
    h, w = depth.shape
    return camera.crop((c0, r0, c0 + w, r0 + h), (h, w)).pixel_rays() * depth[..., None]


def depth_points(frame: Frame, camera: Camera, erode: int) -> np.ndarray | None:
    crop = mask_crop(frame, erode + 1)
    if crop is None:
        return None if frame.depth is None or frame.human_mask is None else np.zeros((0, 3))
    m, depth, r0, c0 = crop
    if erode > 0:
        from scipy.ndimage import binary_erosion

        m = binary_erosion(m, iterations=erode)
    return backproject_crop(camera, depth, r0, c0)[m]


def zbuffer(vertices: np.ndarray, faces: np.ndarray, camera: Camera, downscale: int = 1):
    """(camera at 1/downscale of the image size, depth map of the body rendered with it)."""
    from cari4d.geometry.render import MeshInstance, render

    cam = downscaled_camera(camera, downscale)
    return cam, render(cam, [MeshInstance(vertices, faces)], maps=("depth",)).depth[0]


def downscaled_camera(camera: Camera, downscale: int) -> Camera:
    if downscale <= 1:
        return camera
    return camera.crop((0, 0, camera.width, camera.height),
                       (max(camera.height // downscale, 1), max(camera.width // downscale, 1)))


def visible_in(points: np.ndarray, cam: Camera, depth: np.ndarray, tol: float) -> np.ndarray:
    """(N,) bool: points not behind the z-buffer ``depth`` of camera ``cam`` by more than tol."""
    uv = np.rint(cam.project(points)).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    u, v = uv[:, 0].clip(0, cam.width - 1), uv[:, 1].clip(0, cam.height - 1)
    zbuf = depth[v, u]
    return inside & (zbuf > 0) & (points[:, 2] <= zbuf + tol)


def visible(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, camera: Camera, tol: float,
             downscale: int = 1) -> np.ndarray:
    """(N,) bool: body points not hidden by the body itself (z-buffer of the body rendered at
    1/downscale of the image size)."""
    cam, depth = zbuffer(vertices, faces, camera, downscale)
    return visible_in(points, cam, depth, tol)


def icp_subset(obs: np.ndarray, n: int, seed: int) -> np.ndarray:
    """At most ``n`` of the (voxelised) observed points, a fixed random subset."""
    if n <= 0 or len(obs) <= n:
        return obs
    return obs[np.random.default_rng(seed).choice(len(obs), n, replace=False)]


def points_and_normals(frame: Frame, camera: Camera, erode: int, step: int):
    """Human-mask depth points (N, 3) with unit normals (N, 3) facing the camera, from central
    differences ``step`` pixels wide on the back-projected depth map (pixels whose neighbours
    are all on the person); None without depth or mask pixels."""
    crop = mask_crop(frame, max(erode, step) + 1)
    if crop is None:
        return None
    from scipy.ndimage import binary_erosion

    m, depth, r0, c0 = crop
    xyz = backproject_crop(camera, np.where(m, depth, 0.0), r0, c0)
    m = binary_erosion(m, iterations=max(erode, step))
    # The eroded pixels' neighbours +-step away lie inside the crop: no wrap-around of roll.
    du = np.roll(xyz, -step, 1) - np.roll(xyz, step, 1)
    dv = np.roll(xyz, -step, 0) - np.roll(xyz, step, 0)
    n = np.cross(du[m], dv[m])
    p = xyz[m]
    n /= np.linalg.norm(n, axis=-1, keepdims=True).clip(min=1e-12)
    n *= -np.sign((n * p).sum(-1, keepdims=True) + 1e-12)  # towards the camera
    return p, n
