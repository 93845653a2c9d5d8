"""Object track benchmark: per-frame tracking time at 640x480 and pose errors of three strategies.

    PYTHONPATH=src python benchmarks/bench_object_track.py [--out benchmarks/results/object_track.json]
        [--frames 40] [--families box,chair] [--views 40] [--width 640 --height 480]
        [--paper] [--strategies top1,tracking,selection]
        [--scale-objects 8 [--scale-only] [--scale-fine-register]]

``--sequence DIR [--start S] [--frames N] [--seq-depth gt|seq]``: instead of the rendered scenes, selection on
frames S..S+N-1 of a synthetic sequence folder (``cari4d.synth.generate_sequence``) with the ground-truth
metric mesh from ``DIR/gt/gt.npz`` (a pose-only measurement) and the true depth ``DIR/gt/depth``
(``seq``: the folder's depth/, the simulated estimate); seconds/frame include the first frame's imports.

``--paper``: selection registers in every frame (``SelectionConfig(register_every_frame=True)``, the
paper's algorithm); default: the tracking-first selection. ``--scale-fine-register``: the scale
search registers from scratch at every scale (``ScaleSearchConfig(fine_track=False)``, the paper).

Scenes are rendered here (the synth package's full human sequences need the body model and take
minutes each): a procedural object from ``cari4d.synth.objects.make_object`` turns and drifts in front
of the camera while a person-sized occluder (a 0.7 x 1.0 m slab 0.5 m in front of it) sweeps across,
hiding it completely for a stretch of frames. Masks are exact; depth has noise (3 mm + 0.5 % of z).

Strategies, all with the same builtin generator: (a) top-1 RGB-D registration per frame, (b) plain
tracking from frame 0's top-1, (c) hypothesis selection (pooled RGB-D + RGB-only, jumps, backward
tracking). Errors: rotation (deg), translation (cm) and CD-o (cm; chamfer of the posed mesh against the
true posed mesh, symmetric-object safe), each as mean and median over frames, plus the rate of frames
within 10 deg / 5 cm. Registration results are cached so (a) and (c) share them, as a pipeline would.

``--scale-objects N``: scale search on N procedural objects (families in turn) normalised to
half-extent 1, seen in the synth package's simulated monocular depth estimate (its global scale error
is up to +-10 %, so the error is reported against the true scale and against true scale x that factor).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from cari4d.geometry.chamfer import chamfer  # noqa: E402
from cari4d.geometry.render import MeshInstance, render  # noqa: E402
from cari4d.geometry.rotations import geodesic_angle  # noqa: E402
from cari4d.geometry.sampling import sample_surface  # noqa: E402
from cari4d.perception.builtin_pose import BuiltinPoseConfig, BuiltinPoseGenerator  # noqa: E402
from cari4d.perception.object_pose import PoseObservation, rotvec_to_matrix  # noqa: E402
from cari4d.object.selection import SelectionConfig, select_object_track  # noqa: E402
from cari4d.core.types import Camera, Frame  # noqa: E402


class CachedGenerator:
    """Memoises register() per (frame, mode, seed) and times track()."""

    def __init__(self, gen, memoise: bool = True):
        self.gen, self.name, self.memoise = gen, gen.name, memoise
        self.cache: dict = {}
        self.track_times: list[float] = []
        self.register_times: list[float] = []
        self.calls = {"register": 0, "track": 0}

    def register(self, obs, mesh, seed=0):
        key = (id(obs.rgb), obs.mode, seed)
        self.calls["register"] += 1
        if key not in self.cache or not self.memoise:
            t0 = time.perf_counter()
            self.cache[key] = self.gen.register(obs, mesh, seed)
            self.register_times.append(time.perf_counter() - t0)
        return self.cache[key]

    def track(self, obs, mesh, previous):
        self.calls["track"] += 1
        t0 = time.perf_counter()
        out = self.gen.track(obs, mesh, previous)
        self.track_times.append(time.perf_counter() - t0)
        return out


def make_scene(family: str, seed: int, T: int, cam: Camera, rng):
    from cari4d.synth.objects import make_object

    obj = make_object(family, seed)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    R0 = rotvec_to_matrix(rng.standard_normal(3))
    poses = np.tile(np.eye(4), (T, 1, 1))
    for t in range(T):
        poses[t, :3, :3] = rotvec_to_matrix(axis * np.radians(1.5 * t)) @ R0
        poses[t, :3, 3] = [-0.15 + 0.3 * t / T, 0.05 * np.sin(t / 7.0), 1.6]
    slab_v = np.array([[x, y, z] for x in (-0.35, 0.35) for y in (-0.5, 0.5) for z in (-0.05, 0.05)])
    import trimesh

    slab = trimesh.convex.convex_hull(slab_v)
    frames, humans = [], []
    for t in range(T):
        # The occluder sweeps left to right along the line of sight; in front of the object mid-clip.
        off = -1.2 + 2.4 * t / T  # lateral offset in the object's depth plane, metres
        occ_v = np.asarray(slab.vertices) + [(poses[t, 0, 3] + off) * 1.1 / 1.6, poses[t, 1, 3] * 1.1 / 1.6, 1.1]
        ov = obj.vertices @ poses[t, :3, :3].T + poses[t, :3, 3]
        out = render(cam, [MeshInstance(ov, obj.faces, obj.vertex_colors),
                           MeshInstance(occ_v, np.asarray(slab.faces), np.full((8, 3), 120, np.uint8))])
        inst = out.instance[0]
        depth = out.depth[0].astype(np.float64)
        depth = np.where(depth > 0, depth + rng.normal(0, 1, depth.shape) * (0.003 + 0.005 * depth), 0)
        frames.append(Frame(t, out.rgb[0], depth.astype(np.float32), inst == 0, inst == 1))
        humans.append(inst == 1)
    return obj, poses, frames


def errors(obj, pred, gt, samples):
    rot = np.degrees(geodesic_angle(pred[:, :3, :3], gt[:, :3, :3]))
    tr = np.linalg.norm(pred[:, :3, 3] - gt[:, :3, 3], axis=-1) * 100
    cd = np.array([sum(chamfer(samples @ p[:3, :3].T + p[:3, 3], samples @ g[:3, :3].T + g[:3, 3])) * 100
                   for p, g in zip(pred, gt)])

    def stats(x):
        return {"mean": float(x.mean()), "median": float(np.median(x))}

    return {"rot_deg": stats(rot), "trans_cm": stats(tr), "cd_o_cm": stats(cd),
            "ok_10deg_5cm": float(np.mean((rot < 10) & (tr < 5))), "per_frame_rot_deg": rot.round(2).tolist()}


def run(args) -> dict:
    cam = Camera.from_fov(args.width, args.height, 60)
    gcfg = BuiltinPoseConfig(n_views=args.views)
    results = []
    for i, fam in enumerate(args.families.split(",")):
        rng = np.random.default_rng(100 + i)
        obj, gt, frames = make_scene(fam, 7 + i, args.frames, cam, rng)
        samples, _, _ = sample_surface(obj.vertices, obj.faces, 2000, seed=0)
        vis_frac = np.array([f.object_mask.sum() for f in frames]) / max(1, max(f.object_mask.sum() for f in frames))
        strategies = args.strategies.split(",")
        gen = CachedGenerator(BuiltinPoseGenerator(gcfg))
        t0 = time.perf_counter()
        sel = select_object_track(frames, cam, obj, gen, SelectionConfig(register_every_frame=args.paper))
        t_sel = time.perf_counter() - t0
        sel_calls = dict(gen.calls)
        row = {"family": fam, "frames": len(frames), "faces": int(len(obj.faces)), "symmetry": obj.symmetry,
               "fully_hidden_frames": int((vis_frac == 0).sum()), "visible_fraction": vis_frac.round(3).tolist(),
               "selection": errors(obj, sel.poses, gt, samples), "selection_jumps": sel.jumps,
               "selection_sources": {k: int(v) for k, v in zip(*np.unique([str(x).split(":")[0] for x in sel.source],
                                                                         return_counts=True))},
               "selection_reliable_fraction": float(sel.reliable.mean()),
               "selection_seconds": t_sel, "selection_seconds_per_frame": t_sel / len(frames),
               "selection_calls": sel_calls,
               "register_seconds_median": float(np.median(gen.register_times)) if gen.register_times else None}
        if "top1" in strategies or "tracking" in strategies:
            top1 = np.stack([gen.register(PoseObservation.from_frame(f, cam), obj).poses[0]
                             if f.object_mask.sum() >= gcfg.min_mask_px else np.eye(4) for f in frames])
            # Frames where registration is impossible (fully hidden) hold the previous top-1.
            for t in range(1, len(frames)):
                if frames[t].object_mask.sum() < gcfg.min_mask_px:
                    top1[t] = top1[t - 1]
            row["register_seconds_median"] = float(np.median(gen.register_times))
            if "top1" in strategies:
                row["top1"] = errors(obj, top1, gt, samples)
        if "tracking" in strategies:
            tracker = CachedGenerator(BuiltinPoseGenerator(gcfg))
            track = np.tile(np.eye(4), (len(frames), 1, 1))
            track[0] = top1[0]
            for t in range(1, len(frames)):
                track[t] = tracker.track(PoseObservation.from_frame(frames[t], cam), obj, track[t - 1]).poses[0]
            tt = np.array(tracker.track_times)
            row["tracking"] = errors(obj, track, gt, samples)
            row["track_seconds_per_frame"] = {"median": float(np.median(tt)), "p90": float(np.percentile(tt, 90)),
                                              "max": float(tt.max())}
        results.append(row)
        print(fam, {k: row[k]["rot_deg"]["mean"] for k in ("top1", "tracking", "selection") if k in row},
              "selection s/frame", round(row["selection_seconds_per_frame"], 3), sel_calls, flush=True)
    return {"benchmark": "object_track", "image": [args.width, args.height], "views": args.views,
            "selection_mode": "paper (register every frame)" if args.paper else "tracking-first",
            "machine": {"cpus": os.cpu_count(), "load_avg": os.getloadavg(), "python": platform.python_version()},
            "results": results}


def run_sequence(args) -> dict:
    """Selection on a slice of a synthetic sequence folder; errors against its ground truth."""
    from cari4d.io.images import read_depth
    from cari4d.io.results import load_result
    from cari4d.io.sequence import open_sequence
    from cari4d.perception.object_shape import ObjectMesh

    seq = Path(args.sequence)
    reader = open_sequence(seq)
    gt = load_result(seq / "gt" / "gt.npz").object
    n = min(args.frames, len(reader) - args.start)

    class Frames:
        def __len__(self):
            return n

        def __getitem__(self, i):
            f = reader[args.start + i]
            if args.seq_depth == "gt":
                f.depth = read_depth(seq / "gt" / "depth" / f"{args.start + i:06d}.png")
            return f

    mesh = ObjectMesh(np.asarray(gt.vertices), np.asarray(gt.faces), gt.vertex_colors, normalized=False)
    gen = CachedGenerator(BuiltinPoseGenerator(BuiltinPoseConfig(n_views=args.views)), memoise=False)
    stamps = []
    t0 = time.perf_counter()
    sel = select_object_track(Frames(), reader.camera, mesh, gen, SelectionConfig(register_every_frame=args.paper),
                              progress=lambda d, T: stamps.append(time.perf_counter()))
    dt = time.perf_counter() - t0
    samples, _, _ = sample_surface(mesh.vertices, mesh.faces, 2000, seed=0)
    per_frame = np.diff([t0] + stamps)
    tracked = [i for i, x in enumerate(sel.source) if x == "track"]
    src = [str(x).split(":")[0] for x in sel.source]
    return {"benchmark": "object_track_sequence", "sequence": str(seq), "start": args.start, "frames": n,
            "depth": args.seq_depth, "image": [reader.camera.width, reader.camera.height],
            "selection_mode": "paper (register every frame)" if args.paper else "tracking-first",
            "machine": {"cpus": os.cpu_count(), "load_avg": os.getloadavg(), "python": platform.python_version()},
            "seconds": dt, "seconds_per_frame": dt / n,
            "tracked_frame_seconds_median": float(np.median(per_frame[tracked])) if tracked else None,
            "calls": gen.calls, "sources": {k: src.count(k) for k in sorted(set(src))},
            "selection": errors(mesh, sel.poses, gt.pose[args.start : args.start + n], samples)}


def run_scale(args) -> dict:
    """Scale search on procedural objects normalised to half-extent 1, with the simulated depth estimate."""
    from cari4d.geometry.render import render_object_poses
    from cari4d.geometry.rotations import random_rotation
    from cari4d.perception.object_shape import ObjectMesh
    from cari4d.object.scale_search import ScaleSearchConfig, search_scale
    from cari4d.synth.objects import FAMILIES, make_object
    from cari4d.synth.render import DepthNoise, DepthNoiseConfig, estimate_depth

    cam = Camera.from_fov(args.scale_width, args.scale_width * 3 // 4, 60)
    # Counts calls only: every scale registers a differently scaled mesh in the same frame.
    gen = CachedGenerator(BuiltinPoseGenerator(BuiltinPoseConfig(n_views=args.scale_views, roi_size=48)), memoise=False)
    scfg = ScaleSearchConfig(fine_track=not args.scale_fine_register)
    rows = []
    for i in range(args.scale_objects):
        fam = FAMILIES[i % len(FAMILIES)]
        rng = np.random.default_rng(500 + i)
        obj = make_object(fam, 40 + i)
        half = float(np.ptp(obj.vertices, axis=0).max() / 2)
        unit = ObjectMesh(obj.vertices / half, obj.faces, obj.vertex_colors, normalized=True)
        pose = np.eye(4)
        pose[:3, :3] = random_rotation(rng, 1)[0]
        pose[:3, 3] = [0.0, 0.0, 3.0 * half / np.tan(np.radians(30))]  # the object spans about a third of the width
        out = render_object_poses(cam, obj.vertices, obj.faces, pose[None], vertex_colors=obj.vertex_colors)
        mask = out.instance[0] >= 0
        dcfg = DepthNoiseConfig()
        noise = DepthNoise.draw(rng, dcfg)
        depth = estimate_depth(out.depth[0], noise, dcfg, rng)
        t0 = time.perf_counter()
        gen.calls = {"register": 0, "track": 0}
        res = search_scale(Frame(0, out.rgb[0], depth, mask, None), cam, unit, gen, scfg)
        rows.append({"family": fam, "true_scale": half, "depth_scale_error": float(noise.scale - 1),
                     "found": res.scale, "rel_error": float(res.scale / half - 1),
                     "rel_error_vs_depth": float(res.scale / (half * noise.scale) - 1),
                     "seconds": time.perf_counter() - t0, "evaluated": len(res.curve), "calls": dict(gen.calls)})
        print(rows[-1], flush=True)
    err = np.abs([r["rel_error"] for r in rows])
    err_d = np.abs([r["rel_error_vs_depth"] for r in rows])
    return {"image": [cam.width, cam.height], "views": args.scale_views, "fine_track": scfg.fine_track,
            "seconds_per_search_median": float(np.median([r["seconds"] for r in rows])), "objects": rows,
            "within_5pct": float(np.mean(err < 0.05)), "within_5pct_vs_depth_scale": float(np.mean(err_d < 0.05)),
            "median_abs_rel_error": float(np.median(err))}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="benchmarks/results/object_track.json")
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--families", default="box,chair")
    p.add_argument("--views", type=int, default=40)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--paper", action="store_true", help="selection registers every frame (the paper)")
    p.add_argument("--sequence", default=None, help="a synthetic sequence folder instead of the rendered scenes")
    p.add_argument("--start", type=int, default=0)
    p.add_argument("--seq-depth", choices=("gt", "seq"), default="gt")
    p.add_argument("--strategies", default="top1,tracking,selection")
    p.add_argument("--scale-fine-register", action="store_true", help="scale search registers at every scale")
    p.add_argument("--scale-objects", type=int, default=0, help="also run the scale search on this many objects")
    p.add_argument("--scale-only", action="store_true")
    p.add_argument("--scale-width", type=int, default=160)
    p.add_argument("--scale-views", type=int, default=20)
    args = p.parse_args()
    if args.sequence:
        res = run_sequence(args)
        print(json.dumps({k: v for k, v in res.items() if k != "selection"}),
              {k: res["selection"][k] for k in ("rot_deg", "trans_cm", "cd_o_cm", "ok_10deg_5cm")}, flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=1))
        print("wrote", args.out)
        return
    res = {} if args.scale_only else run(args)
    if args.scale_objects:
        res["scale_search"] = run_scale(args)
        if args.scale_only and Path(args.out).exists():  # add to an existing tracking result
            res = {**json.loads(Path(args.out).read_text()), "scale_search": res["scale_search"]}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print("wrote", args.out)


if __name__ == "__main__":
    main()
