"""The monocular ``body`` depth path on real footage recorded by others: where the fitted person is.

For each video, the human stages of `cari4d run` on a bare video (docs/monocular.md), through the
project's API, on at most ``--frames`` frames from ``--start``:

1. ``open_sequence(video, InputOptions(max_size=640, object_mask=PNG))``. A bare video cannot be
   opened without frame 0's object mask, and `SequenceReader` refuses an empty one (``... is empty;
   the object must be visible and masked in frame 0``), so the script writes a PNG (to a temporary
   folder) marking a box: ``--mask-box`` (fractions of the frame; the object's box where the clip
   has an object), else a 16 x 16 pixel box in the top-left corner. The human stages DO read it:
   the mediapipe estimator re-detects on a crop around frame 0's object mask when the person it
   found is more than a torso length away from it (`perception/mediapipe_pose.py`), as in the
   CLI's human_observe stage.
2. ``make_human_estimator("mediapipe", MediapipeConfig()).estimate(frames, camera)``.
3. ``fit_body_to_observations(obs, camera, load_body_model("anny"), HumanFitConfig(steps=20,
   init_iters=100))`` (the fast preset), then ``make_track`` and ``render_body_depth`` on a few
   detected frames.

Recorded per clip: detected fraction, CPU seconds per frame of each step (``time.process_time``,
one torch thread), the fitted body's stature (rest pose, and the posed body's extent along its own
vertical axis), the person's median distance and depth, the scale drift (std of the per-frame hip
depth around a linear trend, % of its mean), the mean 2D reprojection error of the fitted
landmark joints against mediapipe's 2D landmarks with confidence >= 0.4 (px of the working
frames), the depth of the linear PnP start (`fit_init.translation_init`), an independent pinhole
reference (the distance at which a 1.70 m person is as tall as the person mask's median height in
pixels), each hand's depth in the fitted body (the object's ruler) against a pinhole depth of
mediapipe's hand alone, mediapipe's metric torso against the fitted body's, the frames where the
2D torso length jumps by over 20 % (a switch of person), and a verdict against ``--expect-m`` (the
distance range the scene makes plausible, given by the caller with ``--scene``).

The recorded run (benchmarks/results/real_footage_human.json), from the folder holding the clips
of Debian's opencv-doc 4.6.0+dfsg-12 (examples/data/vtest.avi; html/cup.mp4.gz and html/box.mp4.gz
gunzipped), with the --scene texts of the JSON:

    python benchmarks/bench_real_footage.py vtest.avi vtest.avi cup.mp4 box.mp4 --start 0 540 0 0 \\
        --mask-box 0,0,0.021,0.028 0,0,0.021,0.028 0.48,0.26,0.65,0.8 0.46,0.03,0.93,0.5 \\
        --expect-m 5,25 5,25 0.2,1.2 0.3,1.5 --scene TEXT TEXT TEXT TEXT --source TEXT \\
        --out out/real_footage_human.json

Per-clip options take one value for all clips or one per clip.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from datetime import date
from pathlib import Path

import numpy as np

REF_STATURE_M = 1.70  # the pinhole reference's adult
CONF_2D = 0.4  # the fit's 2D confidence gate (HumanFitConfig.conf_2d)


class FirstFrames:
    """Frames ``start .. start + n`` of a reader as an indexable sequence (the human estimator's input)."""

    def __init__(self, reader, start: int, n: int):
        self.reader, self.start = reader, start
        self.n = max(0, min(n, len(reader) - start))

    def __len__(self):
        return self.n

    def __getitem__(self, t: int):
        if not 0 <= t < self.n:
            raise IndexError(t)
        f = self.reader[self.start + t]
        if t != 0:  # the reader gives frame `start`'s mask only at 0; keep it on the first frame used
            f.object_mask = None
        elif self.start != 0:
            f.object_mask = self.reader.object_mask(0)
        return f


def per_clip(values, n: int, name: str) -> list:
    if values is None:
        return [None] * n
    if len(values) == 1:
        return list(values) * n
    if len(values) != n:
        raise SystemExit(f"{name} takes one value or one per video ({n}); got {len(values)}.")
    return list(values)


def write_mask_png(path: Path, width: int, height: int, box: str | None) -> list[int]:
    import cv2

    if box:
        fx0, fy0, fx1, fy1 = (float(v) for v in box.split(","))
        x0, y0, x1, y1 = int(fx0 * width), int(fy0 * height), int(np.ceil(fx1 * width)), int(np.ceil(fy1 * height))
    else:
        x0, y0, x1, y1 = 0, 0, 16, 16
    m = np.zeros((height, width), np.uint8)
    m[y0:y1, x0:x1] = 255
    cv2.imwrite(str(path), m)
    return [x0, y0, x1, y1]


def video_size(path: Path) -> tuple[int, int]:
    from cari4d.io.video import VideoReader

    v = VideoReader(path, max_size=0)
    return v.original_size


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def detrended_std_pct(z: np.ndarray) -> float | None:
    """std of z around its least-squares line, in % of its mean."""
    if len(z) < 3:
        return None
    t = np.arange(len(z), dtype=np.float64)
    res = z - np.polyval(np.polyfit(t, z, 1), t)
    return float(100.0 * res.std() / z.mean())


def stature(body, params) -> tuple[dict, np.ndarray]:
    """Vertical extent (m) of the fitted shape's rest pose, and of the posed body along its own up axis."""
    import roma
    import torch

    z = body.zero_params(1)
    z.shape = params.shape[:1].clone()
    with torch.no_grad():
        rest = body.forward(z, vertices=True).vertices[0].cpu().numpy()
    out = {"rest_pose_stature_m": float(np.ptp(rest[:, 1]))}
    return out, roma.rotvec_to_rotmat(params.global_orient.detach()).cpu().numpy()


def run_clip(path: Path, start: int, n_frames: int, box: str | None, expect: str | None, scene: str | None,
             max_size: int, body, renders: int, mask_dir: Path) -> dict:
    from cari4d.core.errors import InputError
    from cari4d.human.body_depth import render_body_depth
    from cari4d.human.fit import HumanFitConfig, fit_body_to_observations, make_track
    from cari4d.human.fit_init import translation_init
    from cari4d.human.priors import mp_joint_index
    from cari4d.io.input_options import InputOptions
    from cari4d.io.sequence import open_sequence
    from cari4d.perception.factory import make_human_estimator
    from cari4d.perception.human_pose import MP_LEFT_HIP, MP_RIGHT_HIP
    from cari4d.perception.mediapipe_pose import MediapipeConfig

    width, height = video_size(path)
    mask_png = mask_dir / f"{path.stem}_mask0.png"
    box_px = write_mask_png(mask_png, width, height, box)
    rec: dict = {"clip": path.name, "sha256": sha256(path), "scene": scene, "original_size": [width, height],
                 "start_frame": start, "object_mask_box_px": box_px}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reader = open_sequence(path, InputOptions(max_size=max_size, object_mask=str(mask_png)))
    rec["open_warnings"] = [str(w.message) for w in caught]
    cam = reader.camera
    rec.update({"clip_frames": len(reader), "fps": cam.fps, "working_size": [cam.width, cam.height],
                "camera_source": reader.camera_source, "fx_px": cam.fx,
                "hfov_deg": float(np.degrees(2 * np.arctan(cam.width / (2 * cam.fx))))})
    frames = FirstFrames(reader, start, n_frames)
    T = len(frames)
    rec["frames"] = T

    t0 = time.process_time()
    obs = make_human_estimator("mediapipe", MediapipeConfig()).estimate(frames, cam)
    rec["observe_cpu_s_per_frame"] = (time.process_time() - t0) / T
    det = np.asarray(obs.detected, bool)
    rec["detected_fraction"] = float(det.mean())
    rec["hand_detected_fraction"] = (obs.hands_conf.max(-1) >= 0.5).mean(0).round(3).tolist()  # left, right
    rec["confident_landmarks_per_detected_frame"] = (float((obs.pose_conf[det] >= CONF_2D).sum(1).mean())
                                                     if det.any() else 0)
    mask_h = [np.ptp(np.nonzero(m)[0]) + 1 for m, d in zip(obs.person_mask, det) if d and m.any()]
    rec["person_mask_height_px_median"] = float(np.median(mask_h)) if mask_h else None
    rec["pinhole_distance_of_a_1.70m_person_m"] = (float(cam.fy * REF_STATURE_M / np.median(mask_h))
                                                   if mask_h else None)

    cfg = HumanFitConfig(steps=20, init_iters=100)
    t0 = time.process_time()
    try:
        params, track = fit_body_to_observations(obs, cam, body, cfg)
    except InputError as exc:
        rec["fit_error"] = str(exc)
        rec["verdict"] = "no body: " + str(exc)
        return rec
    rec["fit_cpu_s_per_frame"] = (time.process_time() - t0) / T
    rec["fit_wall_timings_s"] = {k: round(v, 3) for k, v in cfg.timings.items()}
    t0 = time.process_time()
    track = make_track(params, body, detected=det.copy())
    rec["make_track_cpu_s_per_frame"] = (time.process_time() - t0) / T

    shp, R = stature(body, params)
    rec.update(shp)
    rec["shape"] = dict(zip(body.shape_names, params.shape[0].cpu().numpy().round(3).tolist()))
    V = np.asarray(track.vertices, np.float64)
    up = R[:, :, 1]  # the body's vertical axis in camera axes
    posed = np.array([np.ptp(V[t] @ up[t]) for t in range(T)])
    rec["posed_vertical_extent_m_median"] = float(np.median(posed[det])) if det.any() else None

    mp_idx = mp_joint_index(body)
    J = np.asarray(track.joints, np.float64)
    lm = J[:, np.where(mp_idx < 0, 0, mp_idx)]
    hip = 0.5 * (lm[:, MP_LEFT_HIP] + lm[:, MP_RIGHT_HIP])
    zd, dd = hip[det, 2], np.linalg.norm(hip[det], axis=-1)
    rec["hip_depth_m_median"] = float(np.median(zd))
    rec["hip_distance_m_median"] = float(np.median(dd))
    rec["hip_depth_m_range"] = [float(zd.min()), float(zd.max())]
    rec["hip_depth_detrended_std_pct"] = detrended_std_pct(zd)
    rec["hip_depth_frame_to_frame_abs_change_pct_median"] = (
        float(100 * np.median(np.abs(np.diff(zd)) / zd[1:])) if len(zd) > 1 else None)
    valid = (mp_idx >= 0)[None] & (obs.pose_conf >= CONF_2D) & det[:, None]
    err = np.linalg.norm(cam.project(lm) - obs.pose2d, axis=-1)
    rec["reprojection_px_mean"] = float(err[valid].mean()) if valid.any() else None
    rec["reprojection_px_median"] = float(np.median(err[valid])) if valid.any() else None
    rec["reprojection_landmarks"] = int(valid.sum())
    # Size: mediapipe's metric world torso (mid-shoulder to mid-hip) against the fitted body's; the
    # fitted body's size over mediapipe's is how much farther than the PnP start the fit puts the person.
    mid = lambda a, i, j: 0.5 * (a[:, i] + a[:, j])  # noqa: E731
    torso_mp = np.linalg.norm(mid(obs.pose3d, 11, 12) - mid(obs.pose3d, 23, 24), axis=-1)[det]
    torso_fit = np.linalg.norm(mid(lm, 11, 12) - mid(lm, 23, 24), axis=-1)[det]
    rec["torso_m_mediapipe_world_median"] = float(np.median(torso_mp))
    rec["torso_m_fitted_body_median"] = float(np.median(torso_fit))
    torso_px = np.linalg.norm(mid(obs.pose2d, 11, 12) - mid(obs.pose2d, 23, 24), axis=-1)
    idx = np.flatnonzero(det)
    step = np.abs(np.diff(torso_px[idx])) / np.maximum(torso_px[idx][1:], 1.0)
    rec["torso_px_jumps_over_20pct_at"] = (idx[1:][step > 0.2]).tolist()  # a switch of person, or two merged
    rec.update(hand_rulers(obs, track, body, cam))
    w = np.where(obs.pose_conf >= CONF_2D, obs.pose_conf, 0.0) * (mp_idx >= 0)[None]
    H0 = translation_init(obs, cam, obs.pose3d.astype(np.float64), np.maximum(w, 1e-3 * (mp_idx >= 0)[None]))
    rec["pnp_init_hip_depth_m_median"] = float(np.median(H0[det, 2]))

    picks = np.flatnonzero(det)[np.linspace(0, det.sum() - 1, min(renders, int(det.sum()))).astype(int)]
    t0 = time.process_time()
    maps = [render_body_depth(track.vertices[t], track.faces, cam, obs.person_mask[t]) for t in picks]
    rec["render_cpu_s_per_frame"] = (time.process_time() - t0) / len(picks)
    iou, med = [], []
    for t, d in zip(picks, maps):
        sil = render_body_depth(track.vertices[t], track.faces, cam, None) > 0
        m = obs.person_mask[t]
        iou.append(float((sil & m).sum() / max((sil | m).sum(), 1)))
        med.append(float(np.median(d[d > 0])) if (d > 0).any() else None)
    rec["rendered_frames"] = picks.tolist()
    rec["body_vs_person_mask_iou"] = [round(v, 3) for v in iou]
    rec["body_depth_median_m"] = [None if v is None else round(v, 3) for v in med]
    rec["body_depth_valid_px"] = [int((d > 0).sum()) for d in maps]
    rec["verdict"] = verdict(rec, expect)
    return rec


def hand_rulers(obs, track, body, cam) -> dict:
    """Each hand's depth in the fitted body (`body_depth.hand_centres`, the object's ruler) against a
    pinhole depth of mediapipe's hand alone: f x palm bone length in its metric hand world landmarks
    over the bone's length in pixels, the least foreshortened of the palm's bones (the smallest depth)."""
    from cari4d.human.body_depth import hand_centres

    centres = hand_centres(track, body)  # (T, 2, 3)
    f = 0.5 * (cam.fx + cam.fy)
    bones = [(0, 5), (0, 9), (0, 13), (0, 17), (5, 17)]
    out = {}
    for s, side in enumerate(("left", "right")):
        ok = obs.hands_conf[:, s].min(-1) >= 0.5
        if obs.hands3d is None or not ok.any():
            continue
        h2, h3 = obs.hands2d[ok, s].astype(np.float64), obs.hands3d[ok, s].astype(np.float64)
        L2 = np.stack([np.linalg.norm(h2[:, a] - h2[:, b], axis=-1) for a, b in bones], -1)
        L3 = np.stack([np.linalg.norm(h3[:, a] - h3[:, b], axis=-1) for a, b in bones], -1)
        z = (f * L3 / np.maximum(L2, 1.0)).min(-1)
        out[f"{side}_hand_frames"] = int(ok.sum())
        out[f"{side}_hand_pinhole_depth_m_median"] = float(np.median(z))
        out[f"{side}_hand_fitted_body_depth_m_median"] = float(np.median(centres[ok, s, 2]))
    return out


def verdict(rec: dict, expect: str | None) -> str:
    parts = []
    dist = rec["hip_distance_m_median"]
    if expect:
        lo, hi = (float(v) for v in expect.split(","))
        ok = lo <= dist <= hi
        parts.append(f"distance {dist:.2f} m {'inside' if ok else 'OUTSIDE'} the scene's plausible {lo:g}-{hi:g} m")
    ref = rec.get("pinhole_distance_of_a_1.70m_person_m")
    if ref:
        parts.append(f"{100 * (dist / ref - 1):+.0f} % from the mask-height pinhole reference {ref:.2f} m")
    st = rec["rest_pose_stature_m"]
    parts.append(f"stature {st:.2f} m {'adult' if 1.45 <= st <= 2.0 else 'NOT adult'}")
    for side in ("left", "right"):
        zh, zb = rec.get(f"{side}_hand_pinhole_depth_m_median"), rec.get(f"{side}_hand_fitted_body_depth_m_median")
        if zh and zb:
            parts.append(f"{side} hand of the body at {zb:.2f} m, the hand alone at {zh:.2f} m ({zb / zh:.1f}x)")
    if rec["torso_px_jumps_over_20pct_at"]:
        parts.append(f"2D torso jumps > 20 % at frames {rec['torso_px_jumps_over_20pct_at']} (person switch "
                     "or two people merged)")
    drift = rec["hip_depth_detrended_std_pct"]
    if drift is not None:
        parts.append(f"scale drift {drift:.1f} %")
    return "; ".join(parts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("videos", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, default=Path("out/real_footage_human.json"))
    ap.add_argument("--start", nargs="+", type=int, help="first frame used, per clip (default 0)")
    ap.add_argument("--frames", type=int, default=90, help="frames per clip from --start (default 90)")
    ap.add_argument("--mask-box", nargs="+", help="frame-0 object box x0,y0,x1,y1 in fractions of the frame, "
                    "per clip (default: a 16 x 16 px box in the top-left corner)")
    ap.add_argument("--expect-m", nargs="+", help="plausible person distance lo,hi in metres, per clip")
    ap.add_argument("--scene", nargs="+", help="what the clip shows, per clip")
    ap.add_argument("--source", default=None, help="where the clips come from (package and version)")
    ap.add_argument("--max-size", type=int, default=640)
    ap.add_argument("--renders", type=int, default=5, help="body depth renders per clip")
    args = ap.parse_args()
    n = len(args.videos)
    starts = [s or 0 for s in per_clip(args.start, n, "--start")]
    boxes, expects = per_clip(args.mask_box, n, "--mask-box"), per_clip(args.expect_m, n, "--expect-m")
    scenes = per_clip(args.scene, n, "--scene")

    import torch

    from cari4d.body import load_body_model
    from cari4d.core.threads import torch_threads

    t0 = time.process_time()
    body = load_body_model("anny")
    load_s = time.process_time() - t0
    clips = []
    with torch_threads(1), tempfile.TemporaryDirectory() as tmp:
        for path, start, box, expect, scene in zip(args.videos, starts, boxes, expects, scenes):
            try:
                rec = run_clip(path, start, args.frames, box, expect, scene, args.max_size, body, args.renders,
                               Path(tmp))
            except Exception as exc:  # a crash is a finding: record it and go on
                rec = {"clip": path.name, "start_frame": start, "scene": scene,
                       "crash": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
            print(json.dumps(rec, indent=1), flush=True)
            clips.append(rec)
    repo = Path(__file__).resolve().parents[1]  # the clips may be anywhere: ask the script's own checkout
    git = lambda *a: subprocess.run(["git", *a], capture_output=True, text=True, cwd=repo).stdout.strip()  # noqa: E731
    commit = git("rev-parse", "--short", "HEAD")
    src_dirty = bool(git("status", "--porcelain", "--", "src"))
    res = {"benchmark": "real_footage_human", "commit": commit, "src_uncommitted_changes": src_dirty,
           "date": str(date.today()),
           "machine": f"{platform.processor() or platform.machine()}, torch threads 1",
           "python": sys.version.split()[0], "torch": torch.__version__, "source": args.source,
           "pipeline": "mediapipe -> fit_body_to_observations(HumanFitConfig(steps=20, init_iters=100)) -> "
                       "make_track -> render_body_depth; anny body model",
           "body_model_load_cpu_s": load_s, "max_size": args.max_size, "frames_per_clip": args.frames,
           "clips": clips}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
