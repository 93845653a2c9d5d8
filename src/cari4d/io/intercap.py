"""InterCap (Huang et al., GCPR 2022) -> our sequence folder + gt/gt.npz for one camera (1-6).

Files used (docs/datasets.md): ``RGBD_Images/<sub>/<obj>/Seg_<k>/Frames_Cam<c>/color/<i:05d>.jpg``
(1920x1080, 30 fps) and optionally ``.../depth/<i:05d>.png``; the per-frame fitted meshes
``Res/<sub>/<obj>/Seg_<k>/Mesh/<i:05d>_second.ply`` (SMPL-X body) and ``<i:05d>_second_obj.ply``
(object), both in camera 1's frame; calibration ``Data/calibration_third/Color.json`` (camera 1) and
``Color_<c>.json`` with ``camera_mtx`` and ``R`` (axis-angle), ``T``: p_c = R p_1 + T. Lens
distortion is ignored. InterCap ships no masks: by default the object and human masks are rendered
from the ground-truth meshes with mutual occlusion (exact visible masks, an upper bound on what a
segmenter gives).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cari4d.core.errors import InputError
from cari4d.io.conversion import (
    first_existing, gt_track, load_joint_regressor, pose_from_vertices, read_json, read_mesh, render_masks,
    rigid, rotvec_to_matrix, to_camera, write_converted,
)
from cari4d.core.types import Camera, Frame

INTERCAP_FPS = 30.0


def intercap_calibration(calib_dir: Path, camera: int, width: int, height: int) -> tuple[Camera, np.ndarray]:
    """(Camera, (4, 4) camera-1 -> camera ``camera``) from ``Color.json`` / ``Color_<c>.json``."""
    d = read_json(Path(calib_dir) / ("Color.json" if camera == 1 else f"Color_{camera}.json"))
    K = np.asarray(d["camera_mtx"], np.float64)
    cam = Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height, INTERCAP_FPS)
    return cam, rigid(rotvec_to_matrix(np.asarray(d["R"], np.float64)), np.asarray(d["T"], np.float64))


def convert_intercap(root: str | Path, subject: str, obj: str, segment: int, out_dir: str | Path,
                     camera: int = 1, calib_dir: str | Path | None = None, smplx_model: str | Path | None = None,
                     masks: str = "render", scale: float = 1.0, max_frames: int | None = None,
                     symmetry: str = "none") -> Path:
    """Convert InterCap sequence ``<subject>/<obj>/Seg_<segment>`` seen from ``camera`` into ``out_dir``.

    ``subject``/``obj`` are the two-digit folder names (e.g. "01", "05"). ``calib_dir`` defaults to
    ``root/Data/calibration_third``. ``smplx_model`` (an SMPL-X .npz with ``J_regressor``) adds
    regressed joints to the ground truth. ``masks="render"`` renders masks from the ground truth,
    ``"none"`` writes none (add your own masks/object/000000.png). Frames with a colour image and
    both meshes are kept, in index order.
    """
    root = Path(root)
    seq = Path(subject) / obj / f"Seg_{segment}"
    img_dir = root / "RGBD_Images" / seq / f"Frames_Cam{camera}"
    mesh_dir = root / "Res" / seq / "Mesh"
    if not (img_dir / "color").is_dir():
        raise InputError(f"{img_dir / 'color'} does not exist; check the InterCap root, sequence and camera (1-6).")
    if masks not in ("render", "none"):
        raise ValueError(f"masks must be 'render' or 'none', got {masks!r}")
    idx = sorted(int(p.stem) for p in (img_dir / "color").glob("*.jpg") if p.stem.isdigit())
    keep = [i for i in idx if (mesh_dir / f"{i:05d}_second.ply").is_file()
            and (mesh_dir / f"{i:05d}_second_obj.ply").is_file()]
    if len(keep) < len(idx):
        warnings.warn(f"{len(idx) - len(keep)} frames of {seq} lack fitted meshes and are skipped", stacklevel=2)
    if max_frames is not None:
        keep = keep[:max_frames]
    if not keep:
        raise InputError(f"no frame of {seq} has both {mesh_dir}/<i>_second.ply and <i>_second_obj.ply.")

    from cari4d.io.images import read_depth, read_rgb

    first_rgb = read_rgb(img_dir / "color" / f"{keep[0]:05d}.jpg")
    h, w = first_rgb.shape[:2]
    cam, c_from_1 = intercap_calibration(Path(calib_dir) if calib_dir else root / "Data" / "calibration_third",
                                         camera, w, h)

    human, human_faces, obj_v = [], None, []
    for i in keep:
        v, f = read_mesh(mesh_dir / f"{i:05d}_second.ply")
        human.append(to_camera(v, c_from_1))
        human_faces = f if human_faces is None else human_faces
        ov, of = read_mesh(mesh_dir / f"{i:05d}_second_obj.ply")
        obj_v.append(to_camera(ov, c_from_1))
    template = obj_v[0] - obj_v[0].mean(0)  # object frame: centred, axes of camera `camera` at frame 0
    pose = np.stack([pose_from_vertices(template, v) for v in obj_v])
    regressor = None if smplx_model is None else load_joint_regressor(Path(smplx_model))
    human = np.stack(human)
    gt = gt_track(np.arange(len(keep)), human, human_faces, template, of, pose, "smplx", regressor, symmetry)

    def frames() -> Iterator[Frame]:
        for k, i in enumerate(keep):
            rgb = first_rgb if k == 0 else read_rgb(img_dir / "color" / f"{i:05d}.jpg")
            dpath = first_existing(img_dir / "depth" / f"{i:05d}.png")
            depth = read_depth(dpath) if dpath is not None else None
            if depth is not None and depth.shape != rgb.shape[:2]:
                depth = None  # raw Kinect depth is not registered to colour
            om = hm = None
            if masks == "render":
                om, hm = render_masks(cam, human[k], human_faces, obj_v[k], of)
            yield Frame(k, rgb, depth, om, hm)

    return write_converted(Path(out_dir), cam, frames(), gt, scale=scale, object_mesh=(template, of))
