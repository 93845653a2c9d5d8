"""The smplh backend on stand-in SMPL-H files written by the test (the real files are licence-gated)."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from cari4d.body import BodyModel, default_smplh_path, load_body_model, mediapipe_landmarks  # noqa: E402
from cari4d.body.smplh_model import R_CANON, SMPLH_JOINT_NAMES, SMPLHBody  # noqa: E402
from cari4d.core.errors import BackendUnavailable  # noqa: E402

# SMPL-H kinematic tree (parents of the 52 joints).
PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19,
           20, 22, 23, 20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35,
           21, 37, 38, 21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50]


def _skeleton() -> np.ndarray:
    """(52, 3) rest joints of a stick figure in SMPL's frame (y up, facing +z, left on +x)."""
    J = np.zeros((52, 3))
    body = {0: (0, 0.9, 0), 1: (0.09, 0.82, 0), 2: (-0.09, 0.82, 0), 3: (0, 1.0, 0), 4: (0.1, 0.45, 0),
            5: (-0.1, 0.45, 0), 6: (0, 1.12, 0), 7: (0.1, 0.08, 0), 8: (-0.1, 0.08, 0), 9: (0, 1.25, 0),
            10: (0.1, 0.02, 0.12), 11: (-0.1, 0.02, 0.12), 12: (0, 1.45, 0), 13: (0.08, 1.38, 0),
            14: (-0.08, 1.38, 0), 15: (0, 1.6, 0.02), 16: (0.18, 1.38, 0), 17: (-0.18, 1.38, 0),
            18: (0.45, 1.38, 0), 19: (-0.45, 1.38, 0), 20: (0.70, 1.38, 0), 21: (-0.70, 1.38, 0)}
    for j, p in body.items():
        J[j] = p
    for side, wrist, start in ((1, 20, 22), (-1, 21, 37)):
        for f in range(5):
            for k in range(3):
                J[start + 3 * f + k] = J[wrist] + (side * (0.09 + 0.025 * k), 0, 0.02 * (f - 2))
    return J


def write_standin(path, V=240, posedirs=True, seed=0):
    """A tiny SMPL-H-format npz: every vertex near its home joint, some blended with the parent."""
    rng = np.random.default_rng(seed)
    J = _skeleton()
    home = np.arange(V) % 52
    v = J[home] + rng.normal(0, 0.02, (V, 3))
    weights = np.zeros((V, 52))
    weights[np.arange(V), home] = 1.0
    blend = (np.arange(V) % 3 == 0) & (home > 0)
    weights[blend, home[blend]] = 0.7
    weights[blend, np.array(PARENTS)[home[blend]]] = 0.3
    jreg = np.zeros((52, V))
    jreg[home, np.arange(V)] = 1.0
    jreg /= jreg.sum(1, keepdims=True)
    # Make the regressed joints the skeleton exactly (shift each blob to its joint).
    v += (J - jreg @ v)[home]
    arrays = dict(v_template=v, shapedirs=rng.normal(0, 0.01, (V, 3, 16)), J_regressor=jreg,
                  weights=weights, kintree_table=np.stack([np.array(PARENTS) % 2**32, np.arange(52)]),
                  f=rng.integers(0, V, (2 * V, 3)), hands_meanl=rng.normal(0, 0.1, 45),
                  hands_meanr=rng.normal(0, 0.1, 45))
    if posedirs:
        arrays["posedirs"] = rng.normal(0, 0.002, (V, 3, 459))
    np.savez(path, **arrays)
    return arrays


def reference_lbs(a, betas, body_pose, hand_pose, global_orient, transl):
    """Independent numpy SMPL-H (per joint loop, scipy rotations), output in the camera frame."""
    from scipy.spatial.transform import Rotation

    C = R_CANON
    v = a["v_template"] + a["shapedirs"][..., :len(betas)] @ betas
    J = a["J_regressor"] @ v
    hand_mean = np.stack([a["hands_meanl"], a["hands_meanr"]]).reshape(2, 15, 3)
    rv = np.concatenate([np.zeros((1, 3)), body_pose @ C, (hand_pose @ C + hand_mean).reshape(30, 3)])
    R = Rotation.from_rotvec(rv).as_matrix()
    if "posedirs" in a:
        v = v + a["posedirs"] @ (R[1:] - np.eye(3)).reshape(-1)
    G = np.zeros((52, 4, 4))
    for i in range(52):
        L = np.eye(4)
        L[:3, :3] = R[i]
        L[:3, 3] = J[i] - (J[PARENTS[i]] if i else 0)
        G[i] = G[PARENTS[i]] @ L if i else L
    posed_j = G[:, :3, 3].copy()
    A = G.copy()
    A[:, :3, 3] -= np.einsum("jab,jb->ja", G[:, :3, :3], J)
    Tv = np.einsum("vj,jab->vab", a["weights"], A)
    verts = np.einsum("vab,vb->va", Tv[:, :3, :3], v) + Tv[:, :3, 3]
    Rg = Rotation.from_rotvec(global_orient).as_matrix() @ C
    to_cam = lambda x: (x - J[0]) @ Rg.T + transl  # noqa: E731
    return to_cam(verts), to_cam(posed_j)


@pytest.fixture(scope="module")
def standin(tmp_path_factory):
    path = tmp_path_factory.mktemp("smplh") / "SMPLH_NEUTRAL.npz"
    arrays = write_standin(path)
    return path, arrays, SMPLHBody(path=path, dtype=torch.float64)


def test_missing_file_names_expected_path(tmp_path, monkeypatch):
    monkeypatch.setenv("CARI4D_SMPLH_DIR", str(tmp_path / "nowhere"))
    with pytest.raises(BackendUnavailable) as err:
        load_body_model("smplh")
    assert str(tmp_path / "nowhere" / "SMPLH_NEUTRAL.npz") in str(err.value)
    monkeypatch.delenv("CARI4D_SMPLH_DIR")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert default_smplh_path() == tmp_path / ".cache/cari4d/smplh/SMPLH_NEUTRAL.npz"
    with pytest.raises(BackendUnavailable, match=r"\.cache/cari4d/smplh/SMPLH_NEUTRAL\.npz"):
        load_body_model("smplh")


def test_loads_from_env_dir(standin, monkeypatch):
    path, _, _ = standin
    monkeypatch.setenv("CARI4D_SMPLH_DIR", str(path.parent))
    m = load_body_model("smplh")
    assert isinstance(m, BodyModel) and m.name == "smplh"
    assert m.num_vertices == 240 and m.faces.shape == (480, 3)
    assert m.joint_names[:52] == list(SMPLH_JOINT_NAMES) and len(m.joint_names) == 54  # + 2 palms
    assert m.zero_params(3).body_pose.shape == (3, 21, 3) and m.shape_names[-1] == "beta9"


def test_matches_independent_reference(standin):
    _, a, m = standin
    rng = np.random.default_rng(1)
    p = m.zero_params(2)
    p.body_pose = torch.as_tensor(rng.normal(0, 0.4, (2, 21, 3)))
    p.hand_pose = torch.as_tensor(rng.normal(0, 0.3, (2, 2, 15, 3)))
    p.global_orient = torch.as_tensor(rng.normal(0, 0.8, (2, 3)))
    p.transl = torch.as_tensor(rng.normal(0, 1, (2, 3)))
    p.shape = torch.as_tensor(rng.normal(0, 1, (1, 10)))
    out = m.forward(p)
    for t in range(2):
        verts, joints = reference_lbs(a, p.shape[0].numpy(), p.body_pose[t].numpy(), p.hand_pose[t].numpy(),
                                      p.global_orient[t].numpy(), p.transl[t].numpy())
        np.testing.assert_allclose(out.vertices[t].numpy(), verts, atol=1e-9)
        np.testing.assert_allclose(out.joints[t, :52].numpy(), joints, atol=1e-9)
    idx = np.array([3, 239, 17, 17])
    sub = m.forward(p, vertices=idx)
    torch.testing.assert_close(sub.vertices, out.vertices[:, idx], atol=1e-9, rtol=0)
    torch.testing.assert_close(m.forward(p, vertices=False).joints, out.joints, atol=1e-9, rtol=0)


def test_frame_convention_and_elbow(standin):
    _, _, m = standin
    p = m.zero_params(1)
    p.transl = torch.tensor([[0.2, 0.1, 2.5]], dtype=torch.float64)
    J = m.forward(p, vertices=False).joints[0]
    j = m.joint_names.index
    torch.testing.assert_close(J[j("pelvis")], p.transl[0])
    assert J[j("head"), 1] < J[j("pelvis"), 1] - 0.6  # head towards -y
    assert J[j("left_wrist"), 0] > J[j("pelvis"), 0] + 0.6  # left hand on +x
    assert J[j("left_foot"), 2] < J[j("left_ankle"), 2] - 0.1  # toes towards the camera
    # 90 degrees about the camera y axis at the left elbow swings the forearm (0.25 m) towards -z.
    p.body_pose[0, m.pose_joint_names.index("left_elbow")] = torch.tensor([0.0, math.pi / 2, 0.0])
    J2 = m.forward(p, vertices=False).joints[0]
    forearm = J2[j("left_wrist")] - J2[j("left_elbow")]
    torch.testing.assert_close(forearm, torch.tensor([0.0, 0.0, -0.25], dtype=torch.float64), atol=1e-7, rtol=0)
    # The palm centre is the wrist-knuckle midpoint and follows the hand.
    knuckles = J2[[j(f"left_{f}1") for f in ("index", "middle", "ring", "pinky")]].mean(0)
    torch.testing.assert_close(J2[m.palm_index("left")], 0.5 * (J2[j("left_wrist")] + knuckles))


def test_full_topology_keypoints_and_mediapipe(tmp_path):
    path = tmp_path / "SMPLH_NEUTRAL.npz"
    write_standin(path, V=6890, posedirs=False)
    m = SMPLHBody(path=path)
    assert "kp_nose" in m.joint_names and len(m.joint_names) == 52 + 2 + 21
    out = m.forward(m.zero_params(2))
    lm = mediapipe_landmarks(m, out)
    idx = m.mediapipe_pose_indices()
    assert (idx == -1).sum() == 6  # eye corners (4) and mouth corners (2) have no SMPL-H counterpart
    torch.testing.assert_close(lm[:, 0], out.vertices[:, 332])  # nose vertex
    torch.testing.assert_close(lm[:, 15], out.joints[:, 20])  # left wrist joint
    assert torch.isnan(lm[:, 1]).all() and torch.isfinite(lm[:, 0]).all()
    hand = m.mediapipe_hand_indices("right")
    assert (hand >= 0).all() and m.joint_names[hand[4]] == "kp_fingertip1.R"
    assert len(m.hand_point_indices("left")) == 22
    fast = m.forward(m.zero_params(2), vertices=False)
    torch.testing.assert_close(fast.joints, out.joints, atol=1e-6, rtol=0)
    labels = m.vertex_part_labels()
    assert labels.min() >= 0 and labels.max() < 14 and m.part_colors().shape == (6890, 3)


def test_gradients_and_round_trip(standin):
    _, _, m = standin
    rng = np.random.default_rng(2)
    p = m.zero_params(1)
    p.body_pose = torch.as_tensor(rng.normal(0, 0.3, (1, 21, 3)))
    p.shape = torch.as_tensor(rng.normal(0, 1, (1, 10)))
    w = torch.as_tensor(rng.normal(size=(1, 240, 3)))

    def loss(pp):
        return (m.forward(pp).vertices * w).sum()

    p.requires_grad_()
    loss(p).backward()
    for field, index in (("body_pose", (0, 17, 1)), ("shape", (0, 2)), ("global_orient", (0, 0))):
        eps = 1e-6
        with torch.no_grad():
            a, b = p.clone(), p.clone()
            getattr(a, field)[index] += eps
            getattr(b, field)[index] -= eps
            numeric = (float(loss(a)) - float(loss(b))) / (2 * eps)
        assert abs(numeric) > 1e-3
        assert abs(float(getattr(p, field).grad[index]) - numeric) < 1e-6 * max(1, abs(numeric))
    q = m.params_from_numpy(m.params_to_numpy(p.detach()))
    ref = m.forward(p.detach()).vertices
    torch.testing.assert_close(m.forward(q).vertices, ref, atol=1e-5, rtol=0)  # float32 storage


def test_finger_curl_bends_towards_palm(standin):
    _, _, m = standin
    p = m.zero_params(1)
    j = m.joint_names.index
    flat = m.forward(p, vertices=False).joints[0]
    p.hand_pose = m.finger_curl_to_hand_pose(torch.full((1, 2, 5), 0.5, dtype=torch.float64))
    curled = m.forward(p, vertices=False).joints[0]
    for side in ("left", "right"):
        for f in ("index", "middle", "ring", "pinky", "thumb"):
            moved = curled[j(f"{side}_{f}3")] - flat[j(f"{side}_{f}3")]
            # Rest palms face down; curling moves the distal joints down (+y in the camera frame).
            assert moved[1] > 0.01, (side, f, moved)
        torch.testing.assert_close(curled[j(f"{side}_wrist")], flat[j(f"{side}_wrist")])
    axes = m.finger_curl_axes()
    torch.testing.assert_close(axes.norm(dim=-1), torch.ones(2, 15, dtype=torch.float64))
