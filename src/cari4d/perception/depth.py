"""Metric depth backends.

- ``auto`` (default): ``sensor`` when the sequence has depth/, else ``body``.
- ``sensor``: the sequence's own depth/ folder (sensor depth or a precomputed metric estimate).
- ``body``: no depth map at all; the fitted body is the metric ruler (`cari4d.human.body_depth`,
  docs/monocular.md). It is resolved here and computed by the depth stage from the body fit.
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
    backend: Literal["auto", "sensor", "body", "unidepth"] = "auto"
    # ``body``: the hands become the ruler when the fit's hands are this many times off the hands'
    # own metric landmarks (docs/monocular.md: 2.0 on a synthetic full-body sequence, whose
    # rendered hands mediapipe sizes poorly; 6.3 on a real clip showing only an arm)
    body_hands_trust: float = 3.0
    unidepth_model: str = "lpiccinelli-eth/unidepth-v2-vitl14"
    device: str = "cpu"


class SensorDepth:
    name = "sensor"

    def depth(self, frame: Frame, camera: Camera) -> np.ndarray:
        if frame.depth is None:
            raise InputError(f"frame {frame.index} has no depth image; the sequence needs depth/000000.png ... "
                             "(16-bit millimetres) for every frame, or run with --depth body.")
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
    """The per-frame backend of a resolved ``sensor`` or ``unidepth`` source."""
    cfg = cfg or DepthConfig()
    if cfg.backend == "sensor":
        return SensorDepth()
    if cfg.backend == "unidepth":
        return UniDepth(cfg)
    raise InputError(f"Depth backend {cfg.backend!r} has no per-frame maps; choose --depth sensor or unidepth.")


def resolve_depth_source(has_depth_folder: bool, cfg: DepthConfig) -> DepthConfig:
    """``cfg`` with ``auto`` resolved; fails at start-up, with the fix, when the source cannot run."""
    from dataclasses import replace

    if cfg.backend not in DEPTH_SOURCES:
        raise InputError(f"Unknown depth source {cfg.backend!r}; choose one of {', '.join(DEPTH_SOURCES)} (--depth).")
    if cfg.backend == "auto":
        return replace(cfg, backend="sensor" if has_depth_folder else "body")
    if cfg.backend == "sensor" and not has_depth_folder:
        raise InputError("--depth sensor needs SEQ/depth/000000.png ... (16-bit millimetres), and this sequence "
                         "has no depth/ folder; run with --depth body (the person as the metric ruler) instead.")
    if cfg.backend == "unidepth":
        try:
            import unidepth  # noqa: F401
        except ImportError:
            raise InputError("--depth unidepth needs the unidepth package and its weights (pip install from the "
                             "UniDepth repository); run with --depth body or give depth/ instead.") from None
    return cfg


DEPTH_SOURCES = ("auto", "sensor", "body", "unidepth")
