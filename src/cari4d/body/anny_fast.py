"""Exact joints of `cari4d.body.anny_model.AnnyBody` for a fixed shape, about 3x cheaper than the
model's joints-only forward with backward: a kinematic chain over the posed bones only.

Used by every optimisation that holds the shape (the human fit's first stage, the joint
optimisation). It reads anny internals, so `checked_fast_joints` compares it with the model's own
forward on a perturbed probe and returns nothing when they disagree (the caller then uses the
forward): an anny update can only make it slower, never wrong.
"""

from __future__ import annotations

import warnings

import numpy as np


def _anny_rest(m, shape, keypoint_vertices):
    """Rest bone orientations (B, 3, 3), heads (B, 3) and keypoint rest vertices (K, 3) of anny
    model ``m`` for phenotype ``shape`` (1, S), float64 (anny's cached-orientation rest model)."""
    import roma
    import torch

    empty = shape.new_zeros(1, 0)
    coeffs = m._get_phenotype_blendshape_coefficients(shape, empty, empty)
    heads = m.template_bone_heads[None] + torch.einsum("nk,kbd->nbd", coeffs, m.bone_heads_blendshapes)
    M = m.bone_template_orientation_matrices[None] + torch.einsum("nk,kbij->nbij", coeffs, m.bone_orientation_blendshapes)
    R = roma.special_procrustes(M)
    if m.rest_orientation_refiner is not None:
        R = m.rest_orientation_refiner(R, heads)
    if m.root_identity_orientation:
        R = torch.cat([torch.eye(3, dtype=R.dtype, device=R.device).expand_as(R[:, :1]), R[:, 1:]], 1)
    idx = torch.as_tensor(np.asarray(keypoint_vertices), device=shape.device)
    kp = m.template_vertices[idx][None] + torch.einsum("nk,kvd->nvd", coeffs, m.blendshapes[:, idx])
    return R[0].double(), heads[0].double(), kp[0].double()


class AnnyJointsFast:
    """Exact joints of `cari4d.body.anny_model.AnnyBody` for a fixed shape, with a kinematic chain
    over the posed bones only.

    Bones without a pose parameter have an identity delta, so each bone's world pose is the pose
    of its nearest posed ancestor times a constant transform; the chain then has 51 bones in ~10
    levels instead of 104, and the 27 surface keypoints are blended from all bone transforms in one
    matmul. Depends on AnnyBody internals (checked against its forward by `make_joint_function`).
    """

    def __init__(self, bm, shape):
        import torch

        m = bm._m
        dev, dt = bm.device, bm.dtype
        with torch.no_grad():
            R, h, kp_rest = _anny_rest(m, shape[:1].to(device=dev, dtype=dt), bm._keypoint_vertices)
        B = R.shape[0]
        parents = [int(p) for p in m.bone_parents]
        U = R if m.reference_bone_orientations is None else m.reference_bone_orientations.double()
        par = torch.tensor([0] + parents[1:])
        A = U @ R.transpose(-1, -2)
        A[0] = torch.eye(3, dtype=A.dtype)
        q = (A[par] @ (h - h[par])[..., None])[..., 0]  # reference head offsets
        Upt = U[par].transpose(-1, -2)
        # K_c = [U_p^T D_c U_c | U_p^T q_c]; with D_c = I it is constant.
        K_R, K_t = Upt @ U, (Upt @ q[..., None])[..., 0]
        pose_bones = bm._pose_bones.cpu().numpy().tolist()
        hand_bones = bm._hand_bones.cpu().numpy().reshape(-1).tolist()
        posed = pose_bones + hand_bones
        slot = {b: i for i, b in enumerate(posed)}
        # E_b: world pose of b relative to its nearest posed ancestor-or-self (root = slot -1).
        E_R = torch.zeros(B, 3, 3, dtype=torch.float64)
        E_t = torch.zeros(B, 3, dtype=torch.float64)
        anchor = [-1] * B
        for b in range(B):  # depth order: anny lists parents before children
            if b == 0:
                E_R[0], E_t[0] = torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
                continue
            p = parents[b]
            if b in slot:
                anchor[b] = slot[b]
                E_R[b], E_t[b] = torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
            else:
                anchor[b] = anchor[p]
                E_R[b] = E_R[p] @ K_R[b]
                E_t[b] = E_R[p] @ K_t[b] + E_t[p]
        # Posed bone c: W_c = W_a E_p [U_p^T | U_p^T q_c] [D_c U_c | 0], a = anchor of its parent.
        G_R = torch.stack([E_R[parents[c]] @ Upt[c] for c in posed])
        G_t = torch.stack([E_R[parents[c]] @ Upt[c] @ q[c] + E_t[parents[c]] for c in posed])
        c_anchor = [anchor[parents[c]] for c in posed]
        depth = []
        for i, c in enumerate(posed):
            depth.append(0 if c_anchor[i] < 0 else depth[c_anchor[i]] + 1)
        assert all(c_anchor[i] < 0 or depth[c_anchor[i]] < depth[i] for i in range(len(posed)))
        self.levels = [np.nonzero(np.asarray(depth) == d)[0] for d in range(max(depth) + 1)]
        cast = lambda x: x.to(device=dev, dtype=dt)  # noqa: E731
        self.U_posed = cast(U[posed])
        self.G_R, self.G_t = cast(G_R), cast(G_t)
        self.c_anchor = c_anchor
        # Computation order: root first (position 0), then level by level.
        pos = {-1: 0}
        for lv in self.levels:
            for i in lv:
                pos[i] = len(pos)
        self._lv_idx = [torch.as_tensor(lv, device=dev) for lv in self.levels]
        self._lv_anchor_pos = [torch.as_tensor([pos[c_anchor[i]] for i in lv], device=dev) for lv in self.levels]
        self._slot_pos = torch.as_tensor([0] + [pos[i] for i in range(len(posed))], device=dev)
        slot_of = torch.tensor(anchor) + 1  # anchor slot per bone, 0 = root
        # Bone heads: head_b = W_a E_t[b] + w_a (the rotation part of E is not needed).
        self.head_slot = slot_of.to(dev)
        self.head_off = cast(E_t)
        # Keypoints by linear blend skinning, regrouped by anchor slot: with T_b = W_a E_b P_b^-1,
        # v_k = sum_a W_aR u_ka + s_ka w_a, u_ka = sum_{b in a} w_kb (E_b P_b^-1 v_k)_{rot+trans}.
        wk = bm._weights[torch.as_tensor(bm._keypoint_vertices, device=dev)].double().cpu()  # (27, B)
        CR = E_R @ R.transpose(-1, -2)  # E_b P_b^-1 rotation
        Ct = E_t - (CR @ h[..., None])[..., 0]
        local = (CR[None] @ kp_rest[:, None, :, None])[..., 0] + Ct[None]  # (27, B, 3)
        n_slots = len(posed) + 1
        u = torch.zeros(len(kp_rest), n_slots, 3, dtype=torch.float64)
        sk = torch.zeros(len(kp_rest), n_slots, dtype=torch.float64)
        u.index_add_(1, slot_of, wk[..., None] * local)
        sk.index_add_(1, slot_of, wk)
        self.kp_u, self.kp_s = cast(u), cast(sk)
        self.R_canon = bm._R_canon
        self.n_body, self.n_hand = len(pose_bones), len(hand_bones)
        self.dtype, self.device = dt, dev

        self.att_slot = torch.zeros(0, dtype=torch.long, device=dev)
        self.att_u = torch.zeros(0, 3, dtype=dt, device=dev)

    def _slots(self, body_pose, hand_pose):
        """World poses (anny frame, before the global motion) of the root and the posed bones:
        (W, slots, 3, 3), (W, slots, 3); slot 0 = root."""
        import roma
        import torch

        W = body_pose.shape[0]
        rv = body_pose.to(self.dtype) @ self.R_canon
        if hand_pose is not None:
            rv = torch.cat([rv, hand_pose.to(self.dtype).reshape(W, -1, 3) @ self.R_canon], 1)
        else:
            rv = torch.cat([rv, rv.new_zeros(W, self.n_hand, 3)], 1)
        L_R = roma.rotvec_to_rotmat(rv) @ self.U_posed  # (W, P, 3, 3)
        # One batched product per depth level; the bones computed so far are kept concatenated
        # in computation order so that each level gathers its anchors with one index.
        allR = torch.eye(3, dtype=self.dtype, device=self.device).expand(W, 1, 3, 3)
        allt = torch.zeros(W, 1, 3, dtype=self.dtype, device=self.device)
        for idx, anc in zip(self._lv_idx, self._lv_anchor_pos):
            aR, at = allR.index_select(1, anc), allt.index_select(1, anc)
            R_ = aR @ (self.G_R[idx] @ L_R.index_select(1, idx))
            t_ = (aR @ self.G_t[idx][..., None])[..., 0] + at
            allR, allt = torch.cat([allR, R_], 1), torch.cat([allt, t_], 1)
        PR, Pt = allR.index_select(1, self._slot_pos), allt.index_select(1, self._slot_pos)
        return PR, Pt

    def attach_points(self, points, bones) -> np.ndarray:
        """Attach extra points rigidly to bones; they are appended to the joints from then on.

        points (S, 3) camera-frame positions at the zero pose (zero global_orient and transl);
        bones (S,) bone index each follows (its posed ancestor-or-self carries it). Returns the
        points' indices among all attached points (for `attached_at`); earlier ones are kept.
        """
        import torch

        z = torch.zeros(1, self.n_body, 3, dtype=self.dtype, device=self.device)
        with torch.no_grad():
            PR, Pt = self._slots(z, None)
        slot = self.head_slot[torch.as_tensor(bones, device=self.device)]
        p = torch.as_tensor(points, dtype=self.dtype, device=self.device) @ self.R_canon  # R^T x, row form
        u = (PR[0, slot].transpose(-1, -2) @ (p - Pt[0, slot])[..., None])[..., 0]
        start = len(self.att_slot)
        self.att_slot, self.att_u = torch.cat([self.att_slot, slot]), torch.cat([self.att_u, u])
        return np.arange(start, start + len(slot))

    def state(self, global_orient, body_pose, hand_pose, transl):
        """Per-frame bone frames of a window: (slot rotations (W, slots, 3, 3), slot origins
        (W, slots, 3), global rotation (W, 3, 3), transl (W, 3)); the input of `joints` and
        `attached_at`, so a step can pose only the attached points it needs."""
        import roma

        PR, Pt = self._slots(body_pose, hand_pose)
        G = roma.rotvec_to_rotmat(global_orient.to(self.dtype)) @ self.R_canon
        return PR, Pt, G, transl.to(self.dtype)

    def joints(self, state, attached: bool = True):
        """Joints (W, 131 [+ S attached points], 3) camera frame from `state`."""
        import torch

        PR, Pt, G, tr = state
        heads = (PR.index_select(1, self.head_slot) @ self.head_off[..., None])[..., 0] \
            + Pt.index_select(1, self.head_slot)
        kp = torch.einsum("wapq,kaq->wkp", PR, self.kp_u) + torch.einsum("ka,wap->wkp", self.kp_s, Pt)
        parts = [heads, kp]
        if attached and len(self.att_slot):
            parts.append((PR.index_select(1, self.att_slot) @ self.att_u[..., None])[..., 0]
                         + Pt.index_select(1, self.att_slot))
        joints = torch.cat(parts, 1)
        return (G[:, None] @ joints[..., None])[..., 0] + tr[:, None]

    def attached_at(self, state, t, a):
        """Camera-frame positions (M, 3) of attached points a (M,) in window frames t (M,)."""
        from cari4d.geometry.gather import take, take2

        PR, Pt, G, tr = state
        slot = take(self.att_slot, a)
        x = (take2(PR, t, slot) @ take(self.att_u, a)[..., None])[..., 0] + take2(Pt, t, slot)
        return (take(G, t) @ x[..., None])[..., 0] + take(tr, t)

    def __call__(self, global_orient, body_pose, hand_pose, transl):
        """(W, 3), (W, 21, 3), (W, 2, 15, 3) | None, (W, 3) -> joints (W, 131 + S, 3) camera frame
        (S attached points last)."""
        return self.joints(self.state(global_orient, body_pose, hand_pose, transl))


def checked_fast_joints(body_model, params):
    """``(fn, fast)`` for ``params``' (constant) shape: fn (BodyParams of some frames) -> joints
    (W, J, 3) through `AnnyJointsFast` (``fast``), when the model is anny and the two agree to
    0.1 mm on a perturbed probe of ``params``; else ``(None, None)``."""
    import torch

    if getattr(body_model, "name", "") != "anny":
        return None, None
    try:
        fast = AnnyJointsFast(body_model, params.shape.detach())
    except (AttributeError, KeyError, AssertionError, IndexError, RuntimeError) as exc:
        warnings.warn(f"fast anny kinematics unavailable ({exc}); using the model's joints path")
        return None, None

    def fn(p):
        return fast(p.global_orient, p.body_pose, p.hand_pose, p.transl)

    with torch.no_grad():
        probe = params.frames(slice(0, min(4, params.num_frames))).detach().clone()
        g = torch.Generator().manual_seed(0)  # a fixed probe: no draw from the caller's random stream
        probe.body_pose = probe.body_pose + 0.3 * torch.randn(probe.body_pose.shape, generator=g).to(probe.body_pose)
        err = (fn(probe) - body_model.forward(probe, vertices=False).joints).abs().max().item()
    if err > 1e-4:
        warnings.warn(f"fast anny kinematics disagree with the model by {err:.2e} m; using the model's joints path")
        return None, None
    return fn, fast
