import numpy as np
import pytest

from cari4d.core.errors import InputError
from cari4d.apps.export import export_cli
from cari4d.io.export import smpl_params
from cari4d.io.results import save_result
from cari4d.core.types import HOITrack, HumanTrack, ObjectTrack


def _rot(axis_angle):
    import roma
    import torch

    return roma.rotvec_to_rotmat(torch.as_tensor(axis_angle, dtype=torch.float64)).numpy()


def _track(T=3, body_model="anny", params=None) -> HOITrack:
    import trimesh

    rng = np.random.default_rng(3)
    body = trimesh.creation.icosphere(subdivisions=1, radius=0.3)  # 42-vertex body stand-in
    hv = (np.asarray(body.vertices)[None] + rng.normal(0, 0.01, (T, 1, 3)) + [0, 0, 3]).astype(np.float32)
    cube = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, :3, :3] = _rot(rng.normal(0, 1, (T, 3)))
    pose[:, :3, 3] = [0.2, 0.0, 2.5] + rng.normal(0, 0.05, (T, 3))
    obj = ObjectTrack(np.asarray(cube.vertices), np.asarray(cube.faces), pose,
                      vertex_colors=np.tile(np.array([[250, 120, 30]], np.uint8), (8, 1)))
    human = HumanTrack(hv, np.asarray(body.faces), rng.normal(size=(T, 2, 3)), ["pelvis", "head"],
                       body_model=body_model, params=params or {})
    return HOITrack(np.arange(T) * 2, obj, human, rng.uniform(size=(T, 2)))


def test_ply_export_writes_every_frame_with_the_track_vertices(tmp_path):
    import trimesh

    track = _track(T=3)
    save_result(tmp_path / "result.npz", track)
    written = export_cli(tmp_path / "result.npz", tmp_path / "ply", "ply")
    assert len(written) == 6
    assert sorted(p.name for p in (tmp_path / "ply" / "body").iterdir()) == ["000000.ply", "000002.ply", "000004.ply"]
    assert len(list((tmp_path / "ply" / "object").iterdir())) == 3
    posed = track.object.posed_vertices()
    for i, t in enumerate(track.frames):
        body = trimesh.load(tmp_path / "ply" / "body" / f"{t:06d}.ply", process=False)
        np.testing.assert_allclose(body.vertices, track.human.vertices[i], atol=1e-6)
        np.testing.assert_array_equal(body.faces, track.human.faces)
        obj = trimesh.load(tmp_path / "ply" / "object" / f"{t:06d}.ply", process=False)
        np.testing.assert_allclose(obj.vertices, posed[i], atol=1e-9)
        np.testing.assert_array_equal(obj.visual.vertex_colors[:, :3], track.object.vertex_colors)


def test_glb_export(tmp_path):
    from cari4d.viz.glb import read_glb

    track = _track(T=3)
    save_result(tmp_path / "result.npz", track)
    (path,) = export_cli(tmp_path, tmp_path / "out", "glb")  # the run's folder stands for its result.npz
    assert path == tmp_path / "out" / "scene.glb"
    gltf, binary = read_glb(path)
    # one body node whose mesh has the first frame as its base and a morph target per later frame
    assert [n["name"] for n in gltf["nodes"]] == ["cari4d", "object", "body"]
    (prim,) = gltf["meshes"][gltf["nodes"][2]["mesh"]]["primitives"]
    assert gltf["meshes"][gltf["nodes"][2]["mesh"]]["extras"]["targetNames"] == ["frame_000002", "frame_000004"]

    def floats(acc):
        a, v = gltf["accessors"][acc], gltf["bufferViews"][gltf["accessors"][acc]["bufferView"]]
        return np.frombuffer(binary, np.float32, a["count"] * 3, v["byteOffset"]).reshape(-1, 3)

    base = floats(prim["attributes"]["POSITION"])
    np.testing.assert_allclose(base, track.human.vertices[0], atol=1e-6)
    for k, t in enumerate(prim["targets"]):
        np.testing.assert_allclose(base + floats(t["POSITION"]), track.human.vertices[k + 1], atol=1e-5)
    times = gltf["accessors"][gltf["animations"][0]["samplers"][0]["input"]]
    assert times["max"] == [pytest.approx(4 / 30.0)]


def test_smpl_export_of_an_anny_result_says_what_is_needed(tmp_path):
    save_result(tmp_path / "result.npz", _track(T=2, params={"transl": np.zeros((2, 3))}))
    with pytest.raises(InputError, match="uses the anny body model; SMPL export needs the SMPL-H body model"):
        export_cli(tmp_path / "result.npz", tmp_path / "smpl.npz", "smpl")
    with pytest.raises(InputError, match="ply, glb, smpl"):
        export_cli(tmp_path / "result.npz", tmp_path / "x", "fbx")


def test_smpl_export_reproduces_the_camera_frame_body(tmp_path):
    """With the exported parameters, SMPL's rule X = R_s (X_rest - J0) + J0 + transl gives the same
    camera-frame points as cari4d's X = R (C (X_rest - J0)) + pelvis (zero body pose)."""
    rng = np.random.default_rng(0)
    V, S, T = 30, 4, 2
    v_t, dirs = rng.normal(0, 0.3, (V, 3)), rng.normal(0, 0.01, (V, 3, S))
    reg = rng.uniform(size=(5, V))
    reg /= reg.sum(1, keepdims=True)
    model = tmp_path / "SMPLH_NEUTRAL.npz"
    np.savez(model, v_template=v_t, shapedirs=dirs, J_regressor=reg)
    betas = rng.normal(size=(1, S))
    params = {"global_orient": rng.normal(0, 1, (T, 3)), "body_pose": rng.normal(0, 0.3, (T, 21, 3)),
              "shape": betas, "transl": rng.normal(0, 1, (T, 3)) + [0, 0, 3],
              "hand_pose": rng.normal(0, 0.2, (T, 2, 15, 3))}
    track = _track(T=T, body_model="smplh", params=params)
    out = smpl_params(track, model)
    assert out["body_pose"].shape == (T, 63) and out["left_hand_pose"].shape == (T, 45)
    assert out["betas"].shape == (S,)
    rest = v_t + dirs @ betas[0]
    J0 = reg[0] @ rest
    C = np.diag([1.0, -1.0, -1.0])
    for t in range(T):
        ours = (rest - J0) @ C.T @ _rot(params["global_orient"][t]).T + params["transl"][t]
        smpl = (rest - J0) @ _rot(out["global_orient"][t]).T + J0 + out["transl"][t]
        np.testing.assert_allclose(smpl, ours, atol=1e-5)
        # a bone rotation expressed in SMPL's axes is the conjugate by C of ours
        np.testing.assert_allclose(_rot(out["body_pose"][t].reshape(21, 3)),
                                   C @ _rot(params["body_pose"][t]) @ C, atol=1e-6)
        np.testing.assert_allclose(_rot(out["right_hand_pose"][t].reshape(15, 3)),
                                   C @ _rot(params["hand_pose"][t, 1]) @ C, atol=1e-6)
    with pytest.raises(InputError, match="CARI4D_SMPLH_DIR"):
        smpl_params(track, tmp_path / "missing.npz")
