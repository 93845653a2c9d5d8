"""The one place that names the perception backends: human estimators and object pose generators
by the names of ``RunConfig.human_backend`` / ``RunConfig.pose_backend``. Each backend is imported
only when picked (mediapipe, NLF and FoundationPose are heavy or optional).
"""

from __future__ import annotations

from cari4d.perception.human_pose import HumanEstimator
from cari4d.perception.object_pose import PoseHypothesisGenerator


def make_human_estimator(name: str = "mediapipe", cfg=None, **kwargs) -> HumanEstimator:
    """Human estimator backend by name: ``"mediapipe"`` (default) or ``"nlf"``."""
    if name == "mediapipe":
        from cari4d.perception.mediapipe_pose import MediapipeConfig, MediapipeHumanEstimator

        return MediapipeHumanEstimator(cfg or MediapipeConfig())
    if name == "nlf":
        from cari4d.perception.nlf import NLFHumanEstimator, NLFConfig

        return NLFHumanEstimator(cfg or NLFConfig(), **kwargs)
    raise ValueError(f"Unknown human estimator {name!r}; choose 'mediapipe' or 'nlf'.")


def make_pose_generator(name: str = "builtin", cfg=None) -> PoseHypothesisGenerator:
    """Pose generator by backend name: ``builtin`` or ``foundationpose`` (needs the user's install)."""
    if name == "builtin":
        from cari4d.perception.builtin_pose import BuiltinPoseConfig, BuiltinPoseGenerator

        return BuiltinPoseGenerator(cfg if isinstance(cfg, BuiltinPoseConfig) else None)
    if name == "foundationpose":
        from cari4d.perception.foundationpose import FoundationPoseConfig, FoundationPoseGenerator

        return FoundationPoseGenerator(cfg if isinstance(cfg, FoundationPoseConfig) else None)
    from cari4d.core.errors import InputError

    raise InputError(f"Unknown object pose backend '{name}' (use 'builtin' or 'foundationpose').")
