"""The body refitted to the aligned depth (docs/method.md §3): anny has no uniform-scale parameter,
so after the depth alignment the shape, pose and translation are refitted, to the human-mask
depth points (point-to-plane against a body vertex subset, plus the depth at each visible vertex's
own pixel, with a pelvis-only turn; `refit_to_depth`) or only to the aligned joints
(`refit_to_joints`). ``cfg`` is the `HumanAlignmentConfig` of `cari4d.human.alignment`.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cari4d.core.types import Camera
from cari4d.human.depth_points import downscaled_camera, points_and_normals, voxel_ids


def surface_vertex_subset(body_model, n: int, seed: int = 0) -> np.ndarray:
    """About ``n`` distinct vertex indices spread uniformly over the zero-pose surface (one vertex
    of each of n area-weighted sample faces)."""
    import torch

    from cari4d.geometry.sampling import sample_surface

    with torch.no_grad():
        v = body_model.forward(body_model.zero_params(1), vertices=True).vertices[0].cpu().numpy()
    faces = np.asarray(body_model.faces)
    _, face_idx, _ = sample_surface(v.astype(np.float64), faces, n, seed=seed)
    return np.unique(faces[face_idx, 0])


def refit_points(frames, camera: Camera, cfg, T: int, known: dict | None = None) -> np.ndarray:
    """(T, refit_points, 7) observed depth points: x, y, z, normal (3), weight (0 = padding);
    ``known`` {t: (points, normals) or None} saves reading those frames again."""
    rng = np.random.default_rng(cfg.seed)
    out = np.zeros((T, cfg.refit_points, 7))
    known = known or {}
    for t in range(T):
        pn = known[t] if t in known else points_and_normals(frames[t], camera, cfg.mask_erode, cfg.refit_normal_step)
        if pn is None or len(pn[0]) < cfg.min_points:
            continue
        pts, nrm = pn
        # One point per voxel (the first), so that near body parts do not dominate.
        inv, _ = voxel_ids(pts, cfg.voxel)
        _, first = np.unique(inv, return_index=True)
        if len(first) > cfg.refit_points:
            first = rng.choice(first, cfg.refit_points, replace=False)
        k = len(first)
        out[t, :k, :3], out[t, :k, 3:6], out[t, :k, 6] = pts[first], nrm[first], 1.0
    return out


def projective_maps(frames, camera: Camera, cfg, T: int) -> dict:
    """Depth and human mask of every frame at 1/refit_map_downscale of the image size, for the
    projective term of the refit.

    Returns {"camera": the downscaled camera, "depth" (T, h*w) (0: no depth), "mask" (T, h*w)
    bool (human mask with depth), "has" (T,) bool}."""
    k = max(cfg.refit_map_downscale, 1)
    cam = downscaled_camera(camera, k)
    h, w = cam.height, cam.width
    depth, mask, has = np.zeros((T, h * w), np.float32), np.zeros((T, h * w), bool), np.zeros(T, bool)
    for t in range(T):
        f = frames[t]
        if f.depth is None or f.human_mask is None:
            continue
        m = np.asarray(f.human_mask, bool)[: h * k: k, : w * k: k][:h, :w]
        if not m.any():
            continue
        d = np.asarray(f.depth, np.float32)[: h * k: k, : w * k: k][:h, :w]
        depth[t], mask[t], has[t] = d.reshape(-1), (m & (d > 0)).reshape(-1), True
    return {"camera": cam, "depth": depth, "mask": mask, "has": has}


def _projective_loss(V, maps: dict, vis, cfg):
    """Mean Geman-McClure of z - depth(pixel of the vertex) over the body vertices V (T, M, 3)
    that were visible (vis (T, M) bool) and project onto the human mask. The depth at the pixel
    is a constant (its image gradient at depth edges would be meaningless): the term moves the
    vertices in depth; their image is held by the 2D term and the nearest-neighbour depth term."""
    import torch

    cam = maps["camera"]
    h, w = cam.height, cam.width
    uv = cam.project(V)
    z = V[..., 2]
    with torch.no_grad():
        ui, vi = uv[..., 0].round().long(), uv[..., 1].round().long()
        inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & maps["has"][:, None]
        idx = (vi.clamp(0, h - 1) * w + ui.clamp(0, w - 1))
        D = torch.gather(maps["depth"], 1, idx)
        on_mask = torch.gather(maps["mask"], 1, idx) & inside
        obs = on_mask & vis & (D > 0)
    r2 = (z - D) ** 2
    return ((r2 / (r2 + cfg.refit_proj_sigma ** 2)) * obs).sum() / obs.sum().clamp(min=1)


def _nearest_vertices(q: np.ndarray, w: np.ndarray, V: np.ndarray) -> np.ndarray:
    """(T, N) index of the nearest of the vertices V[t] (T, M, 3) to each point q[t] (T, N, 3)
    with weight w > 0 (0 for padding). A k-d tree per frame: ~5x cheaper than a dense
    (T, N, M) distance matrix and its argmin here."""
    from scipy.spatial import cKDTree

    nn = np.zeros(q.shape[:2], np.int64)
    for t in range(len(q)):
        k = w[t] > 0
        if k.any():
            nn[t, k] = cKDTree(V[t]).query(q[t, k])[1]
    return nn


def refit_to_depth(params, body_model, target_joints: np.ndarray, obs_points: np.ndarray, camera: Camera,
                   cfg, vidx: np.ndarray | None = None, maps: dict | None = None,
                   vis: np.ndarray | None = None):
    """Refit shape, pose and translation to the depth points, keeping the fit's image.

    L = w_depth * mean GM(|q - nn_body(q)|) over observed points q (obs_points (T, N, 7): point,
        normal, weight) against the body vertices ``vidx`` (Geman-McClure, scale sigma)
      + w_proj * mean GM(z_v - depth(pixel of v)) over those vertices visible in ``vis`` (T, M)
        and on the human mask of ``maps`` (``_projective_maps``; None: no such term)
      + w_2d |proj(J) - proj(J_target)|^2 (px^2) + w_joints |J - J_target|^2 + w_acc |acc(J)|^2
      + pose prior (to the input pose) + knee/elbow limits + shape prior; target_joints (T, J, 3)
    are the scaled fitted joints. The nearest neighbours are recomputed every ``refit_nn_every``
    steps. With ``refit_pelvis_lr_scale`` > 0 a pelvis-only turn (``_PelvisTurn``) is optimised
    too and folded into the returned pose. Returns (params, mean joint distance to target_joints
    in metres).
    """
    import torch

    from cari4d.human.fit import HumanFitConfig, _clamp_shape, cosine_lr
    from cari4d.human.priors import hinge_axes, hinge_limit_loss, shape_prior

    p = params.clone()
    dev, dt = p.transl.device, p.transl.dtype
    names = ["global_orient", "body_pose", "transl", "shape"]
    p.requires_grad_(names)
    leaves = [getattr(p, n) for n in names]
    _, bounds = shape_prior(body_model, HumanFitConfig())
    tgt = torch.as_tensor(target_joints, dtype=dt, device=dev)
    tgt_uv = camera.project(tgt)
    q = torch.as_tensor(obs_points[..., :3], dtype=dt, device=dev)
    qn = torch.as_tensor(obs_points[..., 3:6], dtype=dt, device=dev)
    qw = torch.as_tensor(obs_points[..., 6], dtype=dt, device=dev)
    q_np, w_np = obs_points[..., :3], obs_points[..., 6]
    if vidx is None:
        vidx = surface_vertex_subset(body_model, cfg.refit_vertices, cfg.seed)
    if maps is not None:
        maps = {k: (torch.as_tensor(v, device=dev) if isinstance(v, np.ndarray) else v) for k, v in maps.items()}
        maps["depth"] = maps["depth"].to(dt)
        vis_t = torch.as_tensor(vis, device=dev)
    shape0, pose0 = p.shape.detach().clone(), p.body_pose.detach().clone()
    with torch.no_grad():
        zero = body_model.forward(body_model.zero_params(1).to(device=dev, dtype=dt), vertices=False).joints[0]
    hinges = [(b, torch.as_tensor(a, dtype=dt, device=dev), torch.as_tensor(d, dtype=dt, device=dev), m)
              for b, a, d, m in hinge_axes(body_model, zero.cpu().numpy())]
    sig2 = cfg.refit_depth_sigma ** 2
    opt, base, turn = _refit_optimizer(p, body_model, leaves, cfg)
    for step in range(cfg.refit_iters):
        for g, lr in zip(opt.param_groups, base):
            g["lr"] = cosine_lr(step, cfg.refit_iters, lr)
        opt.zero_grad(set_to_none=True)
        out = body_model.forward(p if turn is None else turn.apply(p), vertices=vidx)
        J, V = out.joints, out.vertices
        if step % max(cfg.refit_nn_every, 1) == 0:
            nn = torch.as_tensor(_nearest_vertices(q_np, w_np, V.detach().cpu().numpy()), device=dev)
        r = q - torch.gather(V, 1, nn[..., None].expand(-1, -1, 3))
        # Point-to-plane (the observed surface's normal): a sparse vertex subset must not pull
        # the body smaller to bring more vertices near the points; a little point-to-point
        # keeps the correspondence from sliding off.
        d2 = (r * qn).sum(-1) ** 2 + cfg.refit_point_to_point * (r ** 2).sum(-1)
        loss = cfg.refit_w_depth * ((d2 / (d2 + sig2)) * qw).sum() / qw.sum().clamp(min=1.0)
        if maps is not None:
            loss = loss + cfg.refit_w_proj * _projective_loss(V, maps, vis_t, cfg)
        loss = loss + cfg.refit_w_2d * ((camera.project(J) - tgt_uv) ** 2).sum(-1).mean()
        loss = loss + cfg.refit_w_joints * ((J - tgt) ** 2).sum(-1).mean()
        if J.shape[0] >= 3:
            loss = loss + cfg.refit_w_acc * ((J[2:] - 2 * J[1:-1] + J[:-2]) ** 2).sum(-1).mean()
        loss = loss + cfg.refit_w_shape * ((p.shape - shape0) ** 2).sum() \
            + 1e-3 * ((p.body_pose - pose0) ** 2).sum(-1).mean()
        if hinges:
            loss = loss + cfg.refit_w_limit * hinge_limit_loss(p.body_pose, hinges, 0.05, 1.0, 0.05)
        loss.backward()
        opt.step()
        _clamp_shape(p, body_model, bounds)
    p = p.detach() if turn is None else turn.apply(p).detach()
    with torch.no_grad():
        err = float((body_model.forward(p, vertices=False).joints - tgt).norm(dim=-1).mean())
    return p, err


def _refit_optimizer(p, body_model, leaves, cfg):
    """(Adam, its groups' base learning rates, the pelvis turn or None) of the depth refit;
    ``leaves``: global_orient, body_pose, transl, shape."""
    import torch

    # The whole-body orientation and position are what the depth fixes most; they move faster.
    base = [cfg.refit_lr * cfg.refit_global_lr_scale, cfg.refit_lr]
    groups = [{"params": leaves[:1] + leaves[2:3], "lr": base[0]}, {"params": leaves[1:2] + leaves[3:], "lr": base[1]}]
    turn = None
    if cfg.refit_pelvis_lr_scale > 0 and any(n in body_model.pose_joint_names for n in _ROOT_SPINE):
        turn = _PelvisTurn(p, body_model)
    if turn is not None:
        base.append(cfg.refit_lr * cfg.refit_pelvis_lr_scale)
        groups.append({"params": [turn.delta], "lr": base[-1]})
    return torch.optim.Adam(groups), base, turn


_ROOT_SPINE = ("spine05", "spine1")  # the spine bone under the root: anny, SMPL(-H)


class _PelvisTurn:
    """A per-frame rotation ``delta`` of the pelvis alone: the root turns by R(delta) (in its own
    frame) and the first spine bone by R(delta)^-1, so the chest keeps its orientation (its
    position moves by the turn of the short root -> spine offset). Gradient descent on the root
    orientation turns the whole body; this lets the depth turn the hips and legs under a
    fixed upper body (a torso twist that the landmarks put in the pelvis)."""

    def __init__(self, p, body_model):
        import torch

        self.delta = torch.zeros_like(p.global_orient, requires_grad=True)
        names = body_model.pose_joint_names
        self.spine = next(names.index(n) for n in _ROOT_SPINE if n in names)

    def apply(self, p):
        import roma
        import torch

        go = roma.rotvec_composition([p.global_orient, self.delta])
        sp = roma.rotvec_composition([-self.delta, p.body_pose[:, self.spine]])
        pose = torch.cat([p.body_pose[:, :self.spine], sp[:, None], p.body_pose[:, self.spine + 1:]], 1)
        return replace(p, global_orient=go, body_pose=pose)


def refit_to_joints(params, body_model, target_joints: np.ndarray, cfg):
    """Refit shape, pose and translation so that the body's joints match ``target_joints`` (T, J, 3).

    Returns (params, mean joint error in metres).
    """
    import torch

    from cari4d.human.fit import _clamp_shape, cosine_lr

    p = params.clone()
    names = ["global_orient", "body_pose", "transl", "shape"]
    p.requires_grad_(names)
    leaves = [getattr(p, n) for n in names]
    tgt = torch.as_tensor(target_joints, dtype=p.transl.dtype, device=p.transl.device)
    shape0 = p.shape.detach().clone()
    pose0 = p.body_pose.detach().clone()
    opt = torch.optim.Adam(leaves, lr=cfg.refit_lr)
    for step in range(cfg.refit_iters):
        for g in opt.param_groups:
            g["lr"] = cosine_lr(step, cfg.refit_iters, cfg.refit_lr)
        opt.zero_grad(set_to_none=True)
        J = body_model.forward(p, vertices=False).joints
        loss = ((J - tgt) ** 2).sum(-1).mean() * 1e4 + cfg.refit_w_shape * ((p.shape - shape0) ** 2).sum() \
            + 1e-3 * ((p.body_pose - pose0) ** 2).sum(-1).mean()
        loss.backward()
        opt.step()
        _clamp_shape(p, body_model)
    p = p.detach()
    with torch.no_grad():
        err = float((body_model.forward(p, vertices=False).joints - tgt).norm(dim=-1).mean())
    return p, err
