"""Human body observations from video: 2D/3D body landmarks, hand landmarks and a person mask.

The interface every human backend returns (`HumanObservations`) and follows (`HumanEstimator`),
and the gap filling they share. The backends are `mediapipe_pose` (the default) and `nlf`;
`factory.make_human_estimator` picks one by name.

Landmark layout is mediapipe's (33 pose, 21 per hand); hand slot 0 is the person's *left* hand,
slot 1 the *right* hand. Pixel coordinates follow the project convention (pixel centres at
integer coordinates).

Frames without a detection are repaired by :func:`fill_gaps`: gaps of at most
``max_interp_gap`` frames are linearly interpolated (confidence scaled down), longer gaps are
filled by interpolation / holding the nearest detection but keep confidence 0 and are listed in
``HumanObservations.long_gaps``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Protocol, Sequence

import numpy as np

from cari4d.core.types import Camera, Frame

NUM_POSE = 33
NUM_HAND = 21
# mediapipe pose landmark indices used here (person's own left / right).
MP_LEFT_SHOULDER, MP_RIGHT_SHOULDER = 11, 12
MP_LEFT_WRIST, MP_RIGHT_WRIST = 15, 16
MP_LEFT_HIP, MP_RIGHT_HIP = 23, 24


# a hand landmark at least this confident counts as seen
HAND_CONFIDENCE = 0.5


@dataclass
class HumanObservations:
    """Per-frame human observations of one person. Hand slot 0 = left hand, 1 = right hand.

    pose2d (T, 33, 2) px; pose3d (T, 33, 3) metres, hip-centred, camera-aligned axes (x right,
    y down, z away from the camera); pose_conf (T, 33) in [0, 1]; hands2d (T, 2, 21, 2) px;
    hands3d (T, 2, 21, 3) metres, hand-centred (mediapipe hand world landmarks) or zeros;
    hands_conf (T, 2, 21); person_mask (T, H, W) bool or None; detected (T,) bool = a person was
    found in that frame by the backend (before gap filling); interpolated (T,) bool = values were
    filled from neighbouring frames; long_gaps = [(start, stop)) frame ranges longer than the
    interpolation limit (confidence 0 there).
    """

    pose2d: np.ndarray
    pose3d: np.ndarray
    pose_conf: np.ndarray
    hands2d: np.ndarray
    hands_conf: np.ndarray
    detected: np.ndarray
    person_mask: np.ndarray | None = None
    hands3d: np.ndarray | None = None
    interpolated: np.ndarray | None = None
    long_gaps: list[tuple[int, int]] = field(default_factory=list)
    backend: str = "mediapipe"
    # Backend-specific arrays, e.g. "pose3d_cam" (T, 33, 3): absolute camera-frame landmarks.
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.pose2d.shape[0])

    @classmethod
    def empty(cls, T: int, backend: str = "mediapipe") -> "HumanObservations":
        """All-zero observations for T frames with nothing detected."""
        return cls(
            pose2d=np.zeros((T, NUM_POSE, 2), np.float32), pose3d=np.zeros((T, NUM_POSE, 3), np.float32),
            pose_conf=np.zeros((T, NUM_POSE), np.float32), hands2d=np.zeros((T, 2, NUM_HAND, 2), np.float32),
            hands_conf=np.zeros((T, 2, NUM_HAND), np.float32), detected=np.zeros(T, bool),
            hands3d=np.zeros((T, 2, NUM_HAND, 3), np.float32), interpolated=np.zeros(T, bool), backend=backend,
        )


class HumanEstimator(Protocol):
    name: str

    def estimate(self, frames: Sequence[Frame], camera: Camera, progress=None) -> HumanObservations: ...


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) ranges where the boolean (T,) mask is True."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def _interp_frames(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(T, ...) values, linearly interpolated over frames where ``known`` is False (edges held)."""
    T = values.shape[0]
    k = np.nonzero(known)[0]
    flat = values.reshape(T, -1)
    out = np.empty_like(flat)
    ts = np.arange(T)
    for j in range(flat.shape[1]):  # loops over landmark coordinates (~300), not pixels
        out[:, j] = np.interp(ts, k, flat[k, j])
    return out.reshape(values.shape)


def fill_gaps(obs: HumanObservations, max_gap: int = 5, conf_scale: float = 0.5) -> HumanObservations:
    """Fill frames without a detection from the neighbouring detections.

    Gaps of at most ``max_gap`` frames between two detections are linearly interpolated, and gaps of
    at most ``max_gap`` frames at either end hold the nearest detection, with confidence
    ``conf_scale`` x the filled confidence (an unconstrained end frame otherwise drifts anywhere
    in the fit); longer gaps get interpolated / held values with confidence 0 and are reported in
    ``long_gaps``. Person masks of filled frames stay empty. Hands are not filled.
    """
    det = obs.detected.astype(bool)
    T = len(det)
    out = replace(obs, pose2d=obs.pose2d.copy(), pose3d=obs.pose3d.copy(), pose_conf=obs.pose_conf.copy(),
                  interpolated=np.zeros(T, bool), long_gaps=[])
    if det.all() or not det.any():
        if not det.any():
            out.long_gaps = [(0, T)] if T else []
        return out
    for name in ("pose2d", "pose3d", "pose_conf"):
        setattr(out, name, _interp_frames(getattr(obs, name), det).astype(np.float32))
    if "pose3d_cam" in obs.extras:
        out.extras = {**obs.extras, "pose3d_cam": _interp_frames(obs.extras["pose3d_cam"], det)}
    for a, b in _runs(~det):
        out.interpolated[a:b] = True
        if b - a <= max_gap:
            out.pose_conf[a:b] *= conf_scale
        else:
            out.pose_conf[a:b] = 0.0
            out.long_gaps.append((a, b))
    return out


def observations_from_joints(
    joints: np.ndarray, camera: Camera, mp_indices: np.ndarray, pixel_noise: float = 0.0,
    world_noise: float = 0.0, seed: int = 0, hand_joints: np.ndarray | None = None,
    hand_indices: np.ndarray | None = None,
) -> HumanObservations:
    """Synthetic observations from body-model joints (for tests and benchmarks).

    joints (T, J, 3) camera frame; mp_indices (33,) body joint per mediapipe landmark (-1 = none,
    confidence 0). pose3d is centred on the mid-hip landmark like mediapipe's world landmarks.
    hand_joints (T, J, 3) with hand_indices (2, 21) fill the hand slots the same way.
    """
    rng = np.random.default_rng(seed)
    T = joints.shape[0]
    obs = HumanObservations.empty(T, backend="synthetic")
    idx = np.asarray(mp_indices)
    ok = idx >= 0
    pts = joints[:, np.where(ok, idx, 0)]
    p2 = camera.project(pts) + rng.normal(0.0, pixel_noise, (T, NUM_POSE, 2))
    hips = 0.5 * (pts[:, MP_LEFT_HIP] + pts[:, MP_RIGHT_HIP])
    p3 = pts - hips[:, None] + rng.normal(0.0, world_noise, (T, NUM_POSE, 3))
    obs.pose2d[:] = np.where(ok[None, :, None], p2, 0.0)
    obs.pose3d[:] = np.where(ok[None, :, None], p3, 0.0)
    obs.pose_conf[:] = ok[None].astype(np.float32)
    obs.detected[:] = True
    if hand_joints is not None and hand_indices is not None:
        hidx = np.asarray(hand_indices)
        for s in range(2):
            hok = hidx[s] >= 0
            hp = hand_joints[:, np.where(hok, hidx[s], 0)]
            obs.hands2d[:, s] = np.where(hok[None, :, None], camera.project(hp), 0.0)
            obs.hands3d[:, s] = np.where(hok[None, :, None], hp - hp[:, :1], 0.0)
            obs.hands_conf[:, s] = hok[None].astype(np.float32)
    return obs
