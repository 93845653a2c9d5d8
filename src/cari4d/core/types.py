"""Core data types shared by every stage.

Conventions (fixed, see docs/formats.md): metres; OpenCV camera frame (x right, y down, z forward);
object pose is a 4x4 matrix mapping object-frame points to camera-frame points; frames 0..T-1.
Pixel (u, v) integer coordinates are pixel *centres*: a point projects to u = fx x / z + cx and is
drawn in the pixel ``round(u)``.

Only numpy is imported here so that ``import cari4d`` stays fast.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with intrinsics in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    fps: float = 30.0

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float = 60.0, fps: float = 30.0) -> "Camera":
        """Camera with square pixels and the given horizontal field of view, centred principal point."""
        fx = 0.5 * width / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(fx, fx, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height), float(fps))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(height, width), the shape of an image from this camera."""
        return (self.height, self.width)

    def project(self, points):
        """(..., 3) camera-frame points -> (..., 2) pixel coordinates (u, v). Works for numpy and torch."""
        z = points[..., 2]
        if isinstance(points, np.ndarray):
            z = np.where(np.abs(z) < 1e-9, 1e-9, z)
            return np.stack([self.fx * points[..., 0] / z + self.cx, self.fy * points[..., 1] / z + self.cy], -1)
        z = z.clamp(min=1e-9)
        u = self.fx * points[..., 0] / z + self.cx
        v = self.fy * points[..., 1] / z + self.cy
        return __import__("torch").stack([u, v], -1)

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) ray directions through pixel centres, with z = 1."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], -1)

    def lift(self, u, v, z) -> np.ndarray:
        """(N, 3) camera-frame points of pixels (u, v) (N,) at depths z (N,) (the inverse of `project`)."""
        return np.stack([(u - self.cx) / self.fx * z, (v - self.cy) / self.fy * z, z], -1)

    def backproject(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) depth in metres (z, 0 = invalid) -> (H, W, 3) camera-frame points (0 where invalid)."""
        return (self.pixel_rays() * depth[..., None]).astype(np.float32)

    def crop(self, roi: tuple[float, float, float, float], out_size: tuple[int, int]) -> "Camera":
        """Camera of the crop ``roi = (x0, y0, x1, y1)`` covering full-image pixels x0..x1-1 and
        y0..y1-1 (fractional values allowed), resampled to ``out_size = (height, width)``.
        Rendering with it renders that region of the full image."""
        x0, y0, x1, y1 = roi
        h, w = out_size
        sx, sy = w / (x1 - x0), h / (y1 - y0)
        # Pixel centres: full-image pixel x0 - 0.5 is the left edge of the crop.
        return Camera(
            self.fx * sx, self.fy * sy, (self.cx - x0 + 0.5) * sx - 0.5, (self.cy - y0 + 0.5) * sy - 0.5,
            int(w), int(h), self.fps,
        )

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "width": self.width, "height": self.height, "fps": self.fps}


@dataclass
class Frame:
    """One observed frame. Arrays are None when the sequence does not provide them."""

    index: int
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray | None = None  # (H, W) float32 metres, 0 = invalid
    object_mask: np.ndarray | None = None  # (H, W) bool
    human_mask: np.ndarray | None = None  # (H, W) bool


class LazyFrame(Frame):
    """A :class:`Frame` whose arrays are decoded on first use, each at most once.

    ``loaders`` maps field names (rgb, depth, object_mask, human_mask) to functions of no argument
    that return the array; a field without a loader is None. Without ``loaders`` the fields are the
    arrays given (as `dataclasses.replace` builds one); pickling gives a plain :class:`Frame`.
    Assigning a field replaces it without decoding it: stages that take depth or masks from earlier
    stages, or never look at the colour (the human depth alignment), no longer pay for decoding
    them (a 640 x 480 PNG is 5-9 ms).
    """

    def __init__(self, index: int, rgb=None, depth=None, object_mask=None, human_mask=None, *,
                 loaders: dict | None = None):
        self.index = index
        self._loaders = dict(loaders or {})
        self._values: dict = {}
        if loaders is None:  # plain arrays, e.g. from dataclasses.replace (which reads every field)
            self._values.update(rgb=rgb, depth=depth, object_mask=object_mask, human_mask=human_mask)

    def __reduce__(self):
        # the loaders are closures over the reader: a pickled frame carries its arrays instead
        return Frame, (self.index, self.rgb, self.depth, self.object_mask, self.human_mask)

    def __repr__(self) -> str:
        return f"LazyFrame(index={self.index}, decoded={sorted(self._values)}, pending={sorted(self._loaders)})"


def _lazy_field(name: str) -> property:
    def get(self):
        values = self._values
        if name not in values:
            load = self._loaders.pop(name, None)
            values[name] = None if load is None else load()
        return values[name]

    def put(self, value):
        self._loaders.pop(name, None)
        self._values[name] = value

    return property(get, put)


for _name in ("rgb", "depth", "object_mask", "human_mask"):
    setattr(LazyFrame, _name, _lazy_field(_name))


@dataclass
class ObjectTrack:
    """Object mesh (metric, object frame) and its pose in every frame."""

    vertices: np.ndarray  # (M, 3) float, metres, object frame
    faces: np.ndarray  # (F, 3) int
    pose: np.ndarray  # (T, 4, 4) float, object -> camera
    visibility: np.ndarray | None = None  # (T,) float in [0, 1], fraction of the object not hidden
    reliable: np.ndarray | None = None  # (T,) bool, False where the pose was interpolated / guessed
    vertex_colors: np.ndarray | None = None  # (M, 3) uint8
    symmetry: str = "none"  # "none" | "discrete:N:axis" | "continuous:axis" (axis in x, y, z)

    @property
    def num_frames(self) -> int:
        return int(self.pose.shape[0])

    def posed_vertices(self, t: int | slice | None = None) -> np.ndarray:
        """(T, M, 3) (or (M, 3) for an int t) object vertices in the camera frame."""
        P = self.pose if t is None else self.pose[t]
        R, tr = P[..., :3, :3], P[..., :3, 3]
        return np.einsum("...ij,mj->...mi", R, self.vertices) + tr[..., None, :]


@dataclass
class HumanTrack:
    """Body mesh and joints in the camera frame for every frame."""

    vertices: np.ndarray  # (T, V, 3) float32, camera frame
    faces: np.ndarray  # (G, 3) int
    joints: np.ndarray  # (T, J, 3) float, camera frame
    joint_names: list[str]
    body_model: str = "anny"
    params: dict[str, np.ndarray] = field(default_factory=dict)  # body_params_* in the result file
    detected: np.ndarray | None = None  # (T,) bool, False where no person was found (interpolated)

    @property
    def num_frames(self) -> int:
        return int(self.vertices.shape[0])


# result.npz's key of the camera's motion: world (frame 0's camera frame) -> each frame's camera
WORLD_CAMERA_KEY = "camera_extrinsics_world"


@dataclass
class HOITrack:
    """The result: a 4D human-object interaction track (schema in docs/formats.md)."""

    frames: np.ndarray  # (T,) int
    object: ObjectTrack
    human: HumanTrack
    contacts: np.ndarray  # (T, 2) float, P(left hand touches), P(right hand touches)
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # more keys, e.g. timings, confidences

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    def camera_to_world(self) -> np.ndarray | None:
        """(T, 4, 4) each frame's camera frame -> the world, where the result has the camera's
        motion (`WORLD_CAMERA_KEY`), else None."""
        world = self.extras.get(WORLD_CAMERA_KEY)
        return None if world is None else np.linalg.inv(np.asarray(world, np.float64))

    def subset(self, idx: np.ndarray) -> "HOITrack":
        """The track restricted to frame positions ``idx``."""
        o, h = self.object, self.human
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        return HOITrack(
            self.frames[idx],
            replace(o, pose=o.pose[idx], visibility=pick(o.visibility), reliable=pick(o.reliable)),
            replace(h, vertices=h.vertices[idx], joints=h.joints[idx], detected=pick(h.detected)),
            self.contacts[idx],
            dict(self.extras),
        )
