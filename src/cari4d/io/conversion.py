"""What the dataset converters (BEHAVE, InterCap, RHOBIN) share: mesh, pickle and JSON readers, rigid
poses, SMPL(-H) joints and hand points, the ground-truth contacts (a hand within
`CONTACT_DISTANCE_M` of the object surface), the masks rendered from the fits and the writer of
a converted sequence folder. docs/datasets.md.
"""

from __future__ import annotations

import json
import pickle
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
