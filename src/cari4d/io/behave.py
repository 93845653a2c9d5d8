"""BEHAVE (Bhatnagar et al., CVPR 2022) -> our sequence folder + gt/gt.npz, for one chosen camera.

Two releases are supported (docs/datasets.md lists the files):

- 1 fps frames (`convert_behave_frames`): ``sequences/<seq>/info.json`` and one folder per key frame
  ``t0003.000/`` with ``k<c>.color.jpg``, ``k<c>.depth.png`` (millimetres, pixel-aligned with colour),
  ``k<c>.person_mask.jpg``, ``k<c>.obj_rend_mask.jpg``, ``person/fit02/person_fit.ply`` (SMPL-H mesh)
  and ``<obj>/fit01/<obj>_fit.ply`` (+ ``<obj>_fit.pkl`` with ``angle``/``trans``), plus ``calibs/``.
- 30 fps videos (`convert_behave_video`): ``<seq>.<c>.color.mp4`` with ``<seq>.<c>.time.json``
  (``{"color": [microseconds, ...]}``) and the parameter release ``<seq>/object_fit_all.npz``
  (``angles``, ``trans``, ``frame_times``) and ``<seq>/smpl_fit_all.npz`` (``poses`` (T, 156),
  ``betas``, ``trans``, ``frame_times``). The human ground truth needs the user's SMPL-H model file
  (``smplh_model``); without it the 1 fps per-frame meshes (``frames_dir``) give the human on key frames.

All BEHAVE fits live in the "world" frame, which is colour camera k1's; camera c's
``calibs/<Date>/config/<c>/config.json`` holds its local-to-world rotation and translation, so a
world point p is ``R^T (p - t)`` in camera c. Object fit parameters move the *centred* template:
``v_world = R(angle) v + trans``. Lens distortion is ignored (Kinect colour distortion is small).

The helpers shared with the InterCap and RHOBIN converters are in `cari4d.io.conversion`.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cari4d.core.errors import InputError
from cari4d.core.types import Camera, Frame
from cari4d.io.conversion import (
    first_existing,
    gt_track,
    load_joint_regressor,
    load_pickle,
    pose_from_vertices,
    read_json,
    read_mask_any,
    read_mesh,
    rigid,
    rotvec_to_matrix,
    smplh_meshes,
    to_camera,
    write_converted,
)

# ----------------------------------------------------------------------------------------------
# BEHAVE


def behave_camera(intrinsics_dir: Path, cam: int, fps: float) -> Camera:
    """Colour intrinsics of Kinect ``cam`` from ``calibs/intrinsics/<cam>/calibration.json``."""
    c = read_json(Path(intrinsics_dir) / str(cam) / "calibration.json")["color"]
    return Camera(float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"]), int(c["width"]),
                  int(c["height"]), fps)


def behave_world_to_camera(config_dir: Path, cam: int) -> np.ndarray:
    """(4, 4) world (= k1 colour) -> camera ``cam`` from ``calibs/<Date>/config/<cam>/config.json``."""
    d = read_json(Path(config_dir) / str(cam) / "config.json")
    R = np.asarray(d["rotation"], np.float64).reshape(3, 3)
    t = np.asarray(d["translation"], np.float64)
    return rigid(R.T, -R.T @ t)


def _behave_calib_dirs(seq_dir: Path, info: dict, calibs_dir: Path | None) -> tuple[Path, Path]:
    if calibs_dir is not None:
        date = seq_dir.name.split("_")[0]
        return Path(calibs_dir) / date / "config", Path(calibs_dir) / "intrinsics"
    return (seq_dir / info["config"]).resolve(), (seq_dir / info["intrinsic"]).resolve()


def _frame_time(name: str) -> float:
    return float(name[1:])


def behave_frame_folders(seq_dir: Path) -> list[Path]:
    """The key-frame folders ``t*.*`` of a 1 fps sequence in time order."""
    folders = [p for p in Path(seq_dir).iterdir() if p.is_dir() and re.fullmatch(r"t\d+\.\d+", p.name)]
    return sorted(folders, key=lambda p: _frame_time(p.name))


def _behave_object_fit(folder: Path, obj: str) -> tuple[Path, Path | None]:
    fit = folder / obj / "fit01"
    return fit / f"{obj}_fit.ply", first_existing(fit / f"{obj}_fit.pkl")


def convert_behave_frames(seq_dir: str | Path, out_dir: str | Path, camera: int = 1,
                          calibs_dir: str | Path | None = None, smplh_model: str | Path | None = None,
                          scale: float = 1.0, max_frames: int | None = None, video: bool = False,
                          symmetry: str = "none") -> Path:
    """Convert a BEHAVE 1 fps sequence folder, seen from Kinect ``camera`` (0-3), into ``out_dir``.

    The output has one frame per key frame that has colour and both fits (fps = 1). Ground truth:
    the per-frame SMPL-H meshes (``person/fit02/person_fit.ply``) and the object template (taken from
    the first fit, in BEHAVE's centred template frame when ``<obj>_fit.pkl`` is present) with its
    pose per frame; joints are regressed when ``smplh_model`` (an SMPL-H .npz/.pkl) is given,
    otherwise only the fingertips are known. ``scale`` resizes the images (BEHAVE is 2048x1536).
    """
    seq_dir, out_dir = Path(seq_dir), Path(out_dir)
    info = read_json(seq_dir / "info.json")
    obj = str(info["cat"])
    config_dir, intr_dir = _behave_calib_dirs(seq_dir, info, None if calibs_dir is None else Path(calibs_dir))
    cam = behave_camera(intr_dir, camera, fps=1.0)
    w2c = behave_world_to_camera(config_dir, camera)
    regressor = None if smplh_model is None else load_joint_regressor(Path(smplh_model))

    folders = []
    for f in behave_frame_folders(seq_dir):
        ply, _ = _behave_object_fit(f, obj)
        if (f / f"k{camera}.color.jpg").is_file() and (f / "person/fit02/person_fit.ply").is_file() and ply.is_file():
            folders.append(f)
        else:
            warnings.warn(f"{f.name}: colour or fits missing, frame skipped", stacklevel=2)
    if max_frames is not None:
        folders = folders[:max_frames]
    if not folders:
        raise InputError(f"{seq_dir} has no key frame with k{camera}.color.jpg and both fits; "
                         "is it a BEHAVE 1 fps sequence folder?")

    human_v, human_f, obj_world = [], None, []
    for f in folders:
        v, faces = read_mesh(f / "person/fit02/person_fit.ply")
        human_v.append(to_camera(v, w2c))
        human_f = faces if human_f is None else human_f
    ply0, pkl0 = _behave_object_fit(folders[0], obj)
    v0, obj_faces = read_mesh(ply0)
    if pkl0 is not None:
        fit = load_pickle(pkl0)
        R0 = rotvec_to_matrix(np.asarray(fit["angle"]))
        template = (v0 - np.asarray(fit["trans"], np.float64).reshape(3)) @ R0
    else:
        template = v0 - v0.mean(0)
    for f in folders:
        ply, pkl = _behave_object_fit(f, obj)
        if pkl is not None:
            fit = load_pickle(pkl)
            P = rigid(rotvec_to_matrix(np.asarray(fit["angle"])), np.asarray(fit["trans"], np.float64).reshape(3))
        else:
            P = pose_from_vertices(template, read_mesh(ply)[0])
        obj_world.append(w2c @ P)
    gt = gt_track(np.arange(len(folders)), np.stack(human_v), human_f, template, obj_faces, np.stack(obj_world),
                  body_model="smplh", regressor=regressor, symmetry=symmetry)

    def frames() -> Iterator[Frame]:
        from cari4d.io.images import read_depth, read_rgb

        for i, f in enumerate(folders):
            rgb = read_rgb(f / f"k{camera}.color.jpg")
            depth_path = f / f"k{camera}.depth.png"
            depth = read_depth(depth_path) if depth_path.is_file() else None
            if depth is not None and depth.shape != rgb.shape[:2]:
                warnings.warn(f"{depth_path} is {depth.shape}, not aligned with colour {rgb.shape[:2]}; depth dropped",
                              stacklevel=2)
                depth = None
            om = first_existing(f / f"k{camera}.obj_rend_mask.jpg", f / f"k{camera}.obj_rend_mask.png")
            hm = first_existing(f / f"k{camera}.person_mask.jpg", f / f"k{camera}.person_mask.png")
            yield Frame(i, rgb, depth, None if om is None else read_mask_any(om),
                        None if hm is None else read_mask_any(hm))

    return write_converted(out_dir, cam, frames(), gt, scale=scale, video=video, object_mesh=(template, obj_faces))


def _frame_times(arr) -> np.ndarray:
    """BEHAVE frame_times ('t0003.033' strings) -> seconds."""
    return np.array([_frame_time(str(x)) for x in np.asarray(arr).ravel()])


def _video_ground_truth(seq: str, params_dir: Path, obj_t, keep, out_idx, w2c, template, obj_pose,
                        smplh_model, frames_dir, symmetry: str):
    """The 30 fps release's ground truth: the human from SMPL-H parameters (``smplh_model``) or from
    the 1 fps meshes of ``frames_dir`` on the key frames, and the object posed by its fits."""
    tv, tf = template
    if smplh_model is not None:
        sp = np.load(params_dir / seq / "smpl_fit_all.npz")
        if not np.allclose(_frame_times(sp["frame_times"]), obj_t):
            raise InputError(f"{seq}: smpl_fit_all.npz and object_fit_all.npz have different frame_times.")
        verts, faces, regressor = smplh_meshes(Path(smplh_model), sp["poses"][keep], sp["betas"][keep],
                                               sp["trans"][keep])
        gt = gt_track(out_idx, to_camera(verts, w2c), faces, tv, tf, obj_pose, "smplh", regressor, symmetry)
    elif frames_dir is not None:
        folders = {round(_frame_time(f.name), 3): f for f in behave_frame_folders(Path(frames_dir))}
        sel = [i for i, tt in enumerate(obj_t[keep]) if round(tt, 3) in folders
               and (folders[round(tt, 3)] / "person/fit02/person_fit.ply").is_file()]
        if not sel:
            raise InputError(f"no key frame of {frames_dir} matches the annotated times of {seq}.")
        meshes = [read_mesh(folders[round(obj_t[keep][i], 3)] / "person/fit02/person_fit.ply") for i in sel]
        hv = to_camera(np.stack([m[0] for m in meshes]), w2c)
        gt = gt_track(out_idx[sel], hv, meshes[0][1], tv, tf, obj_pose[sel], "smplh", None, symmetry)
    else:
        raise InputError("BEHAVE 30 fps human ground truth needs smplh_model= (the SMPL-H model file) or "
                         "frames_dir= (the sequence's 1 fps folder with person/fit02/person_fit.ply).")
    return gt


def convert_behave_video(video_dir: str | Path, params_dir: str | Path, seq: str, out_dir: str | Path,
                         calibs_dir: str | Path, objects_dir: str | Path, camera: int = 1,
                         masks_dir: str | Path | None = None, frames_dir: str | Path | None = None,
                         smplh_model: str | Path | None = None, scale: float = 1.0,
                         max_frames: int | None = None, symmetry: str = "none") -> Path:
    """Convert a BEHAVE 30 fps sequence ``seq`` (e.g. ``Date03_Sub03_chairwood_hand``) for ``camera``.

    Inputs: ``video_dir/<seq>.<camera>.color.mp4`` + ``.time.json``; ``params_dir/<seq>/
    object_fit_all.npz`` (+ ``smpl_fit_all.npz``); ``calibs_dir`` (``<Date>/config``, ``intrinsics``);
    ``objects_dir/<obj>/<obj>_f*.ply`` (the simplified template the fits were made with). Optional
    masks ``masks_dir/<seq>/<t>/k<c>.person_mask.*``, ``k<c>.obj_rend_mask.*``. The output holds every
    video frame from the first to the last annotated one (``max_frames`` caps it); the ground truth
    holds the annotated frames. Human ground truth: SMPL-H meshes from ``smpl_fit_all.npz`` when
    ``smplh_model`` is given, otherwise the 1 fps meshes of ``frames_dir`` (the sequence's 1 fps
    folder) on the key frames.
    """
    from cari4d.io.video import VideoReader

    video_dir, params_dir, calibs_dir = Path(video_dir), Path(params_dir), Path(calibs_dir)
    parts = seq.split("_")
    if len(parts) < 3:
        raise InputError(f"{seq!r} is not a BEHAVE sequence name like Date03_Sub03_chairwood_hand.")
    date, obj = parts[0], parts[2]
    video_path = video_dir / f"{seq}.{camera}.color.mp4"
    times_us = np.asarray(read_json(video_dir / f"{seq}.{camera}.time.json")["color"], np.float64)
    video_t = times_us / 1e6
    op = np.load(params_dir / seq / "object_fit_all.npz")
    obj_t = _frame_times(op["frame_times"])
    video_idx = np.abs(video_t[None, :] - obj_t[:, None]).argmin(1)  # nearest video frame per annotation
    first = int(video_idx.min())
    last = int(video_idx.max()) if max_frames is None else min(int(video_idx.max()), first + max_frames - 1)
    keep = video_idx <= last
    out_idx = video_idx[keep] - first

    templates = sorted(Path(objects_dir, obj).glob(f"{obj}*_f*.ply"))
    if not templates:
        raise InputError(f"no simplified template {objects_dir}/{obj}/{obj}_f*.ply; download BEHAVE's objects.zip.")
    tv, tf = read_mesh(templates[0])
    tv = tv - tv.mean(0)  # the fits move the centred template
    w2c = behave_world_to_camera(calibs_dir / date / "config", camera)
    pose_world = rigid(rotvec_to_matrix(op["angles"][keep]), op["trans"][keep])
    obj_pose = w2c[None] @ pose_world

    gt = _video_ground_truth(seq, Path(params_dir), obj_t, keep, out_idx, w2c, (tv, tf), obj_pose,
                             smplh_model, frames_dir, symmetry)

    cam = behave_camera(calibs_dir / "intrinsics", camera, fps=30.0)
    mask_folders = {}
    if masks_dir is not None and (Path(masks_dir) / seq).is_dir():
        mask_folders = {round(_frame_time(f.name), 3): f for f in behave_frame_folders(Path(masks_dir) / seq)}

    def frames() -> Iterator[Frame]:
        reader = VideoReader(video_path)
        try:
            for k in range(first, last + 1):
                mf = mask_folders.get(round(float(video_t[k]), 3))
                if mf is None and mask_folders:
                    # Mask folders are named by annotation time; match the nearest within half a frame.
                    near = min(mask_folders, key=lambda tt: abs(tt - video_t[k]))
                    mf = mask_folders[near] if abs(near - video_t[k]) < 0.017 else None
                om = hm = None
                if mf is not None:
                    p = first_existing(mf / f"k{camera}.obj_rend_mask.png", mf / f"k{camera}.obj_rend_mask.jpg")
                    om = None if p is None else read_mask_any(p)
                    p = first_existing(mf / f"k{camera}.person_mask.png", mf / f"k{camera}.person_mask.jpg")
                    hm = None if p is None else read_mask_any(p)
                if k == first and om is None:
                    warnings.warn(f"no object mask for the first frame of {seq} (camera {camera}); add "
                                  "masks/object/000000.png before running the pipeline", stacklevel=2)
                yield Frame(k - first, reader[k], None, om, hm)
        finally:
            reader.close()

    return write_converted(Path(out_dir), cam, frames(), gt, scale=scale, object_mesh=(tv, tf))
