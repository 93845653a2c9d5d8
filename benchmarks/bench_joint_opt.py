"""Speed of the contact-aware joint optimisation (issue 9): 300 frames, 3 000 steps.

A synthetic scene: the anny body waving its right arm, a 20 cm box held in the right hand
(contact on), 2D keypoints from the projected joints with 2 px noise, object masks from the
projected box silhouette at 640x480, object poses with 1 cm / 3 deg jitter. Prints and writes a
JSON with seconds in total and per term (forward of each term; the backward pass and the Adam
step are one shared entry), per-step milliseconds (wall and CPU) and, for a reduced ``--steps``
run, the extrapolation to 3 000 steps per phase (steps before / in the penetration phase and the
extra cost of the pair refreshes, so a short run extrapolates with the full run's phase mix).
`run` takes the optimiser as arguments, so two implementations can be timed in one process.

    PYTHONPATH=src python benchmarks/bench_joint_opt.py --steps 3000 --device cpu   # -> benchmarks/results/joint_opt.json
    PYTHONPATH=src python benchmarks/bench_joint_opt.py --device cuda   # no code change needed
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import replace

import numpy as np


def make_scene(bm, T: int, device: str, seed: int = 0):
    import torch
    import trimesh
    from scipy.spatial import Delaunay

    from cari4d.joint.optimization import Keypoints2D
    from cari4d.core.types import Camera, ObjectTrack

    rng = np.random.default_rng(seed)
    cam = Camera.from_fov(640, 480, 60.0)
    p = bm.zero_params(T)
    t = np.arange(T) / 30.0
    pose = np.zeros((T, len(bm.pose_joint_names), 3))
    ua = bm.pose_joint_names.index("upperarm01.R")
    la = bm.pose_joint_names.index("lowerarm01.R")
    pose[:, ua, 2] = -0.8 + 0.3 * np.sin(2 * np.pi * 0.5 * t)  # lift the right arm and wave it
    pose[:, la, 0] = -0.6 + 0.2 * np.sin(2 * np.pi * 0.7 * t)
    p = replace(p, body_pose=torch.tensor(pose, dtype=torch.float32, device=device),
                transl=torch.tensor([[0.0, 0.0, 2.5]], device=device).repeat(T, 1))
    with torch.no_grad():
        J = bm.forward(p, vertices=False).joints.cpu().numpy()
    palm = J[:, bm.palm_index("right")]
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    V = np.asarray(box.vertices)
    true = np.tile(np.eye(4), (T, 1, 1))
    true[:, :3, 3] = palm + [-0.1, 0.0, 0.0]
    masks = np.zeros((T, cam.height, cam.width), bool)
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    grid = np.stack([u.ravel(), v.ravel()], -1)
    for i in range(T):
        uv = cam.project(V + true[i, :3, 3])
        masks[i] = (Delaunay(uv).find_simplex(grid) >= 0).reshape(cam.size)
    init = true.copy()
    init[:, :3, 3] += rng.normal(0, 0.01, (T, 3))
    import roma

    jit = roma.rotvec_to_rotmat(torch.tensor(rng.normal(0, np.deg2rad(3) / np.sqrt(3), (T, 3)))).numpy()
    init[:, :3, :3] = jit @ init[:, :3, :3]
    obj = ObjectTrack(V, np.asarray(box.faces), init)
    kp_idx = np.asarray(bm.mediapipe_pose_indices())
    kp_idx = kp_idx[kp_idx >= 0]
    uv = cam.project(J[:, kp_idx]) + rng.normal(0, 2.0, (T, len(kp_idx), 2))
    obs = Keypoints2D(uv.astype(np.float32), np.full(uv.shape[:2], 0.9, np.float32), kp_idx)
    contacts = np.tile([0.0, 1.0], (T, 1))
    return p, obj, contacts, cam, obs, masks


def step_clock():
    """A ``progress`` callback that records the wall and CPU (process) time after every step;
    on a shared machine the CPU time is the steadier measure."""
    stamps = [(time.perf_counter(), time.process_time())]

    def progress(step, n):
        stamps.append((time.perf_counter(), time.process_time()))

    return progress, stamps


def extrapolate(stamps, n_steps: int, cfg, target_steps: int = 3000, clock: int = 0) -> dict:
    """Per-phase step costs from per-step wall times and their extrapolation to ``target_steps``.

    Steps before the penetration phase, steps inside it, and the extra time of the steps that
    refresh the penetration pairs are timed separately, so that a short run extrapolates with the
    phase mix and refresh count of the full run."""
    dt = np.diff(np.asarray(stamps)[:, clock])
    pen_start = int(round(n_steps * (1.0 - cfg.pen_last_fraction)))
    pre, pen = dt[:pen_start], dt[pen_start:]
    is_ref = (np.arange(len(pen)) % cfg.pen_refresh_steps) == 0
    pen_plain = float(np.median(pen[~is_ref])) if (~is_ref).any() else 0.0
    refresh = float(np.mean(pen[is_ref]) - pen_plain) if is_ref.any() else 0.0
    pre_med = float(np.median(pre)) if len(pre) else 0.0
    t_pen = int(round(target_steps * cfg.pen_last_fraction))
    n_ref = -(-t_pen // cfg.pen_refresh_steps)
    return {"ms_per_step_before_pen": 1000 * pre_med, "ms_per_step_pen": 1000 * pen_plain,
            "seconds_per_pair_refresh": refresh,
            "extrapolated_loop_seconds": pre_med * (target_steps - t_pen) + pen_plain * t_pen + refresh * n_ref}


def run(optimize_joint, JointOptConfig, bm, scene, steps, device, threads, **over):
    p, obj, contacts, cam, obs, masks = scene
    cfg = JointOptConfig(n_steps=steps, early_stop=False, profile=True, device=device,
                         cpu_threads=threads or None, **over)
    progress, stamps = step_clock()
    t1 = time.perf_counter()
    res = optimize_joint(p, bm, obj, contacts, cam, obs2d=obs, object_masks=masks, cfg=cfg, progress=progress)
    total = time.perf_counter() - t1
    tm = res.timings
    fixed = tm.get("setup", 0.0) + tm.get("outputs", 0.0)
    ex = extrapolate(stamps, res.steps_run, cfg)
    ex_cpu = {"cpu_" + k: v for k, v in extrapolate(stamps, res.steps_run, cfg, clock=1).items()}
    return res, {
        "steps": res.steps_run, "seconds_total": total, "seconds_setup": tm.get("setup", 0.0),
        "seconds_outputs": tm.get("outputs", 0.0), "seconds_loop": tm["loop"],
        "ms_per_step": 1000.0 * tm["loop"] / res.steps_run,
        "seconds_per_term": {k: v for k, v in tm.items() if k not in ("setup", "loop", "outputs")},
        **ex, "extrapolated_seconds_3000_steps": fixed + ex["extrapolated_loop_seconds"], **ex_cpu,
        "cpu_seconds_loop": stamps[-1][1] - stamps[0][1],
        "extrapolated": res.steps_run != 3000, "target_seconds": 180.0,
        "pen_pairs_last_refresh": getattr(getattr(res, "pen_pairs", None), "num_pairs", None),
        "proxy_segments": res.capsules.num_segments if res.capsules is not None else 0,
        "final_loss": {k: v[-1] for k, v in res.loss_log.items() if k not in ("step", "lr")},
        "first_loss": {k: v[0] for k, v in res.loss_log.items() if k not in ("step", "lr")},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads during the loop (0 = torch's)")
    ap.add_argument("--compare", default=None, metavar="KEY=VALUE[,KEY=VALUE]",
                    help="also run with these JointOptConfig overrides in the same process, e.g. w_hand_pen=0")
    ap.add_argument("--out", default="benchmarks/results/joint_opt.json")
    args = ap.parse_args()

    import torch

    from cari4d.body import load_body_model
    from cari4d.joint.optimization import JointOptConfig, optimize_joint

    t0 = time.perf_counter()
    bm = load_body_model("anny", device=args.device)
    scene = make_scene(bm, args.frames, args.device)
    t_scene = time.perf_counter() - t0
    _, r = run(optimize_joint, JointOptConfig, bm, scene, args.steps, args.device, args.threads)
    out = {"frames": args.frames, "device": args.device, "torch_threads": args.threads, "torch": torch.__version__,
           "machine": platform.processor() or platform.machine(), "seconds_scene_build": t_scene, **r}
    if args.compare:
        over = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in args.compare.split(","))}
        _, c = run(optimize_joint, JointOptConfig, bm, scene, args.steps, args.device, args.threads, **over)
        out["compare"] = {"overrides": over, **c,
                          "ratio_default_over_compare_total": r["seconds_total"] / c["seconds_total"],
                          "ratio_default_over_compare_cpu_loop": r["cpu_seconds_loop"] / c["cpu_seconds_loop"]}
    print(json.dumps(out, indent=2))
    with open(args.out, "w") as f:
        json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
