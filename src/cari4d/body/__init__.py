"""Parametric human bodies behind one protocol: ``anny`` (default) and ``smplh`` (user-provided files).

``load_body_model(name, device)`` returns a ``BodyModel``; see ``cari4d.body.base`` (the interface),
``cari4d.body.factory`` (the backends) and docs/body.md. Importing this package imports only numpy;
the backends import torch / anny when loaded.
"""

from cari4d.body.assets import default_smplh_path
from cari4d.body.base import BodyModel, BodyOutput, BodyParams
from cari4d.body.factory import load_body_model
from cari4d.body.landmarks import (
    MEDIAPIPE_HAND_NAMES,
    MEDIAPIPE_POSE_NAMES,
    mediapipe_hand_landmarks,
    mediapipe_landmarks,
)

__all__ = [
    "MEDIAPIPE_HAND_NAMES", "MEDIAPIPE_POSE_NAMES", "BodyModel", "BodyOutput", "BodyParams",
    "default_smplh_path", "load_body_model", "mediapipe_hand_landmarks", "mediapipe_landmarks",
]
