"""cari4d: 4D human-object interaction reconstruction from video (CARI4D).

Importing the package is cheap; heavy dependencies (torch, anny, mediapipe) load where used.
"""

__version__ = "0.1.0"

from cari4d.core.types import Camera, Frame, HOITrack, HumanTrack, ObjectTrack  # noqa: E402

__all__ = ["Camera", "Frame", "HOITrack", "HumanTrack", "ObjectTrack", "__version__"]
