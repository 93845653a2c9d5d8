"""The ``anny`` body backend (Apache-2.0, assets in the wheel): compact axis-angle pose, phenotype shape.

Anny's own frame is z up, the body facing -y, its left on +x. We rotate it once by
``R_CANON = Rot_x(+90 deg)`` (anny (x, y, z) -> camera (x, -z, y)) so that the zero pose stands upright
in the OpenCV camera frame facing the camera; see ``cari4d.body.base`` and docs/body.md.

Three forward paths share one kinematic chain (no per-bone Python loop):
    ``vertices=True``   skin all 13 718 vertices;
    ``vertices=idx``    skin only ``idx`` (penetration points, mask samples), same numbers as the full path;
    ``vertices=False``  bone heads + the 27 surface keypoints (mediapipe face/feet points, finger tips,
                        palm centres): 27 skinned vertices, no full-mesh skinning.
"""

from __future__ import annotations

from functools import cache, cached_property

import numpy as np
import torch

from cari4d.body.base import (
    PART_NAMES,
    PART_PALETTE,
    BodyOutput,
    BodyParams,
    Side,
    _as_index,
    params_from_numpy,
    params_to_numpy,
    side_suffix,
)
from cari4d.body.landmarks import MEDIAPIPE_HAND_NAMES, MEDIAPIPE_POSE_NAMES
from cari4d.body.anny_names import (
    BODY_POSE_BONES,
    HAND_POSE_BONES,
    KEYPOINT_NAMES,
    MP_HAND_TO_ANNY,
    MP_POSE_TO_ANNY,
    PART_PREFIXES,
    SHAPE_NAMES,
)

# Anny frame -> camera frame at zero global_orient: (x, y, z) -> (x, -z, y) = Rot_x(+90 deg).
R_CANON = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

# Below this many vertices the dense blend beats the warp kernel's per-call overhead.
_WARP_MIN_VERTICES = 512


def _warp_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("warp") is not None


@cache
def _warp_skinning():
    """anny's warp skinning kernel. Importing it runs ``wp.init()``, whose banner and whose native
    CUDA-driver notice (C++, straight to fd 2, on CPU-only machines) `mesh_query._warp` silences by
    initialising warp first (``cari4d -v`` shows the notice); anny's own init is then a no-op."""
    from cari4d.geometry.mesh_query import _warp

    _warp()
    from anny.skinning.warp_skinning import linear_blend_skinning

    return linear_blend_skinning


class AnnyBody:
    """Anny behind the ``BodyModel`` protocol (see the module and ``cari4d.body.base`` docstrings).

    Args:
        device: torch device of the model and its outputs.
        dtype: float dtype of the computation (float32 by default: ~2x faster than anny's float64).
        skinning: ``"warp"`` (anny's sparse warp kernel, CPU and CUDA), ``"dense"`` (torch only: blended
            transforms, one matmul) or ``"auto"`` (warp when importable). Small vertex sets (the
            keypoints) always use the dense blend.
    """

    name = "anny"

    def __init__(self, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
                 skinning: str = "auto") -> None:
        from cari4d.core.errors import BackendUnavailable

        try:
            import anny
        except ImportError as exc:  # pragma: no cover - anny is a core dependency
            raise BackendUnavailable("The anny body model needs the 'anny' package: pip install anny.") from exc
        if skinning not in ("auto", "dense", "warp"):
            raise ValueError(f"skinning must be 'auto', 'dense' or 'warp', got {skinning!r}")
        if skinning == "auto":
            skinning = "warp" if _warp_available() else "dense"
        # We call the skinning kernels ourselves; "lbs" keeps anny from initialising warp eagerly.
        m = anny.Anny(skinning_method="lbs").to(device=device, dtype=dtype)
        if m.bone_orientation != "cached" or m.pose_parameterization != "local-ref":
            raise RuntimeError("Unsupported anny rig: expected cached bone orientations and local-ref poses.")
        self._m = m
        self.device = torch.device(device)
        self.dtype = dtype
        self.skinning = skinning
        self.faces = m.get_triangular_faces().cpu().numpy().astype(np.int64)
        self.bone_names: list[str] = list(m.bone_labels)
        self.num_vertices = int(m.template_vertices.shape[0])
        self.num_bones = len(self.bone_names)
        self.shape_names = list(SHAPE_NAMES)
        self.shape_bounds = np.tile([0.0, 1.0], (len(SHAPE_NAMES), 1))  # (S, 2); clamped outside
        self.pose_joint_names = list(BODY_POSE_BONES)
        self.hand_joint_names = list(HAND_POSE_BONES)
        self.joint_names = self.bone_names + list(KEYPOINT_NAMES)
        assert list(m.phenotype_labels) == self.shape_names, m.phenotype_labels
        bone_index = {n: i for i, n in enumerate(self.bone_names)}
        self._bone_index = bone_index
        self._pose_bones = torch.tensor([bone_index[n] for n in BODY_POSE_BONES], device=self.device)
        self._hand_bones = torch.tensor(
            [[bone_index[f"{n}.{s}"] for n in HAND_POSE_BONES] for s in ("L", "R")], device=self.device)
        self._R_canon = torch.as_tensor(R_CANON, dtype=dtype, device=self.device)
        self._chain = (m.kinematic_chain_levels, m.kinematic_chain_indices)
        # Dense (V, bones) skinning weights: one matmul blends the bone transforms per vertex.
        w = torch.zeros(self.num_vertices, self.num_bones, dtype=dtype, device=self.device)
        w.scatter_add_(1, m.vertex_bone_indices.long(), m.vertex_bone_weights.to(dtype))
        self._weights = w
        V, H = self._rest_reference()
        self._keypoint_vertices = self._find_keypoint_vertices(V, H)
        self._curl_axes = self._compute_curl_axes(H)

    def to(self, device: str | torch.device | None = None, dtype: torch.dtype | None = None) -> "AnnyBody":
        """A copy on another device / dtype (no reload of anny's data)."""
        import copy

        new = copy.copy(self)
        new.device = torch.device(device) if device is not None else self.device
        new.dtype = dtype or self.dtype
        new._m = copy.deepcopy(self._m).to(device=new.device, dtype=new.dtype)
        for name in ("_pose_bones", "_hand_bones"):
            setattr(new, name, getattr(self, name).to(new.device))
        new._R_canon = self._R_canon.to(new.device, new.dtype)
        new._chain = (new._m.kinematic_chain_levels, new._m.kinematic_chain_indices)
        new._weights = self._weights.to(new.device, new.dtype)
        new.__dict__.pop("_rest_cache", None)
        return new

    # ------------------------------------------------------------------ parameters
    def zero_params(self, T: int = 1) -> BodyParams:
        z = lambda *s: torch.zeros(*s, dtype=self.dtype, device=self.device)  # noqa: E731
        return BodyParams(global_orient=z(T, 3), body_pose=z(T, len(BODY_POSE_BONES), 3),
                          shape=torch.full((1, len(SHAPE_NAMES)), 0.5, dtype=self.dtype, device=self.device),
                          transl=z(T, 3), hand_pose=None)

    def params_to_numpy(self, params: BodyParams) -> dict[str, np.ndarray]:
        return params_to_numpy(params)

    def params_from_numpy(self, d) -> BodyParams:
        return params_from_numpy(d, device=self.device, dtype=self.dtype)

    # ------------------------------------------------------------------ forward
    def forward(self, params: BodyParams, vertices: "bool | np.ndarray" = True) -> BodyOutput:
        """Pose the body (see ``BodyModel.forward``). Differentiable in every field of ``params``.

        The shape-dependent rest data (blendshape coefficients, rest skeleton, rest vertices) is
        cached while ``params.shape`` needs no gradient: a fit that holds the shape then pays
        only for the kinematic chain and the skinning."""
        rest = self._rest_data(params.shape)
        transforms, heads = self._kinematics(params, rest["R"], rest["heads"])

        if vertices is True:
            verts = self._skin(rest.vertices(None), transforms, full=True)
            kp = verts[:, torch.as_tensor(self._keypoint_vertices, device=self.device)]
            return BodyOutput(verts, torch.cat([heads, kp], 1), None)
        kp = self._skin(rest.vertices(self._keypoint_vertices), transforms, index=self._keypoint_vertices)
        joints = torch.cat([heads, kp], 1)
        if vertices is False or vertices is None:
            return BodyOutput(None, joints, None)
        idx = _as_index(vertices)
        verts = self._skin(rest.vertices(idx), transforms, index=idx)
        return BodyOutput(verts, joints, idx)

    def _rest_data(self, shape: torch.Tensor) -> "_RestData":
        """Rest data of ``shape`` (1|T, S): the cached one when the same constant shape was used
        last time (a shape that requires grad, or is part of a graph, is never cached)."""
        if shape.requires_grad or shape.grad_fn is not None:
            return _RestData(self, self._shape_coeffs(shape), cache=False)
        c = self.__dict__.get("_rest_cache")
        if (c is not None and c.shape.shape == shape.shape and c.shape.device == shape.device
                and torch.equal(c.shape, shape.detach().to(c.shape.dtype))):
            return c
        with torch.no_grad():
            c = _RestData(self, self._shape_coeffs(shape), cache=True)
        c.shape = shape.detach().to(self.dtype).clone()
        self.__dict__["_rest_cache"] = c
        return c

    __call__ = forward

    def _shape_coeffs(self, shape: torch.Tensor) -> torch.Tensor:
        """(1|T, S) phenotypes -> (1|T, K) anny blendshape coefficients."""
        shape = shape.to(self.dtype)
        empty = shape.new_zeros(shape.shape[0], 0)
        return self._m._get_phenotype_blendshape_coefficients(shape, empty, empty)

    def _rest_skeleton(self, coeffs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, K) -> rest bone orientations (N, B, 3, 3) and heads (N, B, 3): anny's cached-orientation
        rest model without the full-mesh blendshape sum (which the joints-only path does not need)."""
        import roma

        m = self._m
        heads = m.template_bone_heads[None] + torch.einsum("nk,kbd->nbd", coeffs, m.bone_heads_blendshapes)
        M = m.bone_template_orientation_matrices[None] + torch.einsum(
            "nk,kbij->nbij", coeffs, m.bone_orientation_blendshapes)
        R = roma.special_procrustes(M)
        if m.rest_orientation_refiner is not None:
            R = m.rest_orientation_refiner(R, heads)
        if m.root_identity_orientation:
            R = torch.cat([torch.eye(3, dtype=R.dtype, device=R.device).expand_as(R[:, :1]), R[:, 1:]], 1)
        return R, heads

    def _rest_vertices(self, coeffs: torch.Tensor, index: np.ndarray | None) -> torch.Tensor:
        """(N, K) -> (N, V or len(index), 3) rest vertices."""
        m = self._m
        if index is None:
            return m.template_vertices[None] + torch.einsum("nk,kvd->nvd", coeffs, m.blendshapes)
        idx = torch.as_tensor(index, device=self.device)
        return m.template_vertices[idx][None] + torch.einsum("nk,kvd->nvd", coeffs, m.blendshapes[:, idx])

    def _posed_bones_and_rotations(self, params: BodyParams) -> tuple[torch.Tensor, torch.Tensor]:
        """The bones with a delta rotation (P,) and those rotations (T, P, 3, 3) in anny axes."""
        import roma

        T = params.num_frames
        # Canonical-frame axis a is anny-frame axis R_CANON^T a, i.e. the row vector a @ R_CANON.
        rotvecs = [params.body_pose.to(self.dtype) @ self._R_canon]
        bones = [self._pose_bones]
        if params.hand_pose is not None:
            rotvecs.append(params.hand_pose.to(self.dtype).reshape(T, -1, 3) @ self._R_canon)
            bones.append(self._hand_bones.reshape(-1))
        return torch.cat(bones), roma.rotvec_to_rotmat(torch.cat(rotvecs, 1))

    def _kinematics(self, params: BodyParams, R: torch.Tensor, h: torch.Tensor):
        """Forward kinematics in anny's 'local-ref' parameterisation (``anny.utils.kinematics``) with
        zero root delta, then the global rigid motion; 3x3 matmuls instead of anny's 4x4 broadcast sums.

        Args:
            R, h: (1|T, B, 3, 3) rest bone orientations and (1|T, B, 3) heads.
        Returns:
            (T, B, 3, 4) skinning transforms and (T, B, 3) posed bone heads, camera frame.
        """
        import roma

        T = params.num_frames
        levels, (local, order, inverse, parent) = self._chain
        U = self._m.reference_bone_orientations  # (B, 3, 3)
        # Rest-dependent parts of K_c = [U_p^T D_c U_c | U_p^T A_p (h_c - h_p)], A_p = U_p R_p^T (A_0 = I).
        A = U @ R.transpose(-1, -2)
        A = torch.cat([torch.eye(3, dtype=A.dtype, device=A.device).expand_as(A[:, :1]), A[:, 1:]], 1)
        U_pt = U[parent].transpose(-1, -2)
        k_t = (U_pt @ A[:, parent] @ (h - h[:, parent]).unsqueeze(-1)).squeeze(-1)  # (1|T, B, 3)
        bones, D = self._posed_bones_and_rotations(params)
        K_R = (U_pt @ U).expand(T, -1, -1, -1).clone()
        K_R[:, bones] = U_pt[bones] @ D @ U[bones]
        k_t = k_t.expand(T, -1, -1)
        # W_c = W_p K_c level by level; the root's W_0 = I (its delta is the identity).
        K_R, k_t = K_R[:, order], k_t[:, order]
        WR = [torch.eye(3, dtype=self.dtype, device=self.device).expand(T, 1, 3, 3)]
        Wt = [k_t.new_zeros(T, 1, 3)]
        for first, last in levels[1:]:
            pR, pt = WR[-1][:, local[first:last]], Wt[-1][:, local[first:last]]
            WR.append(pR @ K_R[:, first:last])
            Wt.append((pR @ k_t[:, first:last].unsqueeze(-1)).squeeze(-1) + pt)
        WR, Wt = torch.cat(WR, 1)[:, inverse], torch.cat(Wt, 1)[:, inverse]
        # Global motion: canonical rotation, global_orient about the root, transl.
        G = (roma.rotvec_to_rotmat(params.global_orient.to(self.dtype)) @ self._R_canon)[:, None]
        transl = params.transl.to(self.dtype)[:, None]
        heads = (G @ Wt.unsqueeze(-1)).squeeze(-1) + transl
        TR = G @ WR @ R.transpose(-1, -2)  # skinning transform T_c = W_c P_c^-1
        Tt = heads - (TR @ h.unsqueeze(-1)).squeeze(-1)
        return torch.cat([TR, Tt.unsqueeze(-1)], -1), heads

    def _skin(self, rest: torch.Tensor, transforms: torch.Tensor, index: np.ndarray | None = None,
              full: bool = False) -> torch.Tensor:
        """Linear blend skinning of (1|T, N, 3) rest vertices (all, or ``index``) with (T, B, 3, 4)
        transforms. Large sets go through anny's sparse warp kernel (about 3x faster than the dense
        blend for the full mesh with backward), small ones through one dense matmul."""
        T = transforms.shape[0]
        n = self.num_vertices if index is None else len(index)
        if self.skinning == "warp" and n > _WARP_MIN_VERTICES:
            linear_blend_skinning = _warp_skinning()
            sel = slice(None) if index is None else torch.as_tensor(index, device=self.device)
            bottom = transforms.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(*transforms.shape[:2], 1, 4)
            return linear_blend_skinning(
                rest.expand(T, -1, -1).contiguous(),
                bone_weights=self._m.vertex_bone_weights[sel].unsqueeze(0).contiguous(),
                bone_indices=self._m.vertex_bone_indices[sel].unsqueeze(0).contiguous(),
                bone_transforms=torch.cat([transforms, bottom], -2).contiguous())
        w = self._weights if index is None else self._weights[torch.as_tensor(index, device=self.device)]
        # (N, B) @ (B, T*12): the per-vertex blended 3x4 transform, one BLAS call.
        blended = (w @ transforms.permute(1, 0, 2, 3).reshape(self.num_bones, -1))
        blended = blended.reshape(-1, T, 3, 4).permute(1, 0, 2, 3)  # (T, N, 3, 4)
        return (blended[..., :3] @ rest.unsqueeze(-1)).squeeze(-1) + blended[..., 3]

    # ------------------------------------------------------------------ keypoints and parts
    def _rest_reference(self) -> tuple[np.ndarray, np.ndarray]:
        """Zero-pose vertices (V, 3) and bone heads (B, 3) of the default shape, in the anny frame."""
        with torch.no_grad():
            p = self.zero_params(1)
            coeffs = self._shape_coeffs(p.shape)
            tr, heads = self._kinematics(p, *self._rest_skeleton(coeffs))
            verts = self._skin(self._rest_vertices(coeffs, None), tr)
        back = torch.as_tensor(R_CANON.T, dtype=self.dtype, device=self.device)  # camera -> anny frame
        return ((verts[0] @ back.T).cpu().double().numpy(), (heads[0] @ back.T).cpu().double().numpy())

    @cached_property
    def _dominant_bone(self) -> np.ndarray:
        """(V,) the bone with the largest skinning weight of each vertex."""
        return self._weights.argmax(1).cpu().numpy()

    def _bones_matching(self, *prefixes: str, side: str | None = None) -> np.ndarray:
        return np.array([i for i, n in enumerate(self.bone_names)
                         if n.split(".")[0].startswith(prefixes) and (side is None or n.endswith("." + side))])

    def _find_keypoint_vertices(self, V: np.ndarray, H: np.ndarray) -> np.ndarray:
        """(27,) vertex index of each keypoint in ``KEYPOINT_NAMES``, chosen by geometric rules on
        the zero-pose mesh ``V`` with bone heads ``H`` (anny frame: x = body's left, -y = front, z = up)."""
        b = self._bone_index
        dom = self._dominant_bone
        in_bones = lambda bones: np.isin(dom, bones)  # noqa: E731
        head = np.flatnonzero(in_bones(self._bones_matching("head", "neck")))

        def frontmost(cands):
            return int(cands[np.argmin(V[cands, 1])])

        def nearest(cands, point):
            return int(cands[np.argmin(np.linalg.norm(V[cands] - point, axis=1))])

        # Nose tip: the most frontal head vertex near the midline.
        nose = frontmost(head[np.abs(V[head, 0]) < 0.01])
        out = {"kp_nose": nose}
        for s, sign in (("L", 1.0), ("R", -1.0)):
            eye_c = H[b[f"eye.{s}"]]
            eye_vs = np.flatnonzero(dom == b[f"eye.{s}"])
            out[f"kp_eye.{s}"] = frontmost(eye_vs) if len(eye_vs) else nearest(head, eye_c)
            # Eye corners: the face surface about 1.6 cm either side of the eye centre, at its height.
            face = head[V[head, 1] < eye_c[1] + 0.01]
            out[f"kp_eye_inner.{s}"] = nearest(face, eye_c + np.array([-sign * 0.016, -0.01, 0.0]))
            out[f"kp_eye_outer.{s}"] = nearest(face, eye_c + np.array([sign * 0.018, -0.0, 0.0]))
            # Ear: the widest head vertex within the ear's height band.
            band = head[np.abs(V[head, 2] - (eye_c[2] - 0.02)) < 0.02]
            out[f"kp_ear.{s}"] = int(band[np.argmax(sign * V[band, 0])])
            # Mouth corner: 2.4 cm off the midline, 3.5 cm below the nose tip, on the front surface.
            mouth_z = V[nose, 2] - 0.035
            strip = head[(np.abs(V[head, 2] - mouth_z) < 0.01) & (np.abs(V[head, 0] - sign * 0.024) < 0.006)]
            out[f"kp_mouth.{s}"] = frontmost(strip)
            # Heel: the rearmost foot vertex among the lowest 3 cm; foot index: the most frontal toe vertex.
            foot = np.flatnonzero(in_bones(self._bones_matching("foot", "toe", side=s)))
            low = foot[V[foot, 2] < V[foot, 2].min() + 0.03]
            out[f"kp_heel.{s}"] = int(low[np.argmax(V[low, 1])])
            out[f"kp_foot_index.{s}"] = frontmost(foot)
            # Finger tips: the vertex of the distal phalanx farthest along the phalanx direction.
            for f in range(1, 6):
                d3, d2 = H[b[f"finger{f}-3.{s}"]], H[b[f"finger{f}-2.{s}"]]
                direction = (d3 - d2) / np.linalg.norm(d3 - d2)
                cands = np.flatnonzero(dom == b[f"finger{f}-3.{s}"])
                out[f"kp_fingertip{f}.{s}"] = int(cands[np.argmax((V[cands] - d3) @ direction)])
            out[f"kp_palm.{s}"] = self._palm_vertex(V, H, s)
        return np.array([out[n] for n in KEYPOINT_NAMES], dtype=np.int64)

    def _palm_normal(self, H: np.ndarray, s: str) -> np.ndarray:
        """Unit normal of the palm plane pointing out of the palm (anny frame, zero pose)."""
        b = self._bone_index
        wrist, index, pinky = H[b[f"wrist.{s}"]], H[b[f"finger2-1.{s}"]], H[b[f"finger5-1.{s}"]]
        n = np.cross(index - wrist, pinky - wrist)
        n /= np.linalg.norm(n)
        # The rest fingers are slightly flexed: their distal joints lie on the palm side of the plane.
        tips = np.stack([H[b[f"finger{f}-3.{s}"]] for f in range(2, 6)])
        return n if ((tips - wrist) @ n).mean() > 0 else -n

    def _palm_vertex(self, V: np.ndarray, H: np.ndarray, s: str) -> int:
        """The palm-surface vertex above the palm centre (mean of wrist and knuckle centre)."""
        b = self._bone_index
        knuckles = np.stack([H[b[f"finger{f}-1.{s}"]] for f in range(2, 6)]).mean(0)
        centre = 0.5 * (H[b[f"wrist.{s}"]] + knuckles)
        n = self._palm_normal(H, s)
        hand = np.flatnonzero(np.isin(self._dominant_bone, self._bones_matching("wrist", "metacarpal", side=s)))
        rel = V[hand] - centre
        along = rel @ n
        lateral = np.linalg.norm(rel - along[:, None] * n, axis=1)
        cands = along > 0
        return int(hand[cands][np.argmin(lateral[cands])])

    def finger_curl_axes(self) -> torch.Tensor:
        """(2, 15, 3) unit flexion axis of each finger bone (left, right; ``hand_joint_names`` order)
        in canonical axes: a positive rotation about it bends the finger towards the palm."""
        return torch.as_tensor(self._curl_axes, dtype=self.dtype, device=self.device)

    def _compute_curl_axes(self, H: np.ndarray) -> np.ndarray:
        b = self._bone_index
        axes = np.zeros((2, 15, 3))
        for si, s in enumerate(("L", "R")):
            n = self._palm_normal(H, s)
            for f in range(1, 6):
                d = H[b[f"finger{f}-3.{s}"]] - H[b[f"finger{f}-1.{s}"]]
                a = np.cross(d, n)
                axes[si, (f - 1) * 3:(f - 1) * 3 + 3] = a / np.linalg.norm(a)
        return axes @ R_CANON.T

    def finger_curl_to_hand_pose(self, curl: torch.Tensor) -> torch.Tensor:
        """(T, 2, 5) curl angle per finger (radians, 0 = rest hand, ~1.2 = fist; each phalanx bends by
        the angle) -> (T, 2, 15, 3) ``hand_pose``. Differentiable in ``curl``."""
        per_bone = curl.to(self.dtype).repeat_interleave(3, dim=-1)  # (T, 2, 15)
        return per_bone[..., None] * self.finger_curl_axes()[None]

    def hand_point_indices(self, side: Side) -> list[int]:
        """Joint indices: wrist, palm centre, metacarpals 1-4, finger joints (finger1-5, -1..-3) and the
        five finger tips (26 points)."""
        s = side_suffix(side)
        j = {n: i for i, n in enumerate(self.joint_names)}
        names = ([f"wrist.{s}", f"kp_palm.{s}"] + [f"metacarpal{k}.{s}" for k in range(1, 5)]
                 + [f"{n}.{s}" for n in HAND_POSE_BONES] + [f"kp_fingertip{f}.{s}" for f in range(1, 6)])
        return [j[n] for n in names]

    def palm_index(self, side: Side) -> int:
        return self.joint_names.index(f"kp_palm.{side_suffix(side)}")

    def mediapipe_pose_indices(self) -> np.ndarray:
        return np.array([self.joint_names.index(MP_POSE_TO_ANNY[n]) for n in MEDIAPIPE_POSE_NAMES])

    def mediapipe_hand_indices(self, side: Side) -> np.ndarray:
        s = side_suffix(side)
        return np.array([self.joint_names.index(MP_HAND_TO_ANNY[n].format(s=s)) for n in MEDIAPIPE_HAND_NAMES])

    def mediapipe_landmarks(self, output: BodyOutput) -> torch.Tensor:
        """(T, 33, 3) mediapipe pose landmarks of a posed body (every path returns them)."""
        return output.joints[:, torch.as_tensor(self.mediapipe_pose_indices(), device=output.joints.device)]

    def mediapipe_hand_landmarks(self, output: BodyOutput, side: Side) -> torch.Tensor:
        """(T, 21, 3) mediapipe hand landmarks of one hand."""
        return output.joints[:, torch.as_tensor(self.mediapipe_hand_indices(side), device=output.joints.device)]

    @property
    def part_names(self) -> list[str]:
        return list(PART_NAMES)

    @cached_property
    def _bone_part(self) -> np.ndarray:
        """(B,) part label of each bone."""
        labels = np.full(self.num_bones, -1)
        for i, n in enumerate(self.bone_names):
            base, _, s = n.partition(".")
            for part, prefixes in PART_PREFIXES:
                if base.startswith(prefixes):
                    labels[i] = PART_NAMES.index(part if part in ("head", "torso") else f"{part}.{s}")
                    break
        assert (labels >= 0).all(), [n for n, l in zip(self.bone_names, labels) if l < 0]
        return labels

    def vertex_part_labels(self) -> np.ndarray:
        return self._bone_part[self._dominant_bone]

    def part_vertex_indices(self, *parts: str) -> np.ndarray:
        """Vertex indices of the named parts (``part_names``), e.g. ``("hand.L", "forearm.L")``."""
        return np.flatnonzero(np.isin(self.vertex_part_labels(), [PART_NAMES.index(p) for p in parts]))

    def part_colors(self) -> np.ndarray:
        return PART_PALETTE[self.vertex_part_labels()]


class _RestData:
    """Shape-dependent rest data of one shape: coefficients, rest bones ``R`` (N, B, 3, 3) and
    ``heads`` (N, B, 3), rest vertices per vertex set (memoised when ``cache``; the full mesh and
    a few index sets)."""

    _MAX_SETS = 8

    def __init__(self, body: "AnnyBody", coeffs: torch.Tensor, cache: bool) -> None:
        self.body, self.coeffs, self.cache = body, coeffs, cache
        R, heads = body._rest_skeleton(coeffs)
        self._d = {"R": R, "heads": heads}
        self._verts: dict = {}
        self.shape: torch.Tensor | None = None

    def __getitem__(self, key: str) -> torch.Tensor:
        return self._d[key]

    def vertices(self, index: np.ndarray | None) -> torch.Tensor:
        if not self.cache:
            return self.body._rest_vertices(self.coeffs, index)
        key = None if index is None else (len(index), hash(np.asarray(index).tobytes()))
        v = self._verts.get(key)
        if v is None:
            with torch.no_grad():
                v = self.body._rest_vertices(self.coeffs, index)
            if len(self._verts) >= self._MAX_SETS:
                self._verts.pop(next(iter(self._verts)))
            self._verts[key] = v
        return v
