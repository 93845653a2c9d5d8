"""BEHAVE converters on tiny fixtures written in BEHAVE's own file formats."""

import json
import pickle

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from cari4d.core.errors import InputError
from cari4d.io import behave as B
from cari4d.io.conversion import FINGERTIP_VERTICES, smplh_meshes
from cari4d.io.results import load_result
from cari4d.io.sequence import open_sequence

W, H = 64, 48
SEQ = "Date03_Sub03_boxsmall_hand"
LEFT_TIPS, RIGHT_TIPS = FINGERTIP_VERTICES[6890]
# Camera 0: local-to-world rotation Rz(90 deg) and translation (1, 0, 0) (camera 1 is the world).
R0 = Rotation.from_euler("z", 90, degrees=True).as_matrix()
T0 = np.array([1.0, 0.0, 0.0])


def body_strip():
    """A 6890-vertex grid mesh (10 x 689) standing in for an SMPL-H registration."""
    u, v = np.meshgrid(np.linspace(-0.3, 0.3, 10), np.linspace(-0.8, 0.8, 689), indexing="ij")
    verts = np.stack([u.ravel(), v.ravel(), np.full(u.size, 2.0)], -1)
    idx = np.arange(10 * 689).reshape(10, 689)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)])
    return verts, faces


def box_template():
    import trimesh

    m = trimesh.creation.box(extents=(0.2, 0.1, 0.3))
    return np.asarray(m.vertices), np.asarray(m.faces)


def write_ply(path, v, f):
    import trimesh

    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(v, f, process=False).export(path)


def write_calibs(root):
    for cam, (R, t) in {0: (R0, T0), 1: (np.eye(3), np.zeros(3))}.items():
        d = root / "calibs" / "Date03" / "config" / str(cam)
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps({"rotation": R.ravel().tolist(), "translation": t.tolist()}))
        d = root / "calibs" / "intrinsics" / str(cam)
        d.mkdir(parents=True)
        color = {"fx": 50.0 + cam, "fy": 51.0, "cx": 31.5, "cy": 23.5, "width": W, "height": H,
                 "opencv": [31.5, 23.5, 50.0, 51.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]}
        (d / "calibration.json").write_text(json.dumps({"color": color}))


def object_params(k):
    """World pose of the object in key frame k: axis-angle and translation."""
    return np.array([0.1 * k, 0.2, -0.1]), np.array([0.05 * k, 0.0, 2.2])


def body_vertices(k):
    v, _ = body_strip()
    v = v.copy()
    v[:, 0] += 0.01 * k
    if k == 1:  # left fingertips on the object surface in frame 1 only
        _, trans = object_params(k)
        v[list(LEFT_TIPS)] = trans + Rotation.from_rotvec(object_params(k)[0]).apply([0.1, 0.0, 0.0])
    return v


def write_behave_frames(root, n=3, pkl=True):
    write_calibs(root)
    seq = root / "sequences" / SEQ
    seq.mkdir(parents=True)
    (seq / "info.json").write_text(json.dumps({
        "config": "../../calibs/Date03/config", "intrinsic": "../../calibs/intrinsics", "cat": "boxsmall",
        "gender": "male", "empty": None, "kinects": [0, 1, 2, 3], "beta": None}))
    tv, tf = box_template()
    _, bf = body_strip()
    rng = np.random.default_rng(0)
    for k in range(n):
        f = seq / f"t{k + 1:04d}.000"
        f.mkdir()
        Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(f / "k0.color.jpg")
        Image.fromarray(np.full((H, W), 1500 + k, np.uint16)).save(f / "k0.depth.png")
        m = np.zeros((H, W), np.uint8)
        m[10:20, 10 + k : 30 + k] = 255
        Image.fromarray(m).save(f / "k0.obj_rend_mask.jpg")
        Image.fromarray(255 - m).save(f / "k0.person_mask.jpg")
        write_ply(f / "person" / "fit02" / "person_fit.ply", body_vertices(k), bf)
        angle, trans = object_params(k)
        posed = Rotation.from_rotvec(angle).apply(tv) + trans
        write_ply(f / "boxsmall" / "fit01" / "boxsmall_fit.ply", posed, tf)
        if pkl:
            with open(f / "boxsmall" / "fit01" / "boxsmall_fit.pkl", "wb") as fh:
                pickle.dump({"angle": angle, "trans": trans}, fh)
    return seq


def world_to_cam0(p):
    return (p - T0) @ R0  # R^T (p - t) for row vectors


@pytest.mark.parametrize("pkl", [True, False])
def test_convert_behave_frames_places_gt_in_the_chosen_camera(tmp_path, pkl):
    seq = write_behave_frames(tmp_path, pkl=pkl)
    out = B.convert_behave_frames(seq, tmp_path / "out", camera=0)
    reader = open_sequence(out)
    assert len(reader) == 3
    assert (reader.camera.fx, reader.camera.fy, reader.camera.width) == (50.0, 51.0, W)
    f1 = reader[1]
    assert f1.depth is not None and f1.depth[0, 0] == pytest.approx(1.501)
    assert f1.object_mask[15, 20] and not f1.object_mask[0, 0]
    assert f1.human_mask[0, 0] and not f1.human_mask[15, 20]

    gt = load_result(out / "gt" / "gt.npz")
    tv, _ = box_template()
    for k in range(3):
        angle, trans = object_params(k)
        expect = world_to_cam0(Rotation.from_rotvec(angle).apply(tv) + trans)
        assert gt.object.posed_vertices(k) == pytest.approx(expect, abs=1e-6)
        assert gt.human.vertices[k] == pytest.approx(world_to_cam0(body_vertices(k)), abs=1e-5)
    if pkl:  # BEHAVE's own centred template frame
        assert gt.object.vertices == pytest.approx(tv, abs=1e-6)  # ply stores float32
    assert gt.contacts.tolist() == [[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]
    assert gt.human.joint_names[:5] == [f"kp_fingertip{i}.L" for i in range(1, 6)]
    assert (out / "object_mesh.ply").is_file()


def test_behave_frames_resized_and_joint_regressor(tmp_path):
    seq = write_behave_frames(tmp_path, n=2)
    reg = np.zeros((52, 6890))
    reg[np.arange(52), np.arange(52) * 100] = 1.0  # joint j = vertex 100 j
    np.savez(tmp_path / "SMPLH_MALE.npz", J_regressor=reg)
    out = B.convert_behave_frames(seq, tmp_path / "out", camera=0, scale=0.5, smplh_model=tmp_path / "SMPLH_MALE.npz")
    reader = open_sequence(out)
    assert reader[0].rgb.shape == (H // 2, W // 2, 3)
    assert reader.camera.fx == pytest.approx(25.0)
    assert reader.camera.cx == pytest.approx((31.5 + 0.5) * 0.5 - 0.5)
    gt = load_result(out / "gt" / "gt.npz")
    assert gt.human.joint_names[0] == "pelvis" and gt.human.joint_names[20] == "left_wrist"
    assert gt.human.joints[1, 20] == pytest.approx(gt.human.vertices[1, 2000], abs=1e-6)


def test_missing_behave_files_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="info.json does not exist"):
        B.convert_behave_frames(tmp_path, tmp_path / "out")
    seq = write_behave_frames(tmp_path, n=1)
    with pytest.raises(InputError, match="no key frame with k1.color.jpg"):
        with pytest.warns(UserWarning):
            B.convert_behave_frames(seq, tmp_path / "out", camera=1)


def write_behave_video(root, n_video=6):
    from cari4d.io.video import VideoWriter

    write_calibs(root)
    vid = root / "videos"
    writer = VideoWriter(vid / f"{SEQ}.0.color.mp4", fps=30.0)
    for k in range(n_video):
        writer.write(np.full((H, W, 3), 20 * k, np.uint8))
    writer.close()
    (vid / f"{SEQ}.0.time.json").write_text(json.dumps({"color": [int(k * 33333.3) for k in range(n_video)]}))
    tv, tf = box_template()
    write_ply(root / "objects" / "boxsmall" / "boxsmall_f1000.ply", tv + [0.3, 0.0, 0.0], tf)  # not centred
    params = root / "params" / SEQ
    params.mkdir(parents=True)
    times = ["t0000.033", "t0000.067", "t0000.100", "t0000.133"]  # video frames 1..4
    angles = np.array([object_params(k)[0] for k in range(4)])
    trans = np.array([object_params(k)[1] for k in range(4)])
    np.savez(params / "object_fit_all.npz", angles=angles, trans=trans, frame_times=np.array(times))
    for k, t in enumerate(times):
        d = root / "masks" / SEQ / t
        d.mkdir(parents=True)
        m = np.zeros((H, W), np.uint8)
        m[5:15, 5 + k : 20 + k] = 255
        Image.fromarray(m).save(d / "k0.obj_rend_mask.png")
        Image.fromarray(255 - m).save(d / "k0.person_mask.png")
    return vid, root / "params", times


def test_convert_behave_video_with_key_frame_meshes(tmp_path):
    vid, params, times = write_behave_video(tmp_path)
    frames_dir = tmp_path / "seq1fps"
    _, bf = body_strip()
    write_ply(frames_dir / times[1] / "person" / "fit02" / "person_fit.ply", body_vertices(1), bf)
    out = B.convert_behave_video(vid, params, SEQ, tmp_path / "out", calibs_dir=tmp_path / "calibs",
                                 objects_dir=tmp_path / "objects", camera=0, frames_dir=frames_dir,
                                 masks_dir=tmp_path / "masks")
    reader = open_sequence(out)
    assert reader[3].object_mask[10, 20] and not reader[3].object_mask[10, 5]
    assert len(reader) == 4 and reader.camera.fps == 30.0
    assert abs(int(reader[0].rgb.mean()) - 20) <= 3  # video frame 1 is the first annotated one
    gt = load_result(out / "gt" / "gt.npz")
    assert gt.frames.tolist() == [1]
    tv, _ = box_template()
    angle, trans = object_params(1)
    assert gt.object.posed_vertices(0) == pytest.approx(world_to_cam0(Rotation.from_rotvec(angle).apply(tv) + trans),
                                                        abs=1e-6)
    assert gt.contacts.tolist() == [[1.0, 0.0]]


def test_behave_video_needs_a_human_source(tmp_path):
    vid, params, _ = write_behave_video(tmp_path)
    with pytest.raises(InputError, match="smplh_model="):
        B.convert_behave_video(vid, params, SEQ, tmp_path / "out", calibs_dir=tmp_path / "calibs",
                               objects_dir=tmp_path / "objects", camera=0)


def test_smplh_meshes_follow_the_smpl_parameter_convention(tmp_path):
    # Stand-in SMPL-H file: 52 one-vertex-per-joint blobs, weights one-hot, regressor = identity.
    V = 104
    rng = np.random.default_rng(0)
    parents = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19]
    for side_wrist in (20, 21):
        for f in range(5):
            parents += [side_wrist, len(parents), len(parents) + 1]
    home = np.arange(V) % 52
    v = rng.normal(0, 0.3, (V, 3))
    weights = np.zeros((V, 52))
    weights[np.arange(V), home] = 1.0
    reg = np.zeros((52, V))
    reg[home, np.arange(V)] = 0.5
    shapedirs = rng.normal(0, 0.01, (V, 3, 10))
    np.savez(tmp_path / "SMPLH_MALE.npz", v_template=v, shapedirs=shapedirs, J_regressor=reg, weights=weights,
             kintree_table=np.stack([np.array(parents) % 2**32, np.arange(52)]), f=rng.integers(0, V, (10, 3)))
    betas = rng.normal(0, 1, (2, 10))
    poses = np.zeros((2, 156))
    poses[1, :3] = [0.3, -0.5, 0.2]
    trans = np.array([[0.0, 0.0, 0.0], [0.1, 0.2, 2.0]])
    verts, faces, J = smplh_meshes(tmp_path / "SMPLH_MALE.npz", poses, betas, trans)
    rest = v[None] + np.einsum("vdk,tk->tvd", shapedirs, betas)
    assert verts[0] == pytest.approx(rest[0], abs=1e-9)  # zero pose, zero trans: the shaped template
    J0 = reg[0] @ rest[1]
    G = Rotation.from_rotvec(poses[1, :3]).as_matrix()
    assert verts[1] == pytest.approx((rest[1] - J0) @ G.T + J0 + trans[1], abs=1e-9)
    assert J.shape == (52, V)
