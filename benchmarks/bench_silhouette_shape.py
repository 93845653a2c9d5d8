"""Which single-view shape prior for an object with neither template nor depth (the silhouette backend).

For each sequence, frame 0's true object mask (seen from the true camera) is turned into a closed
mesh by each candidate prior, and compared with the true mesh posed in frame 0's camera: both are
centred on their bounding boxes and scaled to the same bounding-box diagonal (the metric scale
comes later, from the hands, and is measured by bench_object_from_video.py), in the camera's
orientation (the object frame of the silhouette backend is the camera's at the mask's frame).
Measured: the symmetric chamfer distance (mean of both directions, 20 000 surface samples each)
as a percentage of the diagonal, and the depth extent's ratio to the truth's.

Priors:
- ``inflate``: the backend's: round cross-sections, half-thickness sqrt(d (2R - d)) px;
- ``slab``: the silhouette extruded to a constant depth equal to its inscribed diameter 2R;
- ``ellipsoid``: the ellipsoid of the mask's second moments, its depth axis the minor axis.

    python benchmarks/bench_silhouette_shape.py --data DATA/synth-bench --out out/bench_silhouette_shape.json

Any subset of a split works (--only); the recorded run used every sequence of synth-bench.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
from datetime import date
from pathlib import Path

import numpy as np

N_SAMPLES = 20000


def _normalise(v: np.ndarray) -> np.ndarray:
    v = v - (v.max(0) + v.min(0)) / 2
    return v / np.linalg.norm(np.ptp(v, 0))


def _slab(frame, camera):
    from cari4d.perception.silhouette_shape import mesh_from_silhouette

    return mesh_from_silhouette(frame, camera, half_thickness=lambda m: np.where(m, _inscribed(m), 0.0))


def _inscribed(mask: np.ndarray) -> float:
    from scipy import ndimage

    return float(ndimage.distance_transform_edt(mask).max())


def _ellipsoid(mask: np.ndarray, camera) -> np.ndarray:
    """(V, 3) vertices of the moment ellipsoid on the plane z = 1, its depth the minor semi-axis."""
    import trimesh

    ys, xs = np.nonzero(mask)
    pts = np.stack([(xs - camera.cx) / camera.fx, (ys - camera.cy) / camera.fy], 1)
    mean = pts.mean(0)
    evals, evecs = np.linalg.eigh(np.cov(pts.T))
    semi = 2.0 * np.sqrt(evals)  # a uniform ellipse's semi-axes are 2 sigma
    sphere = np.asarray(trimesh.creation.icosphere(subdivisions=4).vertices)
    lateral = (sphere[:, :2] * semi) @ evecs.T + mean
    return np.column_stack([lateral, 1.0 + sphere[:, 2] * semi.min()]), np.asarray(
        trimesh.creation.icosphere(subdivisions=4).faces)


def compare(seq: Path) -> dict:
    from cari4d.geometry.chamfer import chamfer
    from cari4d.geometry.sampling import sample_surface
    from cari4d.io.sequence import open_sequence
    from cari4d.perception.silhouette_shape import mesh_from_silhouette

    reader = open_sequence(seq)
    frame, cam = reader[0], reader.camera
    gt = np.load(seq / "gt" / "gt.npz")
    pose = gt["object_pose"][0]
    true_v = _normalise(np.asarray(gt["object_vertices"], np.float64) @ pose[:3, :3].T + pose[:3, 3])
    true_s = sample_surface(true_v, np.asarray(gt["object_faces"]), N_SAMPLES, seed=1)[0]
    inflate = mesh_from_silhouette(frame, cam)
    slab = _slab(frame, cam)
    ev, ef = _ellipsoid(np.asarray(frame.object_mask, bool), cam)
    out = {}
    for name, (v, f) in {"inflate": (inflate.vertices, inflate.faces), "slab": (slab.vertices, slab.faces),
                         "ellipsoid": (ev, ef)}.items():
        v = _normalise(np.asarray(v, np.float64))
        s = sample_surface(v, np.asarray(f), N_SAMPLES, seed=2)[0]
        a, b = chamfer(s, true_s)
        out[name] = {"chamfer_pct_of_diagonal": 100 * 0.5 * (a + b),
                     "depth_extent_ratio": float(np.ptp(v[:, 2]) / np.ptp(true_v[:, 2]))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="the synth-bench folder")
    ap.add_argument("--only", default="")
    ap.add_argument("--out", type=Path, default=Path("out/bench_silhouette_shape.json"))
    args = ap.parse_args()
    from cari4d.apps.benchmark import split_sequences

    seqs = split_sequences("synth-bench", args.data.parent, only=args.only.split(",") if args.only else None)
    rows = {s.name: compare(s) for s in seqs}
    means = {p: {k: float(np.mean([r[p][k] for r in rows.values()])) for k in ("chamfer_pct_of_diagonal",
                                                                              "depth_extent_ratio")}
             for p in ("inflate", "slab", "ellipsoid")}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"benchmark": "silhouette_shape", "commit": commit, "date": str(date.today()),
                                    "machine": platform.machine(), "rows": rows, "means": means}, indent=2))
    for name, r in rows.items():
        print(name, {p: round(v["chamfer_pct_of_diagonal"], 2) for p, v in r.items()})
    print("mean", {p: round(v["chamfer_pct_of_diagonal"], 2) for p, v in means.items()})


if __name__ == "__main__":
    main()
