"""Where the body backends find their model files (anny ships its own; SMPL-H is the user's).
"""

from __future__ import annotations

import os
from pathlib import Path


def default_smplh_path() -> Path:
    """Where the smplh backend looks for its model file: ``$CARI4D_SMPLH_DIR/SMPLH_NEUTRAL.npz``
    (or the file itself if the variable names a file), else ``~/.cache/cari4d/smplh/SMPLH_NEUTRAL.npz``."""
    env = os.environ.get("CARI4D_SMPLH_DIR")
    if env:
        p = Path(env).expanduser()
        return p if p.suffix in (".npz", ".pkl") else p / "SMPLH_NEUTRAL.npz"
    return Path("~/.cache/cari4d/smplh/SMPLH_NEUTRAL.npz").expanduser()
