"""The export formats of `cari4d export` (`cari4d.apps.export`): per-frame PLY meshes, SMPL-style parameters.

- ``ply``: ``OUT/body/NNNNNN.ply`` and ``OUT/object/NNNNNN.ply`` per frame (NNNNNN = frame index),
  camera-frame vertices (OpenCV axes, metres), binary PLY through trimesh.
- ``glb``: ``OUT`` (a .glb path, or a folder that gets ``scene.glb``), see `cari4d.viz.glb`.
- ``smpl``: ``OUT`` (a .npz path, or a folder that gets ``smpl_params.npz``) with the parameters in
  the convention of the SMPL-H model files (smplx's ``SMPLH`` layer), for results made with the
  ``smplh`` body model. cari4d's body parameters live in the camera frame with an upright
  canonical body facing the camera (y down, z backwards; docs/body.md); SMPL's canonical body is
  y up, facing +z, a 180 degree turn C = diag(1, -1, -1) about x. So
  ``global_orient = R_cari4d C``, each bone's axis-angle ``a_smpl = C a_cari4d`` (conjugation
  by C), and ``transl = pelvis - J0(betas)`` because SMPL rotates about its rest pelvis J0 and
  then adds ``transl``. J0 is computed from the SMPL-H model file (J_regressor, v_template,
  shapedirs). The output then reproduces the body in the camera frame:
  ``smplx.SMPLH(...)(global_orient, body_pose, betas, transl, left/right_hand_pose)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cari4d.core.errors import InputError
from cari4d.core.types import HOITrack

FORMATS = ("ply", "glb", "smpl")
_C = np.diag([1.0, -1.0, -1.0])  # SMPL canonical axes -> cari4d canonical axes (180 degrees about x)


def export_ply(track: HOITrack, out: str | Path) -> list[Path]:
    """Per-frame body and posed-object PLY files under ``out/body`` and ``out/object``."""
    import trimesh

    out = Path(out)
    (out / "body").mkdir(parents=True, exist_ok=True)
    (out / "object").mkdir(parents=True, exist_ok=True)
    obj_v = track.object.posed_vertices()
    colors = track.object.vertex_colors
    written = []
    for i, t in enumerate(np.asarray(track.frames)):
        for part, v, f, c in (("body", track.human.vertices[i], track.human.faces, None),
                              ("object", obj_v[i], track.object.faces, colors)):
            mesh = trimesh.Trimesh(np.asarray(v, np.float64), np.asarray(f), vertex_colors=c, process=False)
            path = out / part / f"{int(t):06d}.ply"
            mesh.export(path)
            written.append(path)
    return written


def _axis_angle_to_matrix(a: np.ndarray) -> np.ndarray:
    import roma
    import torch

    return roma.rotvec_to_rotmat(torch.as_tensor(a, dtype=torch.float64)).numpy()


def _matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    import roma
    import torch

    return roma.rotmat_to_rotvec(torch.as_tensor(R, dtype=torch.float64)).numpy()


def _load_model_arrays(model_file: Path) -> dict:
    """The SMPL-H arrays the rest pelvis needs. A ``.pkl`` model file is unpickled, which can run
    code: it is read only because the user named it (CARI4D_SMPLH_DIR), like the licence-gated
    download it is; the ``.npz`` release is read without pickle."""
    if model_file.suffix == ".pkl":
        import pickle

        try:
            with open(model_file, "rb") as f:
                return dict(pickle.load(f, encoding="latin1"))
        except Exception as exc:  # chumpy-pickled files need chumpy; the .npz needs nothing
            raise InputError(f"{model_file} cannot be read here ({type(exc).__name__}); use the SMPL-H .npz "
                             "model file instead.") from None
    try:
        with np.load(model_file, allow_pickle=False) as m:
            return {k: m[k] for k in ("J_regressor", "v_template", "shapedirs")}
    except (OSError, ValueError, KeyError) as exc:  # not a zip, object arrays, a missing array
        raise InputError(f"{model_file} is not a readable SMPL-H .npz model file ({type(exc).__name__}); use the "
                         "SMPL-H release's .npz (arrays J_regressor, v_template, shapedirs).") from None


def smplh_rest_pelvis(model_file: str | Path, betas: np.ndarray) -> np.ndarray:
    """(S,) or (T, S) betas -> (3,) or (T, 3) rest pelvis J0 of an SMPL-H model file (.npz or .pkl)."""
    m = _load_model_arrays(Path(model_file))
    J = m["J_regressor"]
    reg0 = np.asarray(J.toarray() if hasattr(J, "toarray") else J, np.float64)[0]  # sparse in .pkl files
    v_t = np.asarray(m["v_template"], np.float64)
    dirs = np.asarray(m["shapedirs"], np.float64)
    b = np.asarray(betas, np.float64)
    S = min(b.shape[-1], dirs.shape[-1])
    shaped = v_t + np.einsum("vcs,...s->...vc", dirs[..., :S], b[..., :S])  # (..., V, 3)
    return np.einsum("v,...vc->...c", reg0, shaped)


def smpl_params(track: HOITrack, model_file: str | Path | None = None) -> dict[str, np.ndarray]:
    """SMPL-H-convention parameters of a ``smplh`` result (conversion in the module docstring)."""
    h = track.human
    if h.body_model != "smplh":
        raise InputError(f"This result uses the {h.body_model} body model; SMPL export needs the SMPL-H body model "
                         "(set body_model: smplh in the run config and install the SMPL-H files, see docs/body.md).")
    p = h.params
    missing = {"global_orient", "body_pose", "shape", "transl"} - set(p)
    if missing:
        raise InputError(f"The result has no body parameters {sorted(missing)}; it cannot be exported to SMPL "
                         "(rerun `cari4d run` to regenerate it).")
    if model_file is None:
        from cari4d.body.assets import default_smplh_path

        model_file = default_smplh_path()
    if not Path(model_file).is_file():
        raise InputError(f"SMPL export needs the SMPL-H model file to compute the rest pelvis, and {model_file} "
                         "does not exist; set CARI4D_SMPLH_DIR to the folder with SMPLH_NEUTRAL.npz.")
    T = track.num_frames
    R = _axis_angle_to_matrix(np.asarray(p["global_orient"], np.float64).reshape(T, 3))
    betas = np.asarray(p["shape"], np.float64)
    betas = betas[0] if betas.ndim == 2 and betas.shape[0] == 1 else betas
    out = {
        "global_orient": _matrix_to_axis_angle(R @ _C),
        "body_pose": (np.asarray(p["body_pose"], np.float64).reshape(T, -1, 3) @ _C).reshape(T, -1),
        "betas": betas,
        "transl": np.asarray(p["transl"], np.float64).reshape(T, 3) - smplh_rest_pelvis(model_file, betas),
        "frames": np.asarray(track.frames),
    }
    if "hand_pose" in p:
        hp = np.asarray(p["hand_pose"], np.float64).reshape(T, 2, -1, 3) @ _C  # C a == a @ C (C diagonal)
        out["left_hand_pose"], out["right_hand_pose"] = hp[:, 0].reshape(T, -1), hp[:, 1].reshape(T, -1)
    return {k: np.asarray(v, np.float32) if k != "frames" else v for k, v in out.items()}
