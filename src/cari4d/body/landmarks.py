"""The mediapipe landmarks of a posed body: mediapipe's landmark names, and the joints of any
``BodyModel`` gathered in mediapipe's order (each backend maps its joints in
``mediapipe_pose_indices`` / ``mediapipe_hand_indices``).
"""

from __future__ import annotations

import numpy as np

from cari4d.body.base import BodyModel, BodyOutput, Side

# The 33 mediapipe pose landmarks, in mediapipe's order (mp.solutions.pose.PoseLandmark).
MEDIAPIPE_POSE_NAMES: tuple[str, ...] = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
    "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_pinky",
    "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb", "left_hip", "right_hip",
    "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel", "right_heel",
    "left_foot_index", "right_foot_index",
)

# The 21 mediapipe hand landmarks, in mediapipe's order (mp.solutions.hands.HandLandmark).
MEDIAPIPE_HAND_NAMES: tuple[str, ...] = (
    "wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip", "index_mcp", "index_pip",
    "index_dip", "index_tip", "middle_mcp", "middle_pip", "middle_dip", "middle_tip", "ring_mcp",
    "ring_pip", "ring_dip", "ring_tip", "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip",
)


def gather_joints(joints, idx: np.ndarray):
    """(T, J, 3) -> (T, K, 3) for ``idx`` (K,), NaN where ``idx`` is -1 (numpy or torch)."""
    idx = np.asarray(idx)
    safe = np.where(idx < 0, 0, idx)
    if isinstance(joints, np.ndarray):
        out = joints[:, safe].astype(np.float64 if joints.dtype == np.float64 else np.float32)
        out[:, idx < 0] = np.nan
        return out
    import torch

    out = joints[:, torch.as_tensor(safe, device=joints.device)]
    if (idx < 0).any():
        mask = torch.as_tensor(idx < 0, device=joints.device)[None, :, None]
        out = torch.where(mask, torch.full_like(out, float("nan")), out)
    return out


def mediapipe_landmarks(model: BodyModel, output: BodyOutput):
    """(T, 33, 3) the mediapipe pose landmarks of a posed body (NaN where the model has none)."""
    return gather_joints(output.joints, model.mediapipe_pose_indices())


def mediapipe_hand_landmarks(model: BodyModel, output: BodyOutput, side: Side):
    """(T, 21, 3) the mediapipe hand landmarks of one hand."""
    return gather_joints(output.joints, model.mediapipe_hand_indices(side))
