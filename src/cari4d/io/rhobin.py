"""RHOBIN challenge (CVPR'24 workshop) video-tracking samples -> our sequence folder + gt/gt.npz.

A split folder holds per video id (docs/datasets.md): ``<id>.mp4`` (RGB), ``<id>_hum_mask.mp4``,
``<id>_obj_mask.mp4`` (mask videos), ``<id>_metadata.pkl`` (gender, object name) and ``<id>_gt.pkl``
with ``smplh_poses`` (T, 156), ``smplh_betas`` (T, 10), ``smplh_trans`` (T, 3), ``obj_rot``
(T, 3, 3), ``obj_trans`` (T, 3), in the video's camera frame; object templates come from the
challenge's ``ref_hoi`` pickle (``data["templates"][<obj>]`` with ``verts``, ``faces``), posed as
``R v + t``. The human is given only as parameters, so the user's SMPL-H model file (of the
subject's gender) is required, and the intrinsics of the view (not in the package) are passed as a
camera.json (our format) or a `Camera`.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cari4d.core.errors import InputError
from cari4d.io.conversion import gt_track, load_pickle, read_json, read_mesh, rigid, smplh_meshes, write_converted
from cari4d.core.types import Camera, Frame


def read_metadata(path: Path) -> dict:
    """``{"gender", "obj_name"}`` from a RHOBIN metadata pickle (a dict, or a (dataset, gender, object) tuple)."""
    m = load_pickle(path)
    if isinstance(m, dict):
        gender = next((m[k] for k in ("gender", "sex") if k in m), None)
        obj = next((m[k] for k in ("obj_name", "object", "obj", "object_name", "cat") if k in m), None)
    elif isinstance(m, (list, tuple)) and len(m) >= 3:
        gender, obj = m[1], m[2]
    else:
        gender = obj = None
    if obj is None:
        raise InputError(f"{path} does not name the object (expected a dict with 'obj_name' or a "
                         "(dataset, gender, object) tuple).")
    return {"gender": None if gender is None else str(gender), "obj_name": str(obj)}


def load_template(templates: str | Path, obj_name: str) -> tuple[np.ndarray, np.ndarray]:
    """Object template: a mesh file, or a pickle ``{"templates": {obj: {"verts", "faces"}}}`` (or the inner dict)."""
    templates = Path(templates)
    if templates.suffix.lower() in (".ply", ".obj", ".glb", ".off"):
        return read_mesh(templates)
    d = load_pickle(templates)
    d = d.get("templates", d) if isinstance(d, dict) else d
    if not isinstance(d, dict) or obj_name not in d:
        raise InputError(f"{templates} has no template for object {obj_name!r}.")
    t = d[obj_name]
    return np.asarray(t["verts"], np.float64), np.asarray(t["faces"], np.int64)


def _camera(camera: Camera | str | Path, width: int, height: int) -> Camera:
    if isinstance(camera, Camera):
        return camera
    d = read_json(Path(camera))
    return Camera(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d.get("width", width)),
                  int(d.get("height", height)), float(d.get("fps", 30.0)))


def convert_rhobin_video(split_dir: str | Path, video_id: str, out_dir: str | Path, camera: Camera | str | Path,
                         templates: str | Path, smplh_model: str | Path, scale: float = 1.0,
                         max_frames: int | None = None, symmetry: str = "none") -> Path:
    """Convert RHOBIN video ``video_id`` of ``split_dir`` (train/val; test has no GT) into ``out_dir``."""
    from cari4d.io.video import VideoReader

    split_dir = Path(split_dir)
    video = split_dir / f"{video_id}.mp4"
    if not video.is_file():
        raise InputError(f"{video} does not exist; check the split folder and video id.")
    meta = read_metadata(split_dir / f"{video_id}_metadata.pkl")
    gt_raw = load_pickle(split_dir / f"{video_id}_gt.pkl")
    missing = {"smplh_poses", "smplh_betas", "smplh_trans", "obj_rot", "obj_trans"} - set(gt_raw)
    if missing:
        raise InputError(f"{video_id}_gt.pkl lacks {sorted(missing)}; it is not a RHOBIN tracking GT file.")
    rgb = VideoReader(video)
    masks_h, masks_o = (VideoReader(split_dir / f"{video_id}_{k}_mask.mp4") for k in ("hum", "obj"))
    T = min(len(rgb), len(gt_raw["obj_rot"]))
    if max_frames is not None:
        T = min(T, max_frames)
    h, w = rgb[0].shape[:2]
    cam = _camera(camera, w, h)
    if (cam.width, cam.height) != (w, h):
        raise InputError(f"camera is {cam.width}x{cam.height} but {video.name} is {w}x{h}.")

    tv, tf = load_template(templates, meta["obj_name"])
    pose = rigid(np.asarray(gt_raw["obj_rot"], np.float64)[:T], np.asarray(gt_raw["obj_trans"], np.float64)[:T])
    verts, faces, reg = smplh_meshes(Path(smplh_model), np.asarray(gt_raw["smplh_poses"])[:T],
                                     np.asarray(gt_raw["smplh_betas"])[:T], np.asarray(gt_raw["smplh_trans"])[:T])
    gt = gt_track(np.arange(T), verts, faces, tv, tf, pose, "smplh", reg, symmetry)

    def frames() -> Iterator[Frame]:
        try:
            for t in range(T):
                yield Frame(t, rgb[t], None, masks_o[t].max(-1) > 127, masks_h[t].max(-1) > 127)
        finally:
            for r in (rgb, masks_h, masks_o):
                r.close()

    return write_converted(Path(out_dir), cam, frames(), gt, scale=scale, object_mesh=(tv, tf))
