"""Metric depth backends.

- ``sensor``: the sequence's own depth/ folder (sensor depth or a precomputed metric estimate).
- ``unidepth``: UniDepth V2 monocular metric depth, for users who installed the `unidepth` package
  and its weights. Built against its documented interface (``UniDepthV2.from_pretrained(name)``,
  ``model.infer(rgb (3,H,W) uint8 tensor, K (3,3)) -> {"depth": (1,1,H,W)}``) and tested with a
  stand-in module; it has not been run for real in this project (no hub access here).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from cari4d.core.errors import BackendUnavailable, InputError
from cari4d.core.types import Camera, Frame


class DepthBackend(Protocol):
    name: str

    def depth(self, frame: Frame, camera: Camera) -> np.ndarray:
        """(H, W) float32 metres, 0 = invalid."""


@dataclass
class DepthConfig:
    backend: Literal["sensor", "unidepth"] = "sensor"
    unidepth_model: str = "lpiccinelli-eth/unidepth-v2-vitl14"
    device: str = "cpu"


class SensorDepth:
    name = "sensor"

    def depth(self, frame: Frame, camera: Camera) -> np.ndarray:
        if frame.depth is None:
            raise InputError(f"frame {frame.index} has no depth image; the sequence needs depth/000000.png ... "
                             "(16-bit millimetres) for every frame, or use --depth unidepth.")
        return frame.depth


class UniDepth:
    name = "unidepth"

    def __init__(self, cfg: DepthConfig):
        try:
            import torch
            from unidepth.models import UniDepthV2
        except ImportError:
            raise BackendUnavailable(
                "The 'unidepth' depth backend needs the unidepth package and its weights "
                "(pip install from the UniDepth repository, then download the V2 checkpoint); "
                "or give sensor/precomputed depth in SEQ/depth/.") from None
        self._torch = torch
        self._model = UniDepthV2.from_pretrained(cfg.unidepth_model).to(cfg.device).eval()
        self._device = cfg.device

    def depth(self, frame: Frame, camera: Camera) -> np.ndarray:
        torch = self._torch
        rgb = torch.from_numpy(np.ascontiguousarray(frame.rgb)).permute(2, 0, 1).to(self._device)
        K = torch.as_tensor(camera.K, dtype=torch.float32, device=self._device)
        with torch.no_grad():
            pred = self._model.infer(rgb, K)
        d = pred["depth"].reshape(camera.height, camera.width).float().cpu().numpy()
        return np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)


def make_depth_backend(cfg: DepthConfig | None = None) -> DepthBackend:
    cfg = cfg or DepthConfig()
    if cfg.backend == "sensor":
        return SensorDepth()
    if cfg.backend == "unidepth":
        return UniDepth(cfg)
    raise InputError(f"Unknown depth backend {cfg.backend!r}; choose 'sensor' or 'unidepth'.")


def require_depth(has_depth_folder: bool, cfg: DepthConfig) -> None:
    """Fail at start-up, with the fix, when no depth source is available."""
    if cfg.backend == "sensor" and not has_depth_folder:
        try:
            import unidepth  # noqa: F401
        except ImportError:
            raise InputError(
                "This sequence has no depth/ folder and no monocular depth backend is installed: add "
                "metric depth as SEQ/depth/000000.png ... (16-bit millimetres), or install UniDepth and "
                "run with --depth unidepth.") from None
        raise InputError("This sequence has no depth/ folder; run with --depth unidepth to estimate it.")
