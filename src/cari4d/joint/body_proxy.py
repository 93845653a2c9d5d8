"""The body as the joint optimisation sees it: its joints through the fast kinematics, and the
shapes that stand for its volume (the capsule-and-sphere SDF proxy of the penetration term, the
hand skin points of the hand-penetration term), fitted once to the rest mesh before the loop.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np


def make_joint_function(body_model, params, cfg):
    """``(fn, fast)``: fn (BodyParams of a window) -> joints (W, J, 3), through
    `cari4d.body.anny_fast.AnnyJointsFast` (returned as ``fast``, else None) when it applies (anny,
    fixed shape, checked against the model), else the model's joints-only path."""
    from cari4d.body.anny_fast import checked_fast_joints

    def generic(p):
        return body_model.forward(p, vertices=False).joints

    if not cfg.fast_kinematics or cfg.optimize_shape:
        return generic, None
    fn, fast = checked_fast_joints(body_model, params)
    return (generic, None) if fn is None else (fn, fast)


def joint_parents(body_model) -> np.ndarray:
    """(J,) parent joint of each joint, -1 for roots and for surface keypoints. Uses the model's
    ``joint_parents`` if it has one, anny's bone tree otherwise, else a minimum spanning tree of
    the rest joints (a guess)."""
    J = len(body_model.joint_names)
    par = getattr(body_model, "joint_parents", None)
    if par is not None:
        return np.asarray(par)
    m = getattr(body_model, "_m", None)
    if m is not None and hasattr(m, "bone_parents"):
        bp = np.asarray(list(m.bone_parents))
        return np.concatenate([bp, -np.ones(J - len(bp), int)])
    import torch
    from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree
    from scipy.spatial.distance import cdist

    with torch.no_grad():
        j = body_model.forward(body_model.zero_params(1), vertices=False).joints[0].cpu().numpy()
    mst = minimum_spanning_tree(cdist(j, j) + 1e-9)
    _, pred = breadth_first_order(mst + mst.T, 0, directed=False)
    return np.where(pred < 0, -1, pred)


def hand_joints(body_model, parents: np.ndarray, sides=("left", "right")) -> set[int]:
    """Wrist joints and all their descendants."""
    out = set()
    for side in sides:
        out.add(int(body_model.hand_point_indices(side)[0]))
    changed = True
    while changed:
        changed = False
        for j, p in enumerate(parents):
            if p in out and j not in out:
                out.add(j)
                changed = True
    return out


def rest_mesh(body_model, shape) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3), joints (J, 3)) float64 of the body with ``shape`` (1, S) at the zero pose."""
    import torch

    with torch.no_grad():
        p = body_model.zero_params(1)
        out = body_model.forward(replace(p, shape=shape[:1].detach().to(p.shape)), vertices=True)
    return out.vertices[0].double().cpu().numpy(), out.joints[0].double().cpu().numpy()


def attach_hand_skin(body_model, shape, fast, n_per_hand: int) -> np.ndarray | None:
    """Attach ``n_per_hand`` vertices of each hand's skin to the fast kinematics (rigidly, to
    their dominant bone); (2, n) attached-point indices (left, right), or None without the
    skinning weights. Spread by farthest-point sampling over the rest mesh, deterministically."""
    if fast is None or not hasattr(body_model, "_weights") or n_per_hand <= 0:
        return None
    V, _ = rest_mesh(body_model, shape)
    dominant = body_model._weights.argmax(1).cpu().numpy()
    parents = joint_parents(body_model)
    out = []
    for side in ("left", "right"):
        cand = np.nonzero(np.isin(dominant, sorted(hand_joints(body_model, parents, (side,)))))[0]
        pick = [int(cand[0])]
        d = np.linalg.norm(V[cand] - V[pick[0]], axis=1)
        for _ in range(min(n_per_hand, len(cand)) - 1):
            pick.append(int(cand[int(d.argmax())]))
            d = np.minimum(d, np.linalg.norm(V[cand] - V[pick[-1]], axis=1))
        out.append(fast.attach_points(V[pick], dominant[pick]))
    n = min(len(o) for o in out)
    return np.stack([o[:n] for o in out])


def hand_skin_depth(body_model, shape, hand_idx: np.ndarray) -> np.ndarray:
    """(H, P) depth (m) of each hand contact point under the skin: its distance to the nearest
    vertex of the rest mesh of the body with ``shape`` (1, S). Fingertip keypoints lie on the
    skin (~0); finger joints sit about a finger radius deep."""
    from scipy.spatial import cKDTree

    V, J = rest_mesh(body_model, shape)
    depth, _ = cKDTree(V).query(J[np.asarray(hand_idx)].reshape(-1, 3))
    return depth.reshape(np.shape(hand_idx))


def fit_body_proxy(body_model, shape, fast=None, exclude_hands: bool = True, radius_scale: float = 1.0,
                   inscribe_quantile: float = 0.05, sphere_tol: float = 0.004,
                   sphere_radii=(0.03, 0.02, 0.012), sphere_spacing: float = 0.02):
    """Body SDF proxy fitted to the rest mesh of the body with ``shape`` (1, S).

    Tapered capsules on the bone segments, inscribed (`fit_capsules` with ``inscribe_quantile``),
    fitted on all segments so that hand vertices do not inflate the forearm; hand segments are
    dropped afterwards when ``exclude_hands``. Where the
    capsules fall short of the mesh by more than ``sphere_tol`` (the flat chest, back, belly and
    buttocks) and the fast anny kinematics are available (``fast``), spheres tucked under the
    surface (centre = vertex - r normal, the largest r of ``sphere_radii`` that stays inside)
    are added on a ``sphere_spacing`` grid and attached to the vertex's dominant bone; they
    appear as extra "joints" after the model's joints (degenerate segments start = end).
    """
    import torch
    import trimesh

    from cari4d.geometry.mesh_query import signed_distance
    from cari4d.joint.penetration import CapsuleProxy, capsule_sdf, fit_capsules, skeleton_segments

    V, J = rest_mesh(body_model, shape)
    parents = joint_parents(body_model)
    start, end = skeleton_segments(J, parents)
    proxy = fit_capsules(V, J, start, end, radius_scale=radius_scale, inscribe_quantile=inscribe_quantile)
    hand = hand_joints(body_model, parents) if exclude_hands else set()
    keep = np.array([int(s) not in hand for s in proxy.start])
    proxy = CapsuleProxy(proxy.start[keep], proxy.end[keep], proxy.r0[keep], proxy.r1[keep], proxy.fit_rmse)
    if fast is None or not hasattr(body_model, "_weights"):
        return proxy
    dominant = body_model._weights.argmax(1).cpu().numpy()
    on_hand = np.isin(dominant, sorted(hand))
    sdf_caps = capsule_sdf(torch.as_tensor(V[None], dtype=torch.float32),
                           torch.as_tensor(J[None], dtype=torch.float32), proxy)[0].numpy()
    cand = np.nonzero((sdf_caps > sphere_tol) & ~on_hand)[0]
    if len(cand) == 0:
        return proxy
    _, first = np.unique(np.floor(V[cand] / sphere_spacing).astype(np.int64), axis=0, return_index=True)
    cand = cand[np.sort(first)]
    normals = np.asarray(trimesh.Trimesh(V, body_model.faces, process=False).vertex_normals)
    radius = np.zeros(len(cand))
    centre = V[cand].copy()
    for r in sorted(sphere_radii):  # keep the largest radius whose sphere stays inside the body
        c = V[cand] - r * normals[cand]
        ok = signed_distance(c, V, body_model.faces) < -0.8 * r
        radius[ok], centre[ok] = r, c[ok]
    sel = radius > 0
    if not sel.any():
        return proxy
    ids = len(body_model.joint_names) + fast.attach_points(centre[sel], dominant[cand[sel]])
    return CapsuleProxy(np.concatenate([proxy.start, ids]), np.concatenate([proxy.end, ids]),
                        np.concatenate([proxy.r0, radius[sel]]), np.concatenate([proxy.r1, radius[sel]]),
                        proxy.fit_rmse)
