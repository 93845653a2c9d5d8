"""InterCap converter on a tiny fixture in InterCap's file layout."""

import json

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from cari4d.core.errors import InputError
from cari4d.io import intercap as I
from cari4d.io.conversion import FINGERTIP_VERTICES
from cari4d.io.results import load_result
from cari4d.io.sequence import open_sequence

W, H = 64, 48
R2 = Rotation.from_rotvec([0.0, 0.3, 0.0]).as_matrix()  # camera 1 -> camera 2: p2 = R2 p1 + T2
T2 = np.array([0.1, 0.0, 0.2])
LEFT_TIPS = FINGERTIP_VERTICES[10475][0]


def grid(nu, nv, z, half=(0.6, 0.45)):
    u, v = np.meshgrid(np.linspace(-half[0], half[0], nu), np.linspace(-half[1], half[1], nv), indexing="ij")
    verts = np.stack([u.ravel(), v.ravel(), np.full(u.size, z)], -1)
    idx = np.arange(nu * nv).reshape(nu, nv)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return verts, np.concatenate([np.stack([a, c, b], -1), np.stack([a, d, c], -1)])


def box():
    import trimesh

    m = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    return np.asarray(m.vertices), np.asarray(m.faces)


def cam2_scene(k):
    """Body (10475-vertex grid at z = 2.5) and object (box at z = 2) in camera 2, frame k."""
    hv, hf = grid(25, 419, 2.5)
    hv[:, 0] += 0.02 * k
    ov, of = box()
    R = Rotation.from_euler("y", 10 * k, degrees=True).as_matrix()
    ov = ov @ R.T + [0.05 * k, 0.0, 2.0]
    if k == 2:
        hv[list(LEFT_TIPS)] = ov[0]  # left fingertips on an object corner
    return hv, hf, ov, of


def to_world(p):
    return (p - T2) @ R2  # R2^T (p - T2)


def write_intercap(root, n=3):
    import trimesh

    img = root / "RGBD_Images" / "01" / "05" / "Seg_0" / "Frames_Cam2" / "color"
    img.mkdir(parents=True)
    mesh = root / "Res" / "01" / "05" / "Seg_0" / "Mesh"
    mesh.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for k in range(n):
        Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(img / f"{k:05d}.jpg")
        hv, hf, ov, of = cam2_scene(k)
        trimesh.Trimesh(to_world(hv), hf, process=False).export(mesh / f"{k:05d}_second.ply")
        trimesh.Trimesh(to_world(ov), of, process=False).export(mesh / f"{k:05d}_second_obj.ply")
    calib = root / "Data" / "calibration_third"
    calib.mkdir(parents=True)
    K = [[40.0, 0.0, 31.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]]
    (calib / "Color_2.json").write_text(json.dumps({
        "c": [31.5, 23.5], "f": [40.0, 40.0], "k": [0.0] * 8, "camera_mtx": K,
        "view_mtx": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]],
        "R": Rotation.from_matrix(R2).as_rotvec().tolist(), "T": T2.tolist()}))


def test_convert_intercap_puts_gt_in_camera_and_renders_masks(tmp_path):
    write_intercap(tmp_path)
    out = I.convert_intercap(tmp_path, "01", "05", 0, tmp_path / "out", camera=2)
    reader = open_sequence(out)
    assert len(reader) == 3
    assert (reader.camera.fx, reader.camera.cx, reader.camera.fps) == (40.0, 31.5, 30.0)
    gt = load_result(out / "gt" / "gt.npz")
    for k in range(3):
        hv, _, ov, _ = cam2_scene(k)
        assert gt.human.vertices[k] == pytest.approx(hv, abs=1e-5)
        assert gt.object.posed_vertices(k) == pytest.approx(ov, abs=1e-5)
    assert gt.human.body_model == "smplx"
    assert gt.contacts.tolist() == [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]
    # Object (z = 2, half size 0.1 -> +-2 px around the centre) occludes the body behind it.
    f0 = reader[0]
    assert f0.object_mask[23, 31] and not f0.human_mask[23, 31]
    assert f0.human_mask[23, 38] and not f0.object_mask[23, 38]
    assert not f0.human_mask[5, 5]  # outside the body (+-10 px around the centre)
    assert 9 <= f0.object_mask.sum() <= 36


def test_intercap_errors_name_the_missing_folder(tmp_path):
    with pytest.raises(InputError, match="Frames_Cam3"):
        I.convert_intercap(tmp_path, "01", "05", 0, tmp_path / "out", camera=3)
