"""Human body observations from video: 2D/3D body landmarks, hand landmarks and a person mask.

The protocol is :class:`HumanEstimator` (``.estimate(frames, camera) -> HumanObservations``);
backends register by name in :func:`make_human_estimator`:

- ``"mediapipe"`` (embedded default): legacy ``mp.solutions.pose`` (33 landmarks, metric
  hip-centred world landmarks, visibility, person segmentation) and ``mp.solutions.hands``
  (21 landmarks per hand). The weights ship in the mediapipe 0.10.x wheel; nothing is downloaded.
- ``"nlf"`` (adapter, :mod:`cari4d.perception.nlf`): the reference's NLF model, when installed.

Landmark layout is mediapipe's (33 pose, 21 per hand); hand slot 0 is the person's *left* hand,
slot 1 the *right* hand. Pixel coordinates follow the project convention (pixel centres at
integer coordinates).

Frames without a detection are repaired by :func:`fill_gaps`: gaps of at most
``max_interp_gap`` frames are linearly interpolated (confidence scaled down), longer gaps are
filled by interpolation / holding the nearest detection but keep confidence 0 and are listed in
``HumanObservations.long_gaps``.

Several people: legacy mediapipe pose tracks the single most prominent person. When object masks
are given, a detection whose landmarks are far from the object is re-checked on a crop around the
object (a second, static-image pose instance) and the closer person is kept. This picks the person
handling the object when they are separable by a crop; two people overlapping the object region
cannot be told apart (documented limit, docs/human_track.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Protocol, Sequence

import numpy as np

from cari4d.errors import BackendUnavailable
from cari4d.types import Camera, Frame

NUM_POSE = 33
NUM_HAND = 21
# mediapipe pose landmark indices used here (person's own left / right).
MP_LEFT_SHOULDER, MP_RIGHT_SHOULDER = 11, 12
MP_LEFT_WRIST, MP_RIGHT_WRIST = 15, 16
MP_LEFT_HIP, MP_RIGHT_HIP = 23, 24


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


@dataclass
class MediapipeConfig:
    """Settings of the mediapipe backend (mediapipe's own defaults unless stated)."""

    model_complexity: int = 1
    min_detection_confidence: float = 0.5
    min_tracking_confidence: float = 0.5
    hand_model_complexity: int = 1
    detect_hands: bool = True
    hand_min_detection_confidence: float = 0.5
    mask_threshold: float = 0.5  # segmentation probability -> person mask
    max_interp_gap: int = 5  # frames; longer gaps are marked, not trusted
    interp_conf_scale: float = 0.5  # confidence multiplier of interpolated frames
    # Person choice near the object: a detection whose nearest confident landmark is farther than
    # this (in torso lengths) from the object mask triggers a re-detection on a crop around it.
    object_far_torso: float = 1.0
    object_crop_scale: float = 3.0  # crop side = this x the object box side (at least 1/2 image)
    hand_assign_max_px_frac: float = 0.15  # max wrist distance (x image diagonal) to assign a hand


def make_human_estimator(name: str = "mediapipe", cfg=None, **kwargs) -> HumanEstimator:
    """Human estimator backend by name: ``"mediapipe"`` (default) or ``"nlf"``."""
    if name == "mediapipe":
        return MediapipeHumanEstimator(cfg or MediapipeConfig())
    if name == "nlf":
        from cari4d.perception.nlf import NLFHumanEstimator, NLFConfig

        return NLFHumanEstimator(cfg or NLFConfig(), **kwargs)
    raise ValueError(f"Unknown human estimator {name!r}; choose 'mediapipe' or 'nlf'.")


def _import_mediapipe():
    try:
        import mediapipe as mp
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise BackendUnavailable(
            "The 'mediapipe' human backend needs mediapipe 0.10.x: pip install mediapipe==0.10.21."
        ) from e
    if not hasattr(mp, "solutions"):
        raise BackendUnavailable(
            "This mediapipe has no legacy solutions (and no bundled models): pip install mediapipe==0.10.21."
        )
    return mp


class MediapipeHumanEstimator:
    """mediapipe pose + hands, one video stream per call (landmark tracking across frames)."""

    name = "mediapipe"

    def __init__(self, cfg: MediapipeConfig | None = None):
        self.cfg = cfg or MediapipeConfig()
        _import_mediapipe()  # fail at start-up, not at the first frame

    def estimate(self, frames: Sequence[Frame], camera: Camera, progress=None) -> HumanObservations:
        """Observations for every frame of ``frames`` (any indexable sequence of Frame)."""
        mp = _import_mediapipe()
        cfg = self.cfg
        T = len(frames)
        obs = HumanObservations.empty(T)
        masks = np.zeros((T, camera.height, camera.width), bool)
        pose = mp.solutions.pose.Pose(
            static_image_mode=False, model_complexity=cfg.model_complexity, enable_segmentation=True,
            min_detection_confidence=cfg.min_detection_confidence,
            min_tracking_confidence=cfg.min_tracking_confidence,
        )
        crop_pose = None
        hands = None
        if cfg.detect_hands:
            hands = mp.solutions.hands.Hands(
                static_image_mode=False, max_num_hands=2, model_complexity=cfg.hand_model_complexity,
                min_detection_confidence=cfg.hand_min_detection_confidence,
            )
        try:
            for t in range(T):
                frame = frames[t]
                rgb = np.ascontiguousarray(frame.rgb[..., :3], dtype=np.uint8)
                det = _pose_from_result(pose.process(rgb), rgb.shape, cfg.mask_threshold)
                if frame.object_mask is not None and frame.object_mask.any():
                    if det is None or _far_from_object(det, frame.object_mask, cfg.object_far_torso):
                        if crop_pose is None:
                            crop_pose = mp.solutions.pose.Pose(
                                static_image_mode=True, model_complexity=cfg.model_complexity,
                                enable_segmentation=True,
                                min_detection_confidence=cfg.min_detection_confidence,
                            )
                        alt = _detect_in_object_crop(crop_pose, rgb, frame.object_mask, cfg)
                        if alt is not None and (det is None or _object_distance(alt, frame.object_mask)
                                                < _object_distance(det, frame.object_mask)):
                            det = alt
                if det is not None:
                    obs.pose2d[t], obs.pose3d[t], obs.pose_conf[t], masks[t] = det
                    obs.detected[t] = True
                if hands is not None:
                    _assign_hands(hands.process(rgb), obs, t, rgb.shape, cfg)
                if progress is not None:
                    progress(t + 1, T)
        finally:
            pose.close()
            if crop_pose is not None:
                crop_pose.close()
            if hands is not None:
                hands.close()
        obs.person_mask = masks
        return fill_gaps(obs, cfg.max_interp_gap, cfg.interp_conf_scale)


def _landmarks_px(landmarks, shape) -> np.ndarray:
    """mediapipe normalised landmarks -> (N, 2) px with pixel centres at integer coordinates."""
    h, w = shape[:2]
    xy = np.array([[p.x, p.y] for p in landmarks.landmark], np.float32)
    # mediapipe's normalised 0 is the image's left edge, i.e. pixel centre -0.5.
    return xy * np.array([w, h], np.float32) - 0.5


def _pose_from_result(res, shape, mask_threshold):
    if res.pose_landmarks is None or res.pose_world_landmarks is None:
        return None
    p2 = _landmarks_px(res.pose_landmarks, shape)
    p3 = np.array([[p.x, p.y, p.z] for p in res.pose_world_landmarks.landmark], np.float32)
    conf = np.array([p.visibility for p in res.pose_landmarks.landmark], np.float32)
    mask = np.zeros(shape[:2], bool)
    if res.segmentation_mask is not None:
        mask = np.asarray(res.segmentation_mask) > mask_threshold
    return p2, p3, np.clip(conf, 0.0, 1.0), mask


def _torso_px(p2: np.ndarray) -> float:
    sh = 0.5 * (p2[MP_LEFT_SHOULDER] + p2[MP_RIGHT_SHOULDER])
    hp = 0.5 * (p2[MP_LEFT_HIP] + p2[MP_RIGHT_HIP])
    return float(max(np.linalg.norm(sh - hp), 1.0))


def _object_distance(det, object_mask: np.ndarray) -> float:
    """Pixel distance from the object's mask to the nearest confident landmark, in torso lengths."""
    p2, _, conf, _ = det
    vs, us = np.nonzero(object_mask)
    step = max(1, len(us) // 500)  # a subsample of mask pixels is enough for a distance
    obj = np.stack([us[::step], vs[::step]], -1).astype(np.float32)
    pts = p2[conf >= 0.3] if (conf >= 0.3).any() else p2
    d = np.linalg.norm(pts[:, None] - obj[None], axis=-1).min()
    return float(d / _torso_px(p2))


def _far_from_object(det, object_mask, far_torso) -> bool:
    return _object_distance(det, object_mask) > far_torso


def _detect_in_object_crop(pose, rgb, object_mask, cfg: MediapipeConfig):
    """Pose of the person nearest the object: mediapipe on a square crop centred on the object."""
    h, w = object_mask.shape
    vs, us = np.nonzero(object_mask)
    cx, cy = 0.5 * (us.min() + us.max()), 0.5 * (vs.min() + vs.max())
    side = max(cfg.object_crop_scale * max(us.ptp(), vs.ptp()), 0.5 * min(h, w))
    x0, x1 = int(max(0, cx - side / 2)), int(min(w, cx + side / 2))
    y0, y1 = int(max(0, cy - side / 2)), int(min(h, cy + side / 2))
    crop = np.ascontiguousarray(rgb[y0:y1, x0:x1])
    det = _pose_from_result(pose.process(crop), crop.shape, cfg.mask_threshold)
    if det is None:
        return None
    p2, p3, conf, m = det
    full = np.zeros((h, w), bool)
    full[y0:y1, x0:x1] = m
    return p2 + np.array([x0, y0], np.float32), p3, conf, full


def _assign_hands(res, obs: HumanObservations, t: int, shape, cfg: MediapipeConfig) -> None:
    """Put mediapipe hands into the left/right slots of frame t.

    Slot choice: the nearest pose wrist when the pose is known (robust), otherwise mediapipe's
    handedness label *swapped*: mediapipe labels hands as if the image were a mirrored selfie,
    and our frames are not mirrored, so its "Left" is the person's right hand.
    """
    if not res.multi_hand_landmarks:
        return
    diag = float(np.hypot(shape[0], shape[1]))
    world = res.multi_hand_world_landmarks or [None] * len(res.multi_hand_landmarks)
    taken: dict[int, float] = {}
    for lm, wl, hd in zip(res.multi_hand_landmarks, world, res.multi_handedness):
        p2 = _landmarks_px(lm, shape)
        cls = hd.classification[0]
        slot = 1 if cls.label == "Left" else 0  # mirrored label -> person's side
        score = float(cls.score)
        if obs.detected[t]:
            wrists = obs.pose2d[t, [MP_LEFT_WRIST, MP_RIGHT_WRIST]]
            d = np.linalg.norm(wrists - p2[0], axis=-1)
            if d.min() <= cfg.hand_assign_max_px_frac * diag:
                slot = int(np.argmin(d))
        if slot in taken and taken[slot] >= score:
            continue
        taken[slot] = score
        obs.hands2d[t, slot] = p2
        obs.hands_conf[t, slot] = score
        if wl is not None and obs.hands3d is not None:
            obs.hands3d[t, slot] = np.array([[p.x, p.y, p.z] for p in wl.landmark], np.float32)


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
