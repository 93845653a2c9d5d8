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

The helpers at the top are shared by the InterCap and RHOBIN converters.
"""

from __future__ import annotations

import json
import pickle
import re
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cari4d.core.errors import InputError
from cari4d.core.types import Camera, Frame, HOITrack, HumanTrack, ObjectTrack

CONTACT_DISTANCE_M = 0.015  # docs/method.md §6: a hand touches when within 1.5 cm of the object surface

# Fingertip vertices (thumb, index, middle, ring, pinky) of the SMPL(-H) and SMPL-X topologies,
# from smplx's vertex_ids; they define the ground-truth hand contacts when no joints are available.
FINGERTIP_VERTICES: dict[int, tuple[tuple[int, ...], tuple[int, ...]]] = {
    6890: ((2746, 2319, 2445, 2556, 2673), (6191, 5782, 5905, 6016, 6133)),
    10475: ((5361, 4933, 5058, 5169, 5286), (8079, 7669, 7794, 7905, 8022)),
}
FINGERTIP_NAMES = ("thumb", "index", "middle", "ring", "pinky")


# ----------------------------------------------------------------------------------------------
# Shared helpers


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int64) of a .ply/.obj, vertex order kept."""
    import trimesh

    if not Path(path).is_file():
        raise InputError(f"Mesh {path} does not exist; check the dataset folder.")
    m = trimesh.load(path, process=False, force="mesh")
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def load_pickle(path: Path):
    """A dataset pickle (the datasets ship Python 2 pickles of numpy arrays).

    Trusted input only: unpickling can run code. These are files the user downloaded from the
    dataset's site and named on the command line (a conversion tool's input), never files the
    pipeline finds on its own; the conversion writes open formats (PNG, JSON, .npz) from them."""
    try:
        with open(path, "rb") as fh:
            return pickle.load(fh, encoding="latin1")
    except FileNotFoundError:
        raise InputError(f"{path} does not exist; check the dataset folder.") from None
    except Exception as exc:
        raise InputError(f"{path} cannot be unpickled ({type(exc).__name__}: {exc}).") from None


def read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(f"{path} does not exist; check the dataset folder.") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path} is not valid JSON ({exc}).") from None


def read_mask_any(path: Path) -> np.ndarray:
    """(H, W) bool from a png/jpg mask; jpg masks are thresholded at half intensity (compression noise)."""
    from cari4d.io.images import read_rgb

    return read_rgb(path).max(-1) > 127


def first_existing(*paths: Path) -> Path | None:
    return next((p for p in paths if p.is_file()), None)


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3)."""
    from scipy.spatial.transform import Rotation

    rv = np.asarray(rotvec, np.float64)
    return Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(*rv.shape[:-1], 3, 3)


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 3, 3), (..., 3) -> (..., 4, 4)."""
    M = np.zeros((*np.shape(R)[:-2], 4, 4))
    M[..., :3, :3], M[..., :3, 3], M[..., 3, 3] = R, t, 1.0
    return M


def pose_from_vertices(template: np.ndarray, posed: np.ndarray) -> np.ndarray:
    """(4, 4) rigid pose mapping template vertices onto the same-topology posed vertices."""
    from cari4d.geometry.procrustes import similarity_procrustes

    _, R, t = similarity_procrustes(template, posed, with_scale=False)
    return rigid(R, t)


def scaled_camera(camera: Camera, scale: float) -> Camera:
    """The camera of the image resized by ``scale`` (pixel-centre convention kept)."""
    if scale == 1.0:
        return camera
    return camera.crop((0.0, 0.0, float(camera.width), float(camera.height)),
                       (int(round(camera.height * scale)), int(round(camera.width * scale))))


def resize_frame(frame: Frame, size: tuple[int, int]) -> Frame:
    """Frame resized to ``size = (height, width)``: colour bilinear, depth and masks nearest."""
    from PIL import Image

    h, w = size
    if frame.rgb.shape[:2] == (h, w):
        return frame
    rgb = np.asarray(Image.fromarray(frame.rgb).resize((w, h), Image.BILINEAR))
    near = lambda a, mode: None if a is None else np.asarray(Image.fromarray(a).resize((w, h), Image.NEAREST))  # noqa: E731
    depth = near(frame.depth, "F")
    om = near(None if frame.object_mask is None else frame.object_mask.astype(np.uint8) * 255, "L")
    hm = near(None if frame.human_mask is None else frame.human_mask.astype(np.uint8) * 255, "L")
    return Frame(frame.index, rgb, None if depth is None else depth.astype(np.float32),
                 None if om is None else om > 127, None if hm is None else hm > 127)


def load_joint_regressor(path: Path) -> np.ndarray:
    """(J, V) ``J_regressor`` of a body-model file (.npz, or .pkl loadable without chumpy)."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise InputError(f"Body model file {path} does not exist; download SMPL-H from https://mano.is.tue.mpg.de.")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            if "J_regressor" not in z.files:
                raise InputError(f"{path} has no J_regressor array; it is not an SMPL-H model file.")
            return np.asarray(z["J_regressor"], np.float64)
    d = load_pickle(path)
    if "J_regressor" not in d:
        raise InputError(f"{path} has no J_regressor; it is not an SMPL-H model file.")
    reg = d["J_regressor"]
    return np.asarray(reg.toarray() if hasattr(reg, "toarray") else reg, np.float64)


def mesh_joints(vertices: np.ndarray, regressor: np.ndarray | None = None) -> tuple[np.ndarray, list[str]]:
    """Joints of ground-truth meshes (T, V, 3): regressed SMPL-H joints (with a regressor) and the
    fingertip vertices of known topologies; names follow `cari4d.body.smplh_model`."""
    parts, names = [], []
    V = vertices.shape[1]
    if regressor is not None:
        if regressor.shape[1] != V:
            raise InputError(f"the joint regressor is for {regressor.shape[1]} vertices, the meshes have {V}.")
        parts.append(np.einsum("jv,tvd->tjd", regressor, vertices))
        names += _smplh_joint_names(regressor.shape[0])
    if V in FINGERTIP_VERTICES:
        for side, ids in zip(("L", "R"), FINGERTIP_VERTICES[V]):
            parts.append(vertices[:, list(ids)])
            names += [f"kp_fingertip{i + 1}.{side}" for i in range(len(ids))]
    if not parts:
        return np.zeros((len(vertices), 0, 3)), []
    return np.concatenate(parts, 1), names


def _smplh_joint_names(J: int) -> list[str]:
    body = ["pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
            "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
            "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist"]
    hand = [f"{f}{i}" for f in ("index", "middle", "pinky", "ring", "thumb") for i in (1, 2, 3)]
    face = ["jaw", "left_eye_smplhf", "right_eye_smplhf"] if J == 55 else []  # SMPL-X order
    names = body + face + [f"left_{n}" for n in hand] + [f"right_{n}" for n in hand]
    return names[:J] if J <= len(names) else names + [f"joint{j}" for j in range(len(names), J)]


def hand_points(human_vertices: np.ndarray, joints: np.ndarray, joint_names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(T, N, 3) hand points and (N,) side (0 left, 1 right): fingertip vertices of known
    topologies and the regressed wrist / finger joints."""
    pts, side = [], []
    for s, prefix in enumerate(("left_", "right_")):
        idx = [i for i, n in enumerate(joint_names) if n.startswith(prefix) and
               any(n[len(prefix):].startswith(f) for f in ("wrist",) + FINGERTIP_NAMES)]
        idx += [i for i, n in enumerate(joint_names) if n.startswith("kp_fingertip") and n.endswith(("L", "R")[s])]
        if idx:
            pts.append(joints[:, idx])
            side += [s] * len(idx)
    if not pts:
        return np.zeros((len(human_vertices), 0, 3)), np.zeros(0, np.int64)
    return np.concatenate(pts, 1), np.asarray(side)


def hand_contacts(points: np.ndarray, side: np.ndarray, obj_vertices: np.ndarray, obj_faces: np.ndarray,
                  obj_pose: np.ndarray, threshold: float = CONTACT_DISTANCE_M) -> np.ndarray:
    """(T, 2) ground-truth contact labels (1.0 / 0.0): a hand touches where any of its points
    (`hand_points`) is within ``threshold`` metres of the posed object surface."""
    from cari4d.geometry.mesh_query import closest_points

    T = points.shape[0]
    out = np.zeros((T, 2))
    if points.shape[1] == 0:
        warnings.warn("no hand points known for this body (unknown topology, no joint regressor); "
                      "contact labels are all 0.", stacklevel=2)
        return out
    for t in range(T):
        # Query in the object frame against the unposed mesh.
        R, tr = obj_pose[t, :3, :3], obj_pose[t, :3, 3]
        _, _, dist = closest_points((points[t] - tr) @ R, obj_vertices, obj_faces)
        dist = np.asarray(dist)
        out[t] = [float(np.any(dist[side == s] < threshold)) for s in (0, 1)]
    return out


def gt_track(frames: np.ndarray, human_vertices: np.ndarray, human_faces: np.ndarray, obj_vertices: np.ndarray,
             obj_faces: np.ndarray, obj_pose: np.ndarray, body_model: str, regressor: np.ndarray | None = None,
             symmetry: str = "none", contacts: np.ndarray | None = None) -> HOITrack:
    """A ground-truth `HOITrack` (camera frame) from per-frame meshes and object poses."""
    joints, names = mesh_joints(human_vertices, regressor)
    if contacts is None:
        contacts = hand_contacts(*hand_points(human_vertices, joints, names), obj_vertices, obj_faces, obj_pose)
    return HOITrack(
        frames=np.asarray(frames, np.int64),
        object=ObjectTrack(obj_vertices, obj_faces, obj_pose, symmetry=symmetry),
        human=HumanTrack(human_vertices.astype(np.float32), human_faces, joints, names, body_model=body_model),
        contacts=contacts,
    )


def render_masks(camera: Camera, human_vertices: np.ndarray, human_faces: np.ndarray,
                 object_vertices: np.ndarray, object_faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Visible (object, human) masks (H, W) bool of camera-frame meshes, with mutual occlusion."""
    from cari4d.geometry.render import MeshInstance, render

    out = render(camera, [MeshInstance(np.asarray(human_vertices, np.float64), human_faces),
                          MeshInstance(np.asarray(object_vertices, np.float64), object_faces)], maps={"instance"})
    return out.instance[0] == 1, out.instance[0] == 0


def to_camera(points: np.ndarray, world_to_cam: np.ndarray) -> np.ndarray:
    """(..., 3) world points -> camera frame with a (4, 4) world-to-camera matrix."""
    return points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]


def write_converted(out_dir: Path, camera: Camera, frames: Iterator[Frame], gt: HOITrack, scale: float = 1.0,
                    video: bool = False, object_mesh: tuple[np.ndarray, np.ndarray] | None = None) -> Path:
    """Write the sequence folder (frames resized by ``scale``) with gt/gt.npz."""
    import trimesh

    from cari4d.io.sequence import write_sequence

    cam = scaled_camera(camera, scale)
    resized = (resize_frame(f, cam.size) for f in frames)
    mesh = None if object_mesh is None else trimesh.Trimesh(*object_mesh, process=False)
    return write_sequence(out_dir, cam, resized, gt=gt, video=video, object_mesh=mesh)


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
        raise InputError("BEHAVE 30 fps human ground truth needs --smplh-model (SMPL-H model file) or "
                         "--frames-dir (the sequence's 1 fps folder with person/fit02/person_fit.ply).")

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


def smplh_meshes(model_path: Path, poses: np.ndarray, betas: np.ndarray, trans: np.ndarray):
    """SMPL-H meshes in the fit's own frame from BEHAVE/RHOBIN parameters.

    poses (T, 156) axis-angle in SMPL axes (global 3, body 63, left hand 45, right hand 45, full
    hand pose, no PCA), betas (T, 10), trans (T, 3) with ``v = G (v_local - J0) + J0 + trans``.
    Returns (vertices (T, V, 3), faces, J_regressor). Uses `cari4d.body.smplh_model.SMPLHBody`,
    converting SMPL axes to its canonical axes (R_CANON) and trans to its pelvis position.
    """
    import torch

    from cari4d.body.base import BodyParams
    from cari4d.body.smplh_model import R_CANON, SMPLHBody

    model = SMPLHBody(path=model_path, num_betas=betas.shape[1], dtype=torch.float64)
    T = len(poses)
    C = R_CANON
    p = np.asarray(poses, np.float64).reshape(T, 52, 3)
    # Local rotations: SMPL-axis vector a is a_canon @ C (C is its own inverse).
    body = p[:, 1:22] @ C
    hand = p[:, 22:].reshape(T, 2, 15, 3)
    hand_mean = model._hand_mean.numpy() if hasattr(model, "_hand_mean") else 0.0
    hand = (hand - hand_mean[None]) @ C
    # Global: rot(go_canon) @ C = rot(go_smpl).
    go = rotvec_to_matrix(p[:, 0]) @ C
    from scipy.spatial.transform import Rotation

    go_canon = Rotation.from_matrix(go).as_rotvec()
    b = torch.as_tensor(np.asarray(betas, np.float64))
    J0 = (model._J_template[None] + torch.einsum("jdk,nk->njd", model._J_shapedirs, b))[:, 0].numpy()
    t = lambda a: torch.as_tensor(np.asarray(a, np.float64))  # noqa: E731
    params = BodyParams(t(go_canon), t(body), b, t(np.asarray(trans, np.float64) + J0), t(hand))
    with torch.no_grad():
        out = model.forward(params, vertices=True)
    reg = load_joint_regressor(model_path)
    return out.vertices.numpy(), model.faces, reg
