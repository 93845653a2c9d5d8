"""Numbers of the anny body backend: frame convention, fast paths, FK, keypoints, gradients."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("anny")

from cari4d.body import (  # noqa: E402
    MEDIAPIPE_HAND_NAMES,
    MEDIAPIPE_POSE_NAMES,
    BodyModel,
    BodyParams,
    load_body_model,
    mediapipe_landmarks,
)
from cari4d.core.types import Camera  # noqa: E402


@pytest.fixture(scope="module")
def body():
    return load_body_model("anny")


@pytest.fixture(scope="module")
def body64(body):
    b = body.to(dtype=torch.float64)
    b.skinning = "dense"  # a float64 warp kernel would be compiled on first use (~9 s)
    return b


def _j(body, name):
    return body.joint_names.index(name)


def _pose_slot(body, bone):
    return body.pose_joint_names.index(bone)


def random_params(body, T, seed=0, per_frame_shape=False):
    g = torch.Generator().manual_seed(seed)
    p = body.zero_params(T)
    p.body_pose = 0.3 * torch.randn(p.body_pose.shape, generator=g, dtype=body.dtype)
    p.global_orient = 0.5 * torch.randn(p.global_orient.shape, generator=g, dtype=body.dtype)
    noise = torch.randn(T, 3, generator=g, dtype=body.dtype)
    p.transl = torch.tensor([0.1, -0.2, 3.0], dtype=body.dtype) + 0.1 * noise
    p.hand_pose = 0.2 * torch.randn(T, 2, 15, 3, generator=g, dtype=body.dtype)
    S = len(body.shape_names)
    p.shape = torch.rand(T if per_frame_shape else 1, S, generator=g, dtype=body.dtype)
    return p


def test_protocol_and_sizes(body):
    assert isinstance(body, BodyModel)
    assert body.name == "anny"
    assert body.num_vertices == 13718
    assert body.faces.shape == (27420, 3) and body.faces.max() == body.num_vertices - 1
    assert len(body.joint_names) == 104 + 27 and body.joint_names[0] == "root"
    assert body.shape_names == ["gender", "age", "muscle", "weight", "height", "proportions"]
    p = body.zero_params(4)
    assert p.body_pose.shape == (4, 21, 3) and p.shape.shape == (1, 6) and p.transl.shape == (4, 3)


def test_zero_pose_is_upright_facing_camera(body):
    p = body.zero_params(1)
    p.transl = torch.tensor([[0.1, 0.2, 3.0]])
    out = body.forward(p)
    J = out.joints[0]
    # transl is the root / pelvis position.
    torch.testing.assert_close(J[_j(body, "root")], p.transl[0], atol=1e-6, rtol=0)
    rel = J - p.transl[0]
    assert rel[_j(body, "head"), 1] < -0.55  # head ~0.6 m above (towards -y) the pelvis
    assert rel[_j(body, "foot.L"), 1] > 0.75  # feet ~0.8 m below
    assert rel[_j(body, "kp_nose"), 2] < rel[_j(body, "head"), 2] - 0.08  # nose towards the camera
    assert rel[_j(body, "kp_foot_index.L"), 2] < rel[_j(body, "kp_heel.L"), 2] - 0.15  # toes point at camera
    assert rel[_j(body, "wrist.L"), 0] > 0.4 and rel[_j(body, "wrist.R"), 0] < -0.4  # left hand on +x
    height = out.vertices[0, :, 1].max() - out.vertices[0, :, 1].min()
    assert 1.55 < float(height) < 1.72


@pytest.fixture(scope="module")
def anny_ref():
    import anny

    return anny.Anny(skinning_method="lbs")


def test_matches_anny_rotated_into_camera_frame(body, anny_ref):
    p = body.zero_params(1)
    p.shape = torch.tensor([[0.2, 0.7, 0.6, 0.3, 0.8, 0.4]])
    ours = body.forward(p)
    theirs = anny_ref(pose_parameters=None, phenotype_kwargs=p.shape.double())
    R = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64)
    torch.testing.assert_close(ours.vertices[0].double(), theirs["vertices"][0] @ R.T, atol=2e-5, rtol=0)
    torch.testing.assert_close(ours.joints[0, :104].double(), theirs["bone_poses"][0, :, :3, 3] @ R.T,
                               atol=2e-5, rtol=0)


def test_posed_matches_anny_forward(body, anny_ref):
    """Random pose: our kinematics equal anny's own forward given the same local-ref deltas."""
    import roma

    p = random_params(body, 2, per_frame_shape=True)
    ours = body.forward(p)
    Rc = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64)
    deltas = {}
    for k, bone in enumerate(body.pose_joint_names):
        deltas[bone] = p.body_pose[:, k].double() @ Rc  # canonical axes -> anny axes
    for s, side in enumerate(("L", "R")):
        for k, bone in enumerate(body.hand_joint_names):
            deltas[f"{bone}.{side}"] = p.hand_pose[:, s, k].double() @ Rc
    D = torch.eye(4, dtype=torch.float64).repeat(2, 104, 1, 1)
    for bone, rv in deltas.items():
        D[:, body.bone_names.index(bone), :3, :3] = roma.rotvec_to_rotmat(rv)
    theirs = anny_ref(pose_parameters=D, phenotype_kwargs=p.shape.double())
    G = roma.rotvec_to_rotmat(p.global_orient.double()) @ Rc
    to_cam = lambda x: x @ G.transpose(-1, -2) + p.transl.double()[:, None]  # noqa: E731
    torch.testing.assert_close(ours.vertices.double(), to_cam(theirs["vertices"]), atol=3e-5, rtol=0)
    torch.testing.assert_close(ours.joints[:, :104].double(), to_cam(theirs["bone_poses"][..., :3, 3]),
                               atol=3e-5, rtol=0)


def test_global_orient_rotates_about_root(body):
    p = body.zero_params(1)
    p.transl = torch.tensor([[0.0, 0.0, 3.0]])
    a = body.forward(p, vertices=False).joints[0]
    p.global_orient = torch.tensor([[0.0, math.pi, 0.0]])  # turn around the vertical axis
    b = body.forward(p, vertices=False).joints[0]
    flip = torch.tensor([-1.0, 1.0, -1.0])
    torch.testing.assert_close(b - p.transl[0], (a - p.transl[0]) * flip, atol=1e-5, rtol=0)


def test_subset_and_joints_only_paths_equal_full(body):
    p = random_params(body, 3, per_frame_shape=True)
    full = body.forward(p, vertices=True)
    idx = np.array([5, 13717, 400, 400, 9000, 123])
    sub = body.forward(p, vertices=idx)
    np.testing.assert_array_equal(sub.vertex_indices, idx)
    torch.testing.assert_close(sub.vertices, full.vertices[:, idx], atol=1e-5, rtol=0)
    torch.testing.assert_close(sub.joints, full.joints, atol=1e-5, rtol=0)
    fast = body.forward(p, vertices=False)
    assert fast.vertices is None
    torch.testing.assert_close(fast.joints, full.joints, atol=1e-5, rtol=0)
    # The sparse warp kernel and the dense blend give the same mesh.
    method = body.skinning
    try:
        body.skinning = "dense"
        dense = body.forward(p)
    finally:
        body.skinning = method
    torch.testing.assert_close(dense.vertices, full.vertices, atol=1e-5, rtol=0)


def test_rigidly_skinned_vertices_keep_distance_to_their_bone_head(body):
    # A vertex skinned (weight > 0.999) to one bone moves rigidly with that bone's head.
    p = random_params(body, 2)
    p.shape = body.zero_params(1).shape
    out = body.forward(p)
    zero = body.forward(body.zero_params(1))
    w = body._weights
    for bone in ("lowerarm01.L", "foot.R", "finger3-3.L", "head"):
        b = body.bone_names.index(bone)
        verts = torch.nonzero(w[:, b] > 0.999).flatten()
        assert len(verts) > 10, bone
        d0 = (zero.vertices[0, verts] - zero.joints[0, b]).norm(dim=-1)
        d = (out.vertices[:, verts] - out.joints[:, b, None]).norm(dim=-1)
        torch.testing.assert_close(d, d0.expand_as(d), atol=1e-5, rtol=0)


def test_elbow_rotation_by_90_degrees_moves_wrist_as_expected(body):
    p = body.zero_params(1)
    z = body.forward(p, vertices=False).joints[0]
    elbow, wrist, shoulder = (z[_j(body, n)] for n in ("lowerarm01.L", "wrist.L", "upperarm01.L"))
    forearm, upper = wrist - elbow, elbow - shoulder
    axis = torch.linalg.cross(upper, forearm)
    axis = axis / axis.norm()  # the elbow's flexion axis, perpendicular to the forearm
    p.body_pose[0, _pose_slot(body, "lowerarm01.L")] = axis * (math.pi / 2)
    posed = body.forward(p, vertices=False).joints[0]
    new_forearm = posed[_j(body, "wrist.L")] - posed[_j(body, "lowerarm01.L")]
    torch.testing.assert_close(posed[_j(body, "lowerarm01.L")], elbow, atol=1e-6, rtol=0)  # elbow stays
    L = float(forearm.norm())
    assert 0.2 < L < 0.26
    assert abs(float(new_forearm.norm()) - L) < 1e-5
    assert abs(float(new_forearm @ forearm) / L**2) < 1e-5  # 90 degrees
    moved = float((posed[_j(body, "wrist.L")] - wrist).norm())
    assert abs(moved - math.sqrt(2) * L) < 1e-5
    # Rodrigues: R(axis, 90 deg) f = axis x f for f perpendicular to the axis.
    torch.testing.assert_close(new_forearm, torch.linalg.cross(axis, forearm), atol=1e-5, rtol=0)
    # The right arm and the legs did not move.
    for n in ("wrist.R", "foot.L", "head"):
        torch.testing.assert_close(posed[_j(body, n)], z[_j(body, n)], atol=1e-6, rtol=0)


def t_pose(body, T=1):
    """Zero pose with both upper arms raised to horizontal (rotation about the camera z axis)."""
    p = body.zero_params(T)
    z = body.forward(p, vertices=False).joints[0]
    for s, sign in (("L", 1.0), ("R", -1.0)):
        v = z[_j(body, f"lowerarm01.{s}")] - z[_j(body, f"upperarm01.{s}")]
        angle = math.atan2(float(v[1]), abs(float(v[0])))  # how far the arm hangs below horizontal
        p.body_pose[:, _pose_slot(body, f"upperarm01.{s}"), 2] = -sign * angle
    return p


def test_t_pose_mediapipe_landmarks_project_left_right_correctly(body):
    cam = Camera.from_fov(160, 120, hfov_deg=30.0)
    p = t_pose(body)
    p.transl = torch.tensor([[0.0, 0.0, 3.0]])
    out = body.forward(p, vertices=False)
    lm = mediapipe_landmarks(body, out)[0]
    assert lm.shape == (33, 3) and torch.isfinite(lm).all()
    uv = cam.project(lm.double().numpy())
    u = {n: uv[i, 0] for i, n in enumerate(MEDIAPIPE_POSE_NAMES)}
    v = {n: uv[i, 1] for i, n in enumerate(MEDIAPIPE_POSE_NAMES)}
    # The person's left is on the image right; the arm runs shoulder -> elbow -> wrist outwards.
    assert u["left_shoulder"] > cam.cx + 10 and u["right_shoulder"] < cam.cx - 10
    assert u["left_shoulder"] < u["left_elbow"] < u["left_wrist"]
    assert u["right_shoulder"] > u["right_elbow"] > u["right_wrist"]
    # Horizontal upper arms: the elbow is at shoulder height (0.5 px here = 5 mm at 3 m).
    assert abs(v["left_elbow"] - v["left_shoulder"]) < 0.5 and abs(v["right_elbow"] - v["right_shoulder"]) < 0.5
    # Shoulder width: 0.33 m at 3 m with fx = 298.6 px -> 32.8 px.
    assert abs((u["left_shoulder"] - u["right_shoulder"]) - cam.fx * 0.33 / 3.0) < 0.5
    # Top to bottom: eyes above nose above mouth above shoulders above hips above knees above ankles.
    top_down = ["left_eye", "nose", "mouth_left", "left_shoulder", "left_hip", "left_knee", "left_ankle"]
    assert all(v[a] < v[b] for a, b in zip(top_down, top_down[1:]))
    right_to_left = ["right_eye_outer", "right_eye", "right_eye_inner", "nose", "left_eye_inner", "left_eye",
                     "left_eye_outer"]
    assert all(u[a] < u[b] for a, b in zip(right_to_left, right_to_left[1:]))
    assert u["right_ear"] < u["right_eye_outer"] and u["left_ear"] > u["left_eye_outer"]
    assert u["mouth_right"] < u["nose"] < u["mouth_left"]
    # Symmetry of the zero-shape body about the image centre column (< 0.05 px).
    for name in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle", "ear", "heel"):
        assert abs((u[f"left_{name}"] - cam.cx) + (u[f"right_{name}"] - cam.cx)) < 0.05, name


def test_mediapipe_hand_landmarks_ordered_along_fingers(body):
    out = body.forward(body.zero_params(1), vertices=False)
    for side in ("left", "right"):
        idx = body.mediapipe_hand_indices(side)
        assert idx.shape == (21,) and (idx >= 0).all() and len(set(idx.tolist())) == 21
        h = body.mediapipe_hand_landmarks(out, side)[0]
        d = (h - h[0]).norm(dim=-1)  # distance from the wrist grows along each finger
        for f in range(5):
            chain = [1 + 4 * f + k for k in range(4)]
            assert all(d[a] < d[b] for a, b in zip(chain, chain[1:])), (side, MEDIAPIPE_HAND_NAMES[chain[0]])
        sign = 1 if side == "left" else -1
        assert (sign * h[:, 0] > 0.4).all()
    pose_idx = body.mediapipe_pose_indices()
    assert pose_idx.shape == (33,) and (pose_idx >= 0).all()


def test_hand_points_and_finger_curl(body):
    p = body.zero_params(1)
    out = body.forward(p, vertices=False)
    for side in ("left", "right"):
        pts = body.hand_point_indices(side)
        assert len(pts) == 26 and pts[0] == _j(body, f"wrist.{'L' if side == 'left' else 'R'}")
        assert pts[1] == body.palm_index(side)
        wrist, palm = out.joints[0, pts[0]], out.joints[0, body.palm_index(side)]
        assert 0.03 < float((palm - wrist).norm()) < 0.08
    # Curling every finger by 1.2 rad closes the hand: tips approach the palm point.
    tips = [_j(body, f"kp_fingertip{f}.L") for f in range(2, 6)]
    palm_i = body.palm_index("left")
    before = (out.joints[0, tips] - out.joints[0, palm_i]).norm(dim=-1)
    p.hand_pose = body.finger_curl_to_hand_pose(torch.full((1, 2, 5), 1.2))
    closed = body.forward(p, vertices=False).joints[0]
    after = (closed[tips] - closed[palm_i]).norm(dim=-1)
    assert (after < 0.6 * before).all(), (before, after)
    # Curl does not move the wrist or the knuckles.
    for n in ("wrist.L", "finger2-1.L", "finger5-1.L"):
        torch.testing.assert_close(closed[_j(body, n)], out.joints[0, _j(body, n)], atol=1e-6, rtol=0)


def test_parts_and_colours(body):
    labels = body.vertex_part_labels()
    assert labels.shape == (body.num_vertices,) and set(labels.tolist()) == set(range(14))
    colors = body.part_colors()
    assert colors.shape == (body.num_vertices, 3) and colors.dtype == np.uint8
    assert len(np.unique(colors, axis=0)) == 14
    v = body.forward(body.zero_params(1)).vertices[0].numpy()
    names = body.part_names
    assert (v[labels == names.index("hand.L"), 0] > 0.35).all()
    assert (v[labels == names.index("foot.R"), 1] > 0.6).all()
    assert (v[labels == names.index("head"), 1] < -0.45).all()
    hand = body.part_vertex_indices("hand.L", "forearm.L")
    assert len(hand) == (labels == names.index("hand.L")).sum() + (labels == names.index("forearm.L")).sum()
    assert (v[hand, 0] > 0.25).all()


def test_params_round_trip(body):
    p = random_params(body, 3)
    d = body.params_to_numpy(p)
    assert set(d) == {"global_orient", "body_pose", "shape", "transl", "hand_pose"}
    assert all(a.dtype == np.float32 for a in d.values())
    q = body.params_from_numpy({f"body_params_{k}": v for k, v in d.items()})
    for k, v in p.tensors().items():
        torch.testing.assert_close(getattr(q, k), v, atol=0, rtol=0)
    torch.testing.assert_close(body.forward(q, vertices=False).joints, body.forward(p, vertices=False).joints)
    p.hand_pose = None
    assert "hand_pose" not in body.params_to_numpy(p)
    assert body.params_from_numpy(body.params_to_numpy(p)).hand_pose is None


def test_per_frame_shape_changes_height(body):
    p = body.zero_params(2)
    p.shape = torch.full((2, 6), 0.5)
    p.shape[1, 4] = 1.0
    v = body.forward(p).vertices
    h = v[:, :, 1].max(1).values - v[:, :, 1].min(1).values
    assert float(h[1] - h[0]) > 0.1


def _finite_difference_check(body64, field, index, vertices):
    p = random_params(body64, 2, seed=3)
    p.shape = p.shape.clamp(0.2, 0.8)  # away from the phenotype anchors' kinks
    g = torch.Generator().manual_seed(1)
    w = torch.randn(2, len(body64.joint_names), 3, generator=g, dtype=torch.float64)

    def loss(pp):
        out = body64.forward(pp, vertices=vertices)
        val = (out.joints * w).sum()
        if out.vertices is not None:
            val = val + out.vertices[:, ::97].square().sum()
        return val

    p.requires_grad_()
    loss(p).backward()
    analytic = float(getattr(p, field).grad[index])
    eps = 1e-6
    with torch.no_grad():
        plus, minus = p.clone(), p.clone()
        getattr(plus, field)[index] += eps
        getattr(minus, field)[index] -= eps
        numeric = (float(loss(plus)) - float(loss(minus))) / (2 * eps)
    assert abs(numeric) > 1e-3, (field, numeric)
    assert abs(analytic - numeric) < 1e-5 * max(1.0, abs(numeric)), (field, analytic, numeric)


@pytest.mark.parametrize("field,index,vertices", [
    ("body_pose", (0, 7, 2), False),  # upperarm01.L
    ("body_pose", (1, 16, 0), np.arange(0, 13718, 50)),  # lowerleg01.L
    ("global_orient", (1, 0), True),
    ("transl", (0, 2), False),
    ("shape", (0, 4), False),  # height
    ("shape", (0, 0), np.arange(0, 13718, 50)),  # gender
    ("hand_pose", (0, 0, 4, 1), False),
])
def test_gradients_match_finite_differences(body64, field, index, vertices):
    _finite_difference_check(body64, field, index, vertices)


def test_body_params_frames_keeps_shared_shape(body):
    p = random_params(body, 4)
    q = p.frames(slice(1, 3))
    assert q.num_frames == 2 and q.shape.shape == (1, 6) and q.hand_pose.shape == (2, 2, 15, 3)
    torch.testing.assert_close(q.body_pose, p.body_pose[1:3])
    assert isinstance(q, BodyParams)


def test_vertex_index_argument_forms(body):
    p = body.zero_params(1)
    idx = [10, 20, 30]
    a = body.forward(p, vertices=np.array(idx)).vertices
    torch.testing.assert_close(body.forward(p, vertices=idx).vertices, a)
    torch.testing.assert_close(body.forward(p, vertices=torch.tensor(idx)).vertices, a)
    with pytest.raises(ValueError):
        body.hand_point_indices("middle")


def test_rest_data_cache_matches_uncached_and_follows_shape_changes(body):
    """A constant shape reuses its rest data; values equal the uncached (grad) path, and an
    in-place change of the shape is seen (the cache compares values, not tensor identity)."""
    p = random_params(body, 2, seed=3)
    p.shape[0, body.shape_names.index("height")] = 0.1
    idx = np.arange(0, body.num_vertices, 97)
    a = body.forward(p, vertices=idx)
    assert body._rest_data(p.shape) is body._rest_data(p.shape.clone())  # cached by value
    g = p.clone()
    g.shape.requires_grad_(True)
    b = body.forward(g, vertices=idx)
    assert body._rest_data(g.shape) is not body._rest_data(p.shape)  # grad: never cached
    torch.testing.assert_close(a.joints, b.joints.detach(), atol=0.0, rtol=0.0)
    torch.testing.assert_close(a.vertices, b.vertices.detach(), atol=0.0, rtol=0.0)
    h0 = float(np.ptp(body.forward(p).vertices[0, :, 1].numpy()))
    with torch.no_grad():
        p.shape[0, body.shape_names.index("height")] = 0.9  # in place, same tensor object
    h1 = float(np.ptp(body.forward(p).vertices[0, :, 1].numpy()))
    assert h1 > h0 + 0.1, (h0, h1)
