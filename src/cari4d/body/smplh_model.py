"""The ``smplh`` body backend over a user-provided SMPL-H model file (licence-gated, never shipped).

We read the file ourselves: anny's ``anny.models.smpl.SMPLH`` imports ``smplx`` and ``chumpy`` at module
import, which are not dependencies of this project. The file is the SMPL-H ``.npz`` (or a ``.pkl``
loadable without chumpy) with the arrays
    v_template (V, 3), shapedirs (V, 3, >=S), J_regressor (52, V), weights (V, 52),
    kintree_table (2, 52), f (F, 3), optional posedirs (V, 3, 459), optional hands_meanl / hands_meanr (45,).
SMPL's own frame is y up, the body facing +z, its left on +x; ``R_CANON = Rot_x(180 deg)`` turns it into
the camera-frame convention of ``cari4d.body.base``.
"""

from __future__ import annotations

import pickle
from pathlib import Path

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
from cari4d.body.assets import default_smplh_path
from cari4d.body.landmarks import MEDIAPIPE_HAND_NAMES, MEDIAPIPE_POSE_NAMES

R_CANON = np.diag([1.0, -1.0, -1.0])

_HAND = ("index1", "index2", "index3", "middle1", "middle2", "middle3", "pinky1", "pinky2", "pinky3",
         "ring1", "ring2", "ring3", "thumb1", "thumb2", "thumb3")
SMPLH_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
) + tuple(f"left_{n}" for n in _HAND) + tuple(f"right_{n}" for n in _HAND)

# smplx's vertex_ids['smplh'] (valid for the 6 890-vertex SMPL topology only).
SMPLH_KEYPOINT_VERTICES = {
    "kp_nose": 332, "kp_eye.L": 2800, "kp_eye.R": 6260, "kp_ear.L": 583, "kp_ear.R": 4071,
    "kp_fingertip1.L": 2746, "kp_fingertip2.L": 2319, "kp_fingertip3.L": 2445, "kp_fingertip4.L": 2556,
    "kp_fingertip5.L": 2673, "kp_fingertip1.R": 6191, "kp_fingertip2.R": 5782, "kp_fingertip3.R": 5905,
    "kp_fingertip4.R": 6016, "kp_fingertip5.R": 6133, "kp_big_toe.L": 3216, "kp_small_toe.L": 3226,
    "kp_heel.L": 3387, "kp_big_toe.R": 6617, "kp_small_toe.R": 6624, "kp_heel.R": 6787,
}
SMPL_NUM_VERTICES = 6890

_PART_OF_JOINT = {
    "pelvis": "torso", "spine1": "torso", "spine2": "torso", "spine3": "torso", "neck": "head", "head": "head",
    "left_collar": "torso", "right_collar": "torso",
    **{f"{side}_{j}": f"{part}.{s}" for side, s in (("left", "L"), ("right", "R")) for j, part in (
        ("shoulder", "upperarm"), ("elbow", "forearm"), ("wrist", "hand"),
        ("hip", "thigh"), ("knee", "shin"), ("ankle", "foot"), ("foot", "foot"))},
    **{f"{side}_{n}": f"hand.{s}" for side, s in (("left", "L"), ("right", "R")) for n in _HAND},
}


def _load_arrays(path: Path) -> dict:
    """The model file's arrays. Trusted input only: a ``.pkl`` is unpickled, which can run code, and
    is read because the user installed and named it (the licence-gated SMPL-H download); the
    ``.npz`` release is read without pickle and is the one to prefer."""
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    with open(path, "rb") as fh:
        data = pickle.load(fh, encoding="latin1")
    return {k: (v.toarray() if hasattr(v, "toarray") else np.asarray(v)) for k, v in data.items()}


class SMPLHBody:
    """SMPL-H behind the ``BodyModel`` protocol (pose: 21 body joints + 2 x 15 finger joints, full
    axis-angle, no PCA; ``hand_pose`` is relative to the file's mean hand pose when it has one).

    Args:
        device: torch device.
        path: the model file; default ``cari4d.body.assets.default_smplh_path()``.
        num_betas: shape parameters used (<= the file's).
        dtype: float dtype.
    """

    name = "smplh"

    def __init__(self, device: str | torch.device = "cpu", path: str | Path | None = None,
                 num_betas: int = 10, dtype: torch.dtype = torch.float32) -> None:
        from cari4d.core.errors import BackendUnavailable

        path = Path(path).expanduser() if path is not None else default_smplh_path()
        if not path.is_file():
            raise BackendUnavailable(
                f"The smplh body model needs the licence-gated SMPL-H model file {path}: download it from "
                "https://mano.is.tue.mpg.de and place it there, or set $CARI4D_SMPLH_DIR to its folder.")
        try:
            d = _load_arrays(path)
        except Exception as exc:  # a pickle that needs chumpy, a truncated file, ...
            raise BackendUnavailable(
                f"Cannot read the SMPL-H model file {path} ({exc}); use the .npz release.") from exc
        missing = {"v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f"} - set(d)
        if missing:
            raise BackendUnavailable(f"The SMPL-H model file {path} lacks the arrays {sorted(missing)}.")
        self.device, self.dtype = torch.device(device), dtype

        def t(a):
            return torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype, device=self.device)

        self.path = path
        self.faces = np.asarray(d["f"], dtype=np.int64)
        self._v_template = t(d["v_template"])
        V = self._v_template.shape[0]
        self.num_vertices = int(V)
        sd = np.asarray(d["shapedirs"])
        if not 0 < num_betas <= sd.shape[-1]:
            raise ValueError(f"num_betas must be in [1, {sd.shape[-1]}] for {path}, got {num_betas}.")
        self._shapedirs = t(sd[..., :num_betas])  # (V, 3, S)
        self._posedirs = t(d["posedirs"]) if "posedirs" in d else None  # (V, 3, 9 (J-1))
        jreg = t(d["J_regressor"])
        # The joints are linear in the shape: regress the template and each shape direction once.
        self._J_template = jreg @ self._v_template  # (J, 3)
        self._J_shapedirs = torch.einsum("jv,vdk->jdk", jreg, self._shapedirs)  # (J, 3, S)
        self._weights = t(d["weights"])  # (V, J)
        parents = np.asarray(d["kintree_table"])[0].astype(np.int64)
        parents[0] = -1
        self._parents = parents.tolist()
        J = len(parents)
        if J != len(SMPLH_JOINT_NAMES):
            raise BackendUnavailable(f"{path} has {J} joints; an SMPL-H model has {len(SMPLH_JOINT_NAMES)}.")
        assert all(p < i for i, p in enumerate(self._parents[1:], 1)), "kintree must list parents first"
        means = [np.asarray(d.get(f"hands_mean{s}", np.zeros(45))).reshape(15, 3) for s in ("l", "r")]
        self._hand_mean = t(np.stack(means))  # (2, 15, 3) SMPL axes
        self._R_canon = t(R_CANON)
        self.shape_names = [f"beta{i}" for i in range(num_betas)]
        self.shape_bounds = np.tile([-3.0, 3.0], (num_betas, 1))  # (S, 2) the usual prior range (std units)
        self.pose_joint_names = list(SMPLH_JOINT_NAMES[1:22])
        self.hand_joint_names = list(_HAND)
        self.bone_names = list(SMPLH_JOINT_NAMES)
        self._kp_names = [n for n in SMPLH_KEYPOINT_VERTICES] if V == SMPL_NUM_VERTICES else []
        self._kp_vertices = np.array([SMPLH_KEYPOINT_VERTICES[n] for n in self._kp_names], dtype=np.int64)
        self.joint_names = self.bone_names + ["kp_palm.L", "kp_palm.R"] + self._kp_names
        # Palm centre = midpoint of the wrist and the mean of the four finger knuckles (inside the hand).
        palm = np.zeros((2, J))
        for i, side in enumerate(("left", "right")):
            palm[i, self.bone_names.index(f"{side}_wrist")] = 0.5
            for f in ("index1", "middle1", "ring1", "pinky1"):
                palm[i, self.bone_names.index(f"{side}_{f}")] = 0.125
        self._palm_matrix = t(palm)

    # ------------------------------------------------------------------ parameters
    def zero_params(self, T: int = 1) -> BodyParams:
        z = lambda *s: torch.zeros(*s, dtype=self.dtype, device=self.device)  # noqa: E731
        return BodyParams(z(T, 3), z(T, 21, 3), z(1, len(self.shape_names)), z(T, 3), None)

    def params_to_numpy(self, params: BodyParams) -> dict[str, np.ndarray]:
        return params_to_numpy(params)

    def params_from_numpy(self, d) -> BodyParams:
        return params_from_numpy(d, device=self.device, dtype=self.dtype)

    # ------------------------------------------------------------------ forward
    def forward(self, params: BodyParams, vertices: "bool | np.ndarray" = True) -> BodyOutput:
        import roma

        T = params.num_frames
        betas = params.shape.to(self.dtype)
        J_rest = self._J_template[None] + torch.einsum("jdk,nk->njd", self._J_shapedirs, betas)  # (1|T, J, 3)
        J_rest = J_rest.expand(T, -1, -1)
        # Canonical-axis rotation vectors -> SMPL axes (row vector a @ R_CANON = R_CANON^T a).
        hand = params.hand_pose if params.hand_pose is not None else betas.new_zeros(T, 2, 15, 3)
        hand = hand.to(self.dtype) @ self._R_canon + self._hand_mean
        local = torch.cat([betas.new_zeros(T, 1, 3), params.body_pose.to(self.dtype) @ self._R_canon,
                           hand.reshape(T, 30, 3)], 1)
        R = roma.rotvec_to_rotmat(local)  # (T, J, 3, 3)
        transforms, posed_joints = self._kinematics(R, J_rest)
        G = roma.rotvec_to_rotmat(params.global_orient.to(self.dtype)) @ self._R_canon  # (T, 3, 3)
        # Rotate about the pelvis and put it at transl.
        offset = params.transl.to(self.dtype) - (G @ J_rest[:, 0, :, None])[..., 0]
        A = roma.Rigid(G, offset).to_homogeneous()[:, None]
        transforms = A @ transforms
        joints = (G[:, None] @ posed_joints[..., None])[..., 0] + offset[:, None]
        palms = torch.einsum("sj,tjd->tsd", self._palm_matrix, joints)

        def skin(index):
            return self._skin(betas, R, transforms, index)

        if vertices is True:
            verts = skin(None)
            kp = verts[:, torch.as_tensor(self._kp_vertices, device=self.device)]
            return BodyOutput(verts, torch.cat([joints, palms, kp], 1), None)
        kp = skin(self._kp_vertices)
        all_joints = torch.cat([joints, palms, kp], 1)
        if vertices is False or vertices is None:
            return BodyOutput(None, all_joints, None)
        idx = _as_index(vertices)
        return BodyOutput(skin(idx), all_joints, idx)

    __call__ = forward

    def _kinematics(self, R: torch.Tensor, J_rest: torch.Tensor):
        """SMPL forward kinematics: (T, J, 4, 4) skinning transforms and (T, J, 3) posed joints
        (root at its rest position, no global rotation)."""
        import roma

        rel = J_rest.clone()
        rel[:, 1:] = J_rest[:, 1:] - J_rest[:, self._parents[1:]]
        local = roma.Rigid(R, rel).to_homogeneous()  # (T, J, 4, 4)
        world = [local[:, 0]]
        for i in range(1, len(self._parents)):
            world.append(world[self._parents[i]] @ local[:, i])
        W = torch.stack(world, 1)
        posed = W[..., :3, 3]
        t = posed - (W[..., :3, :3] @ J_rest[..., None])[..., 0]
        return roma.Rigid(W[..., :3, :3], t).to_homogeneous(), posed

    def _skin(self, betas, R, transforms, index):
        T = transforms.shape[0]
        sel = slice(None) if index is None else torch.as_tensor(index, device=self.device)
        rest = self._v_template[sel][None] + torch.einsum("vdk,nk->nvd", self._shapedirs[sel], betas)
        if self._posedirs is not None:
            eye = torch.eye(3, dtype=self.dtype, device=self.device)
            feat = (R[:, 1:] - eye).reshape(T, -1)
            rest = rest + torch.einsum("vdp,tp->tvd", self._posedirs[sel], feat)
        w = self._weights[sel]
        J = transforms.shape[1]
        blended = (w @ transforms[..., :3, :].permute(1, 0, 2, 3).reshape(J, -1)).reshape(-1, T, 3, 4)
        blended = blended.permute(1, 0, 2, 3)
        return (blended[..., :3] @ rest.expand(T, -1, -1).unsqueeze(-1)).squeeze(-1) + blended[..., 3]

    # ------------------------------------------------------------------ keypoints and parts
    def _index(self, name: str) -> int:
        return self.joint_names.index(name) if name in self.joint_names else -1

    def finger_curl_axes(self) -> torch.Tensor:
        """(2, 15, 3) unit flexion axis of each finger joint (left, right; ``hand_joint_names`` order) in
        canonical axes: a positive rotation bends the finger towards the palm. SMPL-H's rest palms face
        down (-y in SMPL's frame), so the axis is finger direction x palm normal."""
        palm_normal = torch.tensor([0.0, -1.0, 0.0], dtype=self.dtype, device=self.device)
        J = self._J_template
        axes = []
        for side in ("left", "right"):
            for n in _HAND:
                finger = n[:-1]
                d = J[self.bone_names.index(f"{side}_{finger}3")] - J[self.bone_names.index(f"{side}_{finger}1")]
                a = torch.linalg.cross(d, palm_normal)
                axes.append(a / a.norm())
        return (torch.stack(axes) @ self._R_canon.T).reshape(2, 15, 3)

    def finger_curl_to_hand_pose(self, curl: torch.Tensor) -> torch.Tensor:
        """(T, 2, 5) curl per finger (thumb, index, middle, ring, pinky; radians per joint) ->
        (T, 2, 15, 3) ``hand_pose`` (SMPL-H joint order). Differentiable in ``curl``."""
        finger_of_joint = [1, 1, 1, 2, 2, 2, 4, 4, 4, 3, 3, 3, 0, 0, 0]  # index, middle, pinky, ring, thumb
        per_joint = curl.to(self.dtype)[..., finger_of_joint]
        return per_joint[..., None] * self.finger_curl_axes()[None]

    def hand_point_indices(self, side: Side) -> list[int]:
        """Wrist, palm centre, the 15 finger joints, then the finger tips (when the mesh has them)."""
        s = side_suffix(side)
        long = "left" if s == "L" else "right"
        names = [f"{long}_wrist", f"kp_palm.{s}"] + [f"{long}_{n}" for n in _HAND] + [
            f"kp_fingertip{f}.{s}" for f in range(1, 6)]
        return [i for i in (self._index(n) for n in names) if i >= 0]

    def palm_index(self, side: Side) -> int:
        return self.joint_names.index(f"kp_palm.{side_suffix(side)}")

    def mediapipe_pose_indices(self) -> np.ndarray:
        table = {"nose": "kp_nose", "left_eye": "kp_eye.L", "right_eye": "kp_eye.R", "left_ear": "kp_ear.L",
                 "right_ear": "kp_ear.R"}
        for side, s in (("left", "L"), ("right", "R")):
            table.update({f"{side}_shoulder": f"{side}_shoulder", f"{side}_elbow": f"{side}_elbow",
                          f"{side}_wrist": f"{side}_wrist", f"{side}_pinky": f"{side}_pinky1",
                          f"{side}_index": f"{side}_index1", f"{side}_thumb": f"{side}_thumb3",
                          f"{side}_hip": f"{side}_hip", f"{side}_knee": f"{side}_knee",
                          f"{side}_ankle": f"{side}_ankle", f"{side}_heel": f"kp_heel.{s}",
                          f"{side}_foot_index": f"kp_big_toe.{s}"})
        return np.array([self._index(table[n]) if n in table else -1 for n in MEDIAPIPE_POSE_NAMES])

    def mediapipe_hand_indices(self, side: Side) -> np.ndarray:
        s = side_suffix(side)
        long = "left" if s == "L" else "right"
        table = {"wrist": f"{long}_wrist", "thumb_cmc": f"{long}_thumb1", "thumb_mcp": f"{long}_thumb2",
                 "thumb_ip": f"{long}_thumb3", "thumb_tip": f"kp_fingertip1.{s}"}
        for f, name in ((2, "index"), (3, "middle"), (4, "ring"), (5, "pinky")):
            table.update({f"{name}_mcp": f"{long}_{name}1", f"{name}_pip": f"{long}_{name}2",
                          f"{name}_dip": f"{long}_{name}3", f"{name}_tip": f"kp_fingertip{f}.{s}"})
        return np.array([self._index(table[n]) for n in MEDIAPIPE_HAND_NAMES])

    def mediapipe_landmarks(self, output: BodyOutput) -> torch.Tensor:
        from cari4d.body.landmarks import mediapipe_landmarks

        return mediapipe_landmarks(self, output)

    @property
    def part_names(self) -> list[str]:
        return list(PART_NAMES)

    def vertex_part_labels(self) -> np.ndarray:
        joint_part = np.array([PART_NAMES.index(_PART_OF_JOINT[n]) for n in SMPLH_JOINT_NAMES])
        return joint_part[self._weights.argmax(1).cpu().numpy()]

    def part_vertex_indices(self, *parts: str) -> np.ndarray:
        """Vertex indices of the named parts (``part_names``), e.g. ``("hand.L", "forearm.L")``."""
        return np.flatnonzero(np.isin(self.vertex_part_labels(), [PART_NAMES.index(p) for p in parts]))

    def part_colors(self) -> np.ndarray:
        return PART_PALETTE[self.vertex_part_labels()]
