"""Body-model interface shared by every stage: parameters, output and the ``BodyModel`` protocol.

The backends (`anny_model`, `smplh_model`) implement it, `factory.load_body_model` picks one, and
`landmarks` maps a posed body to the mediapipe landmarks.

Frame convention (every backend, see docs/body.md):
    Model outputs are in the OpenCV camera frame (metres; x right, y down, z forward). With zero
    ``global_orient`` the body stands upright facing the camera: head towards -y, its front towards
    -z (it looks at the camera), its left hand on +x. ``global_orient`` (axis-angle, camera frame)
    rotates the body about its root (pelvis) and ``transl`` is the root's position in the camera
    frame, so ``X = Rot(global_orient) @ X_canonical + transl`` with the root of ``X_canonical`` at 0.
    ``body_pose`` and ``hand_pose`` are axis-angle rotations of the backend's bones, expressed in the
    axes of that canonical frame at the zero pose (x: the body's left, y: down, z: backwards).

Only numpy is imported at module level; torch is imported lazily so that ``import cari4d`` stays fast.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    import torch

Side = Literal["left", "right"]

# The ~14 body parts of ``vertex_part_labels`` (".L"/".R" = the body's left/right), shared by the backends.
PART_NAMES: tuple[str, ...] = (
    "head", "torso", "upperarm.L", "forearm.L", "hand.L", "upperarm.R", "forearm.R", "hand.R",
    "thigh.L", "shin.L", "foot.L", "thigh.R", "shin.R", "foot.R",
)
# Distinct colours per part (left and right differ so that CoCoNet can tell the sides apart).
PART_PALETTE = np.array([
    [230, 190, 140], [70, 110, 200], [230, 60, 60], [240, 150, 40], [250, 230, 50],
    [60, 180, 75], [70, 220, 200], [40, 120, 60], [150, 60, 200], [240, 100, 200],
    [128, 0, 0], [0, 128, 128], [170, 110, 40], [120, 120, 250],
], dtype=np.uint8)


def side_suffix(side: Side) -> str:
    """``"left"`` -> ``"L"``, ``"right"`` -> ``"R"`` (the joint-name suffixes)."""
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    return "L" if side == "left" else "R"


@dataclass
class BodyParams:
    """Parameters of a body track (torch tensors, one row per frame).

    Attributes:
        global_orient: (T, 3) axis-angle of the root in the camera frame (zero = upright, facing the camera).
        body_pose: (T, P, 3) axis-angle of the model's optimisable bones (``model.pose_joint_names``).
        shape: (1, S) shared by all frames, or (T, S) per frame (``model.shape_names``).
        transl: (T, 3) root (pelvis) position in the camera frame, metres.
        hand_pose: (T, 2, H, 3) axis-angle of the finger bones (left, right; ``model.hand_joint_names``),
            or None for the model's rest hands.
    """

    global_orient: "torch.Tensor"
    body_pose: "torch.Tensor"
    shape: "torch.Tensor"
    transl: "torch.Tensor"
    hand_pose: "torch.Tensor | None" = None

    @property
    def num_frames(self) -> int:
        return int(self.global_orient.shape[0])

    def tensors(self) -> dict[str, "torch.Tensor"]:
        """The non-None fields by name."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}

    def map(self, fn) -> "BodyParams":
        """A copy with ``fn`` applied to every tensor field (e.g. ``lambda t: t.detach()``)."""
        return replace(self, **{k: fn(v) for k, v in self.tensors().items()})

    def detach(self) -> "BodyParams":
        return self.map(lambda t: t.detach())

    def clone(self) -> "BodyParams":
        return self.map(lambda t: t.clone())

    def to(self, device=None, dtype=None) -> "BodyParams":
        return self.map(lambda t: t.to(device=device, dtype=dtype))

    def frames(self, index) -> "BodyParams":
        """The parameters of a subset of frames (``index``: slice, int array or bool mask); a shared
        (1, S) shape stays shared."""
        def take(name, t):
            if name == "shape" and t.shape[0] == 1 and self.num_frames != 1:
                return t
            return t[index]
        return replace(self, **{k: take(k, v) for k, v in self.tensors().items()})

    def requires_grad_(self, names=("global_orient", "body_pose", "shape", "transl", "hand_pose")
                       ) -> "BodyParams":
        """Marks the named fields as leaves requiring gradients (in place); returns self."""
        for name in names:
            t = getattr(self, name)
            if t is not None:
                t.requires_grad_(True)
        return self


@dataclass
class BodyOutput:
    """Posed body in the camera frame.

    Attributes:
        vertices: (T, V, 3) all vertices, (T, N, 3) the requested subset, or None (joints-only path).
        joints: (T, J, 3) joints in ``model.joint_names`` order (bone heads, then surface keypoints).
        vertex_indices: (N,) the vertex indices of ``vertices`` when a subset was requested, else None.
    """

    vertices: "torch.Tensor | None"
    joints: "torch.Tensor"
    vertex_indices: np.ndarray | None = None


@runtime_checkable
class BodyModel(Protocol):
    """A differentiable parametric body (see the module docstring for the frame convention)."""

    name: str
    faces: np.ndarray  # (G, 3) int64
    joint_names: list[str]
    num_vertices: int
    pose_joint_names: list[str]  # the P bones of ``body_pose``
    hand_joint_names: list[str]  # the H bones per hand of ``hand_pose`` (names without side)
    shape_names: list[str]  # the S shape parameters
    device: "torch.device"  # where its tensors live: the run's device, chosen once (core/device.py)

    def forward(self, params: BodyParams, vertices: "bool | np.ndarray" = True) -> BodyOutput:
        """Pose the body. ``vertices``: True = all vertices, False = joints only (no skinning),
        an int array = skin only these vertex indices (returned in that order)."""
        ...

    def zero_params(self, T: int = 1) -> BodyParams:
        """Zero pose at the origin with the model's default shape, (1, S) shared."""
        ...

    def hand_point_indices(self, side: Side) -> list[int]:
        """Joint indices of the hand points used for contact: wrist first, palm centre second, then
        knuckles, finger joints and finger tips."""
        ...

    def palm_index(self, side: Side) -> int:
        """Joint index of the palm centre (a point on the palm surface)."""
        ...

    def mediapipe_pose_indices(self) -> np.ndarray:
        """(33,) joint index of each mediapipe pose landmark, -1 where there is no counterpart."""
        ...

    def mediapipe_hand_indices(self, side: Side) -> np.ndarray:
        """(21,) joint index of each mediapipe hand landmark, -1 where there is no counterpart."""
        ...

    def vertex_part_labels(self) -> np.ndarray:
        """(V,) int body-part label of each vertex (index into ``part_names``)."""
        ...

    def part_colors(self) -> np.ndarray:
        """(V, 3) uint8 per-vertex colour, one distinct colour per body part."""
        ...

    def params_to_numpy(self, params: BodyParams) -> dict[str, np.ndarray]:
        """Arrays for the result file's ``body_params_*`` keys (keys without the prefix)."""
        ...

    def params_from_numpy(self, d: dict[str, np.ndarray]) -> BodyParams:
        """Inverse of ``params_to_numpy`` (accepts keys with or without the ``body_params_`` prefix)."""
        ...


def _as_index(vertices) -> np.ndarray:
    """Vertex indices given as a sequence, numpy array or torch tensor (any device) -> (N,) int64."""
    if hasattr(vertices, "detach"):
        vertices = vertices.detach().cpu().numpy()
    return np.asarray(vertices, dtype=np.int64).reshape(-1)


def params_to_numpy(params: BodyParams) -> dict[str, np.ndarray]:
    """Generic ``BodyParams`` -> float32 arrays by field name (hand_pose omitted when None)."""
    return {k: v.detach().cpu().numpy().astype(np.float32) for k, v in params.tensors().items()}


def params_from_numpy(d: dict[str, Any], device="cpu", dtype=None) -> BodyParams:
    """Inverse of ``params_to_numpy``; keys may carry the result file's ``body_params_`` prefix."""
    import torch

    dtype = dtype or torch.float32
    clean = {k.removeprefix("body_params_"): v for k, v in d.items()}
    missing = {"global_orient", "body_pose", "shape", "transl"} - set(clean)
    if missing:
        from cari4d.core.errors import InputError

        raise InputError(f"Body parameters are missing the arrays {sorted(missing)}.")
    kw = {f.name: torch.as_tensor(np.asarray(clean[f.name]), dtype=dtype, device=device)
          for f in fields(BodyParams) if f.name in clean and clean[f.name] is not None}
    return BodyParams(**kw)
