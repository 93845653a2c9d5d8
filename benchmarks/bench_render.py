"""Renderer benchmark: body + object frames (full and ROI) and object pose hypotheses.

    PYTHONPATH=src python benchmarks/bench_render.py [--out benchmarks/results/render.json] [--body anny|sphere]

Cases (issue 3): a 14 k-vertex body + 2 k-face object at 640x480 and at a 128x128 ROI; 240 object-only
pose hypotheses at 64x64 (40 views x 6 in-plane spins), each with all maps and with the masks (+depth)
that hypothesis scoring needs. Times are medians over ``--repeats`` runs after one warm-up run, in
milliseconds (wall clock, and this process's CPU time), on whatever shares this machine's CPUs (the
load average is recorded alongside).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from cari4d.geometry.render import MeshInstance, render, render_object_poses  # noqa: E402
from cari4d.geometry.rotations import view_rotations  # noqa: E402
from cari4d.core.types import Camera  # noqa: E402

# anny is z-up and faces -y; the camera frame is y-down and the body should face the camera (-z).
ANNY_TO_CAMERA = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def body_mesh(kind: str) -> tuple[np.ndarray, np.ndarray, str]:
    """(V, 3) vertices in the camera frame 2.5 m in front of the camera, (F, 3) faces, description."""
    if kind == "anny":
        try:
            import anny
            import torch

            model = anny.Anny()
            with torch.no_grad():
                v = model()["vertices"][0].double().numpy()
            f = model.get_triangular_faces().numpy()
            return v @ ANNY_TO_CAMERA.T + [0.0, 0.0, 2.5], f, "anny rest pose"
        except Exception as err:  # noqa: BLE001 - the benchmark still runs on the stand-in
            print(f"anny unavailable ({err}); using an icosphere stand-in", file=sys.stderr)
    import trimesh

    # 40 962 vertices would be too many; subdivision 5 gives 10 242 vertices / 20 480 faces, so add a
    # second, smaller sphere (head) to reach the body's ~14 k vertices / ~27 k faces.
    torso = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    torso.apply_scale([0.4, 1.6, 0.25])
    head = trimesh.creation.icosphere(subdivisions=4, radius=0.11)
    head.apply_translation([0.0, -0.95, 0.0])
    m = trimesh.util.concatenate([torso, head])
    return np.asarray(m.vertices) + [0.0, 0.0, 2.5], np.asarray(m.faces), "icosphere stand-in"


def object_mesh() -> tuple[np.ndarray, np.ndarray]:
    """A 2 000-face cylinder (a bottle: radius 5 cm, height 25 cm) in its object frame."""
    import trimesh

    m = trimesh.creation.cylinder(radius=0.05, height=0.25, sections=500)
    return np.asarray(m.vertices), np.asarray(m.faces)


def timed(fn, repeats: int) -> dict:
    fn()  # warm-up: first embree calls and page faults are slower
    ts, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    # cpu_ms (this process's CPU time, all threads) is less sensitive than wall time to other
    # processes sharing the cores.
    return {"median_ms": statistics.median(ts), "min_ms": min(ts), "max_ms": max(ts),
            "cpu_median_ms": statistics.median(cpu), "repeats": repeats}


def roi_around(camera: Camera, points: np.ndarray, margin: float = 1.1) -> tuple[float, float, float, float]:
    """Square ROI around the projection of camera-frame points, ``margin`` x the larger side."""
    uv = camera.project(points)
    c = (uv.min(0) + uv.max(0)) / 2
    half = margin * (uv.max(0) - uv.min(0)).max() / 2
    return (c[0] - half, c[1] - half, c[0] + half, c[1] + half)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/render.json")
    ap.add_argument("--body", choices=["anny", "sphere"], default="anny")
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args(argv)
    load_before = os.getloadavg()[0]

    camera = Camera.from_fov(640, 480, hfov_deg=60.0)
    bv, bf, body_desc = body_mesh(args.body)
    ov, of = object_mesh()
    rng = np.random.default_rng(0)
    body_colors = rng.integers(0, 256, (len(bv), 3)).astype(np.uint8)
    # The object in front of the body's belly, slightly tilted.
    pose = np.eye(4)
    pose[:3, :3] = view_rotations(12, 1)[3]
    pose[:3, 3] = [0.15, 0.0, 2.2]
    obj_cam = ov @ pose[:3, :3].T + pose[:3, 3]
    meshes = [MeshInstance(bv, bf, body_colors), MeshInstance(obj_cam, of)]

    roi = roi_around(camera, np.concatenate([obj_cam, obj_cam + [0.25, 0.0, 0.0]]), margin=1.3)
    roi_cam = camera.crop(roi, (128, 128))

    # Hypotheses: object 0.8 m in front of the camera on the optical axis, 64x64 crop around it.
    z_obj = 0.8
    poses = np.tile(np.eye(4), (240, 1, 1))
    poses[:, :3, :3] = view_rotations(40, 6)
    poses[:, :3, 3] = [0.0, 0.0, z_obj]
    radius = float(np.linalg.norm(ov, axis=1).max())
    hyp_cam = camera.crop(roi_around(camera, np.array([[-radius, -radius, z_obj - radius],
                                                      [radius, radius, z_obj - radius]]), 1.1), (64, 64))

    frame = render(camera, meshes)
    hyp = render_object_poses(hyp_cam, ov, of, poses)
    results = {
        "frame_640x480_all_maps": timed(lambda: render(camera, meshes), args.repeats),
        "frame_640x480_masks_depth": timed(lambda: render(camera, meshes, maps=("instance", "depth")), args.repeats),
        "roi_128x128_all_maps": timed(lambda: render(roi_cam, meshes), args.repeats),
        "hypotheses_240x64x64_all_maps": timed(lambda: render_object_poses(hyp_cam, ov, of, poses), args.repeats),
        "hypotheses_240x64x64_masks_depth": timed(
            lambda: render_object_poses(hyp_cam, ov, of, poses, maps=("instance", "depth")), args.repeats),
        "hypotheses_240x64x64_masks": timed(
            lambda: render_object_poses(hyp_cam, ov, of, poses, maps=("instance",)), args.repeats),
    }
    report = {
        "scene": {
            "body": body_desc, "body_vertices": int(len(bv)), "body_faces": int(len(bf)),
            "object_faces": int(len(of)), "frame_pixels_body": int(frame.mask(0).sum()),
            "frame_pixels_object": int(frame.mask(1).sum()), "roi": [float(x) for x in roi],
            "hypotheses": int(len(poses)), "hypothesis_mean_object_pixels": float(hyp.mask(0).sum((1, 2)).mean()),
        },
        "targets_ms": {"frame_640x480": 30.0, "hypotheses_240x64x64": 500.0},
        "results": results,
        "machine": {"cpus": os.cpu_count(), "loadavg_1min_before": load_before, "loadavg_1min_after": os.getloadavg()[0], "python": platform.python_version(),
                    "numpy": np.__version__},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    for name, r in results.items():
        print(f"{name:36s} {r['median_ms']:8.1f} ms (min {r['min_ms']:.1f}, cpu {r['cpu_median_ms']:.1f})")
    print(f"wrote {out}")
    return report


if __name__ == "__main__":
    main()
