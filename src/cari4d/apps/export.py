"""`cari4d export`: a result file to per-frame PLY meshes, an animated GLB or SMPL-style parameters.

The formats are written by `cari4d.io.export` (PLY, SMPL) and `cari4d.viz.glb` (GLB); this module
only picks one and names the output (docs/outputs.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cari4d.core.errors import InputError
from cari4d.io.export import FORMATS, export_ply, smpl_params


def _target(out: Path, suffix: str, default_name: str) -> Path:
    return out if out.suffix == suffix else out / default_name


def export_cli(result_path: str | Path, out: str | Path, format: str = "ply", fps: float = 30.0) -> list[Path]:
    """`cari4d export RESULT --out OUT --format ply|glb|smpl`; returns the written files. RESULT is
    a result.npz or the output folder holding one."""
    from cari4d.io.results import load_result

    fmt = format.lower()
    if fmt not in FORMATS:
        raise InputError(f"Unknown export format {format!r}; choose one of {', '.join(FORMATS)}.")
    track = load_result(result_path)
    out = Path(out)
    if fmt == "ply":
        written = export_ply(track, out)
    elif fmt == "glb":
        from cari4d.viz.glb import write_animated_glb

        written = [write_animated_glb(track, _target(out, ".glb", "scene.glb"), fps=float(track.extras.get("fps", fps)))]
    else:
        params = smpl_params(track)
        path = _target(out, ".npz", "smpl_params.npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **params)
        written = [path]
    print(f"exported {len(written)} file(s) to {out}")
    return written
