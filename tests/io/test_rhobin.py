"""RHOBIN video-tracking converter on a tiny fixture in the challenge's format."""

import json
import pickle

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cari4d.core.errors import InputError
from cari4d.io import rhobin as RH
from cari4d.io.results import load_result
from cari4d.io.sequence import open_sequence
from cari4d.io.video import VideoWriter

W, H, T = 64, 48, 4


def write_standin_smplh(path, V=104, seed=0):
    """SMPL-H-format npz: 52 joints, vertex i bound to joint i % 52, regressor = blob means."""
    rng = np.random.default_rng(seed)
    parents = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19]
    for wrist in (20, 21):
        for _ in range(5):
            parents += [wrist, len(parents), len(parents) + 1]
    home = np.arange(V) % 52
    weights = np.zeros((V, 52))
    weights[np.arange(V), home] = 1.0
    reg = np.zeros((52, V))
    reg[home, np.arange(V)] = 0.5
    v = rng.normal(0, 0.3, (V, 3))
    np.savez(path, v_template=v, shapedirs=np.zeros((V, 3, 10)), J_regressor=reg, weights=weights,
             kintree_table=np.stack([np.array(parents) % 2**32, np.arange(52)]), f=rng.integers(0, V, (10, 3)))
    return v, reg


def write_video(path, frames):
    w = VideoWriter(path, fps=30.0)
    for f in frames:
        w.write(f)
    w.close()


def write_sample(root):
    import trimesh

    root.mkdir(parents=True, exist_ok=True)
    write_video(root / "vid7.mp4", [np.full((H, W, 3), 40 * t, np.uint8) for t in range(T)])
    obj_m, hum_m = [], []
    for t in range(T):
        m = np.zeros((H, W, 3), np.uint8)
        m[10:30, 10 + 4 * t : 30 + 4 * t] = 255
        obj_m.append(m)
        hum_m.append(255 - m)
    write_video(root / "vid7_obj_mask.mp4", obj_m)
    write_video(root / "vid7_hum_mask.mp4", hum_m)
    with open(root / "vid7_metadata.pkl", "wb") as fh:
        pickle.dump({"gender": "male", "obj_name": "boxlong"}, fh)
    poses = np.zeros((T, 156))
    poses[:, :3] = [0.0, 0.2, 0.0]
    rot = Rotation.from_euler("y", np.arange(T)[:, None] * 5.0, degrees=True).as_matrix()
    gt = {"smplh_poses": poses, "smplh_betas": np.zeros((T, 10)), "smplh_trans": np.tile([0.0, 0.0, 2.5], (T, 1)),
          "obj_rot": rot, "obj_trans": np.tile([0.2, 0.0, 2.0], (T, 1))}
    with open(root / "vid7_gt.pkl", "wb") as fh:
        pickle.dump(gt, fh)
    box = trimesh.creation.box(extents=(0.1, 0.6, 0.1))
    with open(root / "ref_hoi.pkl", "wb") as fh:
        pickle.dump({"templates": {"boxlong": {"verts": np.asarray(box.vertices), "faces": np.asarray(box.faces)}}}, fh)
    (root / "camera.json").write_text(json.dumps({"fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5,
                                                  "width": W, "height": H, "fps": 30.0}))
    return gt, np.asarray(box.vertices)


def test_convert_rhobin_video(tmp_path):
    gt_raw, tv = write_sample(tmp_path / "train")
    v, reg = write_standin_smplh(tmp_path / "SMPLH_MALE.npz")
    out = RH.convert_rhobin_video(tmp_path / "train", "vid7", tmp_path / "out", tmp_path / "train" / "camera.json",
                                  tmp_path / "train" / "ref_hoi.pkl", tmp_path / "SMPLH_MALE.npz")
    reader = open_sequence(out)
    assert len(reader) == T and reader.camera.fx == 50.0
    f2 = reader[2]
    assert f2.object_mask[20, 25] and not f2.object_mask[40, 5]
    assert f2.human_mask[40, 5] and not f2.human_mask[20, 25]
    gt = load_result(out / "gt" / "gt.npz")
    assert gt.object.posed_vertices(3) == pytest.approx(tv @ gt_raw["obj_rot"][3].T + [0.2, 0.0, 2.0], abs=1e-9)
    # SMPL convention: v = G (v_rest - J0) + J0 + trans.
    J0 = reg[0] @ v
    G = Rotation.from_rotvec([0.0, 0.2, 0.0]).as_matrix()
    assert gt.human.vertices[1] == pytest.approx((v - J0) @ G.T + J0 + [0.0, 0.0, 2.5], abs=1e-5)
    assert gt.human.joint_names[21] == "right_wrist"


def test_rhobin_missing_video_and_unknown_object(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        RH.convert_rhobin_video(tmp_path, "nope", tmp_path / "out", tmp_path / "c.json", tmp_path / "t.pkl",
                                tmp_path / "m.npz")
    write_sample(tmp_path / "train")
    with pytest.raises(InputError, match="no template for object 'boxlong'"):
        with open(tmp_path / "other.pkl", "wb") as fh:
            pickle.dump({"templates": {}}, fh)
        RH.convert_rhobin_video(tmp_path / "train", "vid7", tmp_path / "out", tmp_path / "train" / "camera.json",
                                tmp_path / "other.pkl", tmp_path / "m.npz")
