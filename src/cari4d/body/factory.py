"""The one place that names the body backends: ``load_body_model(name)`` imports and builds one.
"""

from __future__ import annotations

from cari4d.body.base import BodyModel

BODY_BACKENDS = ("anny", "smplh")


def load_body_model(name: str = "anny", device: str = "cpu", **kwargs) -> BodyModel:
    """The body model backend ``name`` (``"anny"`` or ``"smplh"``) on ``device``.

    Raises:
        BackendUnavailable: the backend's package or model file is missing.
        ValueError: unknown backend name.
    """
    if name == "anny":
        from cari4d.body.anny_model import AnnyBody

        return AnnyBody(device=device, **kwargs)
    if name == "smplh":
        from cari4d.body.smplh_model import SMPLHBody

        return SMPLHBody(device=device, **kwargs)
    raise ValueError(f"Unknown body model {name!r}; available: {', '.join(BODY_BACKENDS)}.")
