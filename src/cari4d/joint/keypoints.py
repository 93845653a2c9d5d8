"""The 2D keypoints of the joint optimisation's 2D term: detector landmarks mapped onto body joints."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Keypoints2D:
    """2D keypoints already mapped to body joints: uv (T, K, 2) px, conf (T, K), joint (K,) int."""

    uv: np.ndarray
    conf: np.ndarray
    joint: np.ndarray



def keypoints_from_observations(obs, body_model) -> Keypoints2D:
    """HumanObservations (mediapipe pose (T, 33) and hands (T, 2, 21)) -> Keypoints2D on body
    joints; landmarks without a body counterpart are dropped, undetected frames get conf 0."""
    if isinstance(obs, Keypoints2D):
        return obs
    idx = [np.asarray(body_model.mediapipe_pose_indices())]
    uv = [np.asarray(obs.pose2d)]
    conf = [np.asarray(obs.pose_conf)]
    for h, side in enumerate(("left", "right")):
        idx.append(np.asarray(body_model.mediapipe_hand_indices(side)))
        uv.append(np.asarray(obs.hands2d)[:, h])
        conf.append(np.asarray(obs.hands_conf)[:, h])
    idx, uv, conf = np.concatenate(idx), np.concatenate(uv, 1), np.concatenate(conf, 1)
    if getattr(obs, "detected", None) is not None:
        conf = conf * np.asarray(obs.detected, np.float32)[:, None]
    keep = idx >= 0
    return Keypoints2D(uv[:, keep].astype(np.float32), conf[:, keep].astype(np.float32), idx[keep])
