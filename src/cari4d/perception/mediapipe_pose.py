"""The ``"mediapipe"`` human backend (embedded default): legacy ``mp.solutions.pose`` (33 landmarks,
metric hip-centred world landmarks, visibility, person segmentation) and ``mp.solutions.hands``
(21 landmarks per hand). The weights ship in the mediapipe 0.10.x wheel; nothing is downloaded.

Several people: legacy mediapipe pose tracks the single most prominent person. When object masks
are given, a detection whose landmarks are far from the object is re-checked on a crop around the
object (a second, static-image pose instance) and the closer person is kept. This picks the person
handling the object when they are separable by a crop; two people overlapping the object region
cannot be told apart (documented limit, docs/human_track.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from cari4d.core.console import quiet_native_stderr
from cari4d.core.errors import BackendUnavailable
from cari4d.core.types import Camera, Frame
from cari4d.perception.human_pose import (
    MP_LEFT_HIP,
    MP_LEFT_SHOULDER,
    MP_LEFT_WRIST,
    MP_RIGHT_HIP,
    MP_RIGHT_SHOULDER,
    MP_RIGHT_WRIST,
    HumanObservations,
    fill_gaps,
)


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
        """Observations for every frame of ``frames`` (any indexable sequence of Frame).

        mediapipe's graphs load their models at their first frames (the hand model at the first
        hand, the crop detector when it is first needed) and log from their own threads, in C++,
        straight to fd 2: the whole pass runs with that silenced (``cari4d -v`` shows it)."""
        with quiet_native_stderr():
            return self._estimate(frames, camera, progress)

    def _estimate(self, frames: Sequence[Frame], camera: Camera, progress=None) -> HumanObservations:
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
