"""Joint optimisation: loss terms on plain tensors, the fast anny joints, and end-to-end scenes.

End-to-end scenes use the real anny body (zero pose, 3 m in front of the camera), a few frames
and a few hundred steps, with torch on one thread (the optimiser's default on the CPU).
"""

from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from cari4d.joint import losses as L
from cari4d.joint import penetration as PN
from cari4d.joint.body_proxy import hand_skin_depth, make_joint_function
from cari4d.joint.optimization import JointOptConfig, Keypoints2D, keypoints_from_observations, optimize_joint
from cari4d.joint.problem import is_closed
from cari4d.joint.schedule import lr_factor, window
from cari4d.core.types import Camera, ObjectTrack

CAM = Camera.from_fov(160, 120, 60.0)


# ---------------------------------------------------------------------------------------------- losses
def test_contact_loss_min_over_hand_points_and_gating():
    hand = torch.tensor([[[[0.05, 0, 0], [0.2, 0, 0]], [[0.0, 0.3, 0], [0.0, 0.3, 0]]]])  # (1, 2, 2, 3)
    obj = torch.zeros(1, 1, 3)
    # Left hand: nearest point at 5 cm -> 0.0025; right hand inactive.
    assert L.contact_loss(hand, obj, torch.tensor([[1.0, 0.0]])).item() == pytest.approx(0.0025, rel=1e-5)
    assert L.contact_loss(hand, obj, torch.tensor([[1.0, 0.0]]), "mean").item() == pytest.approx(
        (0.0025 + 0.04) / 2, rel=1e-5)
    assert L.contact_loss(hand, obj, torch.tensor([[0.0, 1.0]])).item() == pytest.approx(0.09, rel=1e-5)


def test_contact_loss_skin_offset_pulls_to_the_skin_depth():
    hand = torch.tensor([[[[0.05, 0, 0], [0.2, 0, 0]], [[0.0, 0.3, 0], [0.0, 0.3, 0]]]])  # (1, 2, 2, 3)
    obj = torch.zeros(1, 1, 3)
    active = torch.tensor([[1.0, 0.0]])
    off = torch.tensor([[0.02, 0.0], [0.0, 0.0]])
    # Left hand: the 5 cm point 2 cm deep -> (0.05 - 0.02)^2; the search and a given nearest agree.
    assert L.contact_loss(hand, obj, active, offset=off).item() == pytest.approx(0.0009, rel=1e-4)
    near = torch.zeros(1, 2, 2, dtype=torch.long)
    assert L.contact_loss(hand, obj, active, nearest=near, offset=off).item() == pytest.approx(0.0009, rel=1e-4)
    # The point whose distance best matches its depth wins: 20 cm away but 20 cm deep -> 0.
    off2 = torch.tensor([[0.0, 0.2], [0.0, 0.0]])
    assert L.contact_loss(hand, obj, active, offset=off2).item() == pytest.approx(0.0, abs=1e-8)
    assert L.contact_loss(hand, obj, active, nearest=near, offset=off2).item() == pytest.approx(0.0, abs=1e-8)


def test_hand_penetration_loss_counts_only_points_inside_their_skin_depth():
    signed = torch.tensor([[[0.02, -0.01], [-0.5, -0.5]]])  # (1, 2 hands, 2 points), m; right hand inactive
    active = torch.tensor([[1.0, 0.0]])
    off = torch.tensor([[0.005, 0.005], [0.0, 0.0]])
    # 2 cm outside: beyond its 5 mm skin depth -> 0; 1 cm inside: (0.005 + 0.01)^2.
    assert L.hand_penetration_loss(signed, active, off).item() == pytest.approx(0.015 ** 2, rel=1e-5)
    assert L.hand_penetration_loss(signed, active).item() == pytest.approx(0.01 ** 2, rel=1e-5)
    assert L.hand_penetration_loss(signed, torch.zeros(1, 2), off).item() == 0.0


def test_sdf_grid_matches_a_box_and_its_gradient_points_out():
    half = np.array([0.1, 0.05, 0.05])
    box = trimesh.creation.box(2 * half)
    grid = L.SDFGrid(box.vertices, box.faces, resolution=64)
    g = torch.Generator().manual_seed(0)
    x = (torch.rand(2000, 3, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor([0.2, 0.15, 0.15], dtype=torch.float64)
    q = np.abs(x.numpy()) - half
    exact = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
    got = grid(x.float()).numpy()
    on_grid = (np.abs(x.numpy()) <= half + 0.03).all(1)
    assert np.abs(got - exact)[on_grid].max() < grid.voxel  # trilinear: within a cell (4 mm here)
    assert np.median(np.abs(got - exact)[on_grid]) < 0.002
    # beyond the grid: the border value plus the way there, an upper bound that stays outside
    assert (got[~on_grid] > 0).all() and (got[~on_grid] >= exact[~on_grid] - grid.voxel).all()
    p = torch.tensor([[0.09, 0.0, 0.0]], requires_grad=True)  # 1 cm inside the +x face
    grid(p).sum().backward()
    assert p.grad[0, 0] > 0.9 and abs(float(p.grad[0, 1])) < 0.1  # the way out


def test_closed_meshes_only_have_an_inside():
    box = trimesh.creation.box((0.2, 0.1, 0.1))
    assert is_closed(box.vertices, box.faces)
    split_v = box.vertices[box.faces].reshape(-1, 3)  # a template with split vertices still closes up
    assert is_closed(split_v, np.arange(len(split_v)).reshape(-1, 3))
    assert not is_closed(box.vertices, box.faces[1:])  # one face missing: no inside


def test_joints2d_loss_known_projection_and_gate():
    j = torch.tensor([[[0.1, -0.2, 2.0], [0.0, 0.0, 1.0]]])
    cam = Camera(100.0, 100.0, 50.0, 40.0, 100, 80)
    uv = torch.tensor([[[55.0 + 3.0, 30.0 - 4.0], [0.0, 0.0]]])  # first: 5 px off; second gated
    v = L.joints2d_loss(j, cam.fx, cam.fy, cam.cx, cam.cy, uv, torch.tensor([[1.0, 0.0]]))
    assert v.item() == pytest.approx(25.0, rel=1e-5)


def test_acceleration_loss_zero_for_constant_velocity_and_exact_for_quadratic():
    t = torch.arange(6, dtype=torch.float32)
    lin = torch.stack([t, 2 * t, -t], -1)[:, None]
    assert L.acceleration_loss(lin).item() == pytest.approx(0.0, abs=1e-9)
    quad = torch.stack([t * t, 0 * t, 0 * t], -1)[:, None]  # second difference 2 everywhere
    assert L.acceleration_loss(quad).item() == pytest.approx(4.0, rel=1e-6)
    assert L.translation_prior(torch.ones(3, 3), torch.zeros(3, 3)).item() == pytest.approx(3.0)


def _square_mask(H=48, W=64, x0=20, x1=40, y0=10, y1=30):
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def test_mask_targets_distance_and_occlusion():
    m = _square_mask()
    h = np.zeros_like(m)
    h[10:30, 40:50] = True  # the person covers the strip right of the object
    mt = L.build_mask_targets([m], [h], m.shape, roi_size=96, n_pixels=64)
    uv = torch.tensor([[[30.0, 20.0], [45.0, 20.0], [55.0, 20.0], [30.0, 35.0], [30.0, 100.0]]])
    d = L.sample_roi_map(mt.dt, mt.roi, uv)[0]
    # inside the mask; behind the person (allowed); 6 px right of the person; 6 px below the
    # mask; far outside the ROI and the image (distance keeps growing with the point).
    assert d[0].item() == pytest.approx(0.0, abs=0.3)
    assert d[1].item() == pytest.approx(0.0, abs=0.3)
    assert d[2].item() == pytest.approx(6.0, abs=0.6)
    assert d[3].item() == pytest.approx(6.0, abs=0.6)
    assert d[4].item() == pytest.approx(71.0, abs=2.0)
    # Object-only pixels exclude the occluded strip; they lie in the object mask.
    px = mt.pixels[0][mt.pix_valid[0] > 0].numpy().astype(int)
    assert len(px) == 64 and m[px[:, 1], px[:, 0]].all() and not h[px[:, 1], px[:, 0]].any()


def test_mask_chamfer_zero_on_exact_cover_and_gradient_pulls_back():
    m = _square_mask()
    mt = L.build_mask_targets([m], None, m.shape, roi_size=96, n_pixels=128)
    ys, xs = np.mgrid[10:30, 20:40]
    uv = torch.tensor(np.stack([xs.ravel(), ys.ravel()], -1)[None], dtype=torch.float32)
    base = L.mask_chamfer_loss(uv, mt.dt, mt.roi, mt.pixels, mt.pix_valid, mt.has_mask)
    assert base.item() == pytest.approx(0.0, abs=0.05)
    shift = torch.tensor([8.0, 0.0], requires_grad=True)
    loss = L.mask_chamfer_loss(uv + shift, mt.dt, mt.roi, mt.pixels, mt.pix_valid, mt.has_mask)
    loss.backward()
    # Hand-computed: 8 of 20 columns stick out by 1..8 px: A = 0.4 * mean((d - 0.5)^2) = 8.5;
    # 8 mask columns uncovered at 8..1 px: B = 0.4 * mean(d^2) = 10.2 (128 random pixels: +-1.5).
    assert loss.item() == pytest.approx(18.7, abs=1.5)
    assert shift.grad[0].item() > 0  # descent moves the points back (-x)


def test_segment_sdf_exact_for_cylinder_and_sphere_caps():
    a, b = torch.tensor([0.0, 0, 0]), torch.tensor([0.0, 0, 1.0])
    p = torch.tensor([[0.3, 0, 0.5], [0.0, 0, 1.5], [0.05, 0, 0.2]])
    sdf = PN.segment_sdf(p, a, b, torch.tensor(0.1), torch.tensor(0.1))
    assert torch.allclose(sdf, torch.tensor([0.2, 0.4, -0.05]), atol=1e-6)
    tap = PN.segment_sdf(torch.tensor([0.3, 0, 0.5]), a, b, torch.tensor(0.1), torch.tensor(0.2))
    assert tap.item() == pytest.approx(0.15, abs=1e-6)


def test_fit_capsules_recovers_tapered_radii():
    rng = np.random.default_rng(0)
    s = rng.random(4000)
    th = rng.random(4000) * 2 * np.pi
    r = 0.05 + 0.05 * s  # radius 5 cm -> 10 cm along a 1 m segment
    v = np.stack([r * np.cos(th), r * np.sin(th), s], -1)
    j = np.array([[0.0, 0, 0], [0.0, 0, 1.0]])
    proxy = PN.fit_capsules(v, j, np.array([0]), np.array([1]))
    assert proxy.r0[0] == pytest.approx(0.05, abs=2e-3) and proxy.r1[0] == pytest.approx(0.10, abs=2e-3)
    assert proxy.fit_rmse < 3e-3


def test_penetration_pairs_match_dense_sdf():
    import roma

    g = torch.Generator().manual_seed(0)
    joints = torch.tensor([[[0.0, 0, 0], [0.0, 0, 0.5], [0.0, 0.4, 0.5], [0.1, 0.1, 0.1]]]).repeat(3, 1, 1)
    joints[2] += 0.05  # the body moves in the last frame
    # Two capsules and a sphere (start = end) of radius 0.12 m at joint 3.
    proxy = PN.CapsuleProxy(np.array([0, 1, 3]), np.array([1, 2, 3]), np.array([0.1, 0.08, 0.12]),
                           np.array([0.1, 0.06, 0.12]))
    local = (torch.rand(2000, 3, generator=g) - 0.5) * torch.tensor([0.5, 1.2, 1.4])
    R = roma.rotvec_to_rotmat(0.3 * torch.randn(3, 3, generator=g))
    tr = torch.tensor([[0.0, 0.2, 0.3], [0.02, 0.2, 0.3], [0.0, 0.15, 0.35]])
    pts = torch.einsum("tij,nj->tni", R, local) + tr[:, None]
    dense = torch.relu(-PN.capsule_sdf(pts, joints, proxy)).pow(2).sum(-1).mean()
    dense2 = torch.relu(-PN.capsule_sdf(pts[1:], joints[1:], proxy)).pow(2).sum(-1).mean()
    for slack in (None, 0.02):
        pairs = PN.PenetrationPairs(proxy, margin=0.05, slack=slack)
        assert pairs.refresh(local, R, tr, joints) > 0
        assert pairs.loss(pts, joints, 0).item() == pytest.approx(dense.item(), rel=1e-5)
        # A window of the last two frames sees only those frames' pairs; points posed on demand.
        fn = lambda t, n: pts[1:][t, n]  # noqa: E731
        assert pairs.loss(fn, joints[1:], 1).item() == pytest.approx(dense2.item(), rel=1e-5)
    # The sphere as an attached point (index 3 >= n_joints = 3) supplied by a function.
    pairs = PN.PenetrationPairs(proxy, margin=0.05, n_joints=3)
    pairs.refresh(local, R, tr, joints)
    att = lambda t, a: joints[t, 3 + a]  # noqa: E731
    assert pairs.loss(pts, joints[:, :3], 0, att).item() == pytest.approx(dense.item(), rel=1e-5)
    # Dropping far candidates: fewer pairs with a slack, the same loss (checked above).
    assert PN.PenetrationPairs(proxy, 0.05, slack=0.0).refresh(local, R, tr, joints) < pairs.num_pairs


def test_penetration_pairs_gradient_equals_the_dense_one():
    """The loss differentiates only each penetrating point's nearest primitive: the gradient with
    respect to points and joints must still be the dense min's."""
    g = torch.Generator().manual_seed(1)
    proxy = PN.CapsuleProxy(np.array([0, 1]), np.array([1, 2]), np.array([0.1, 0.08]), np.array([0.1, 0.06]))
    j0 = torch.tensor([[[0.0, 0, 0], [0.0, 0, 0.5], [0.0, 0.4, 0.5]]]).repeat(2, 1, 1)
    p0 = (torch.rand(2, 3000, 3, generator=g) - 0.5) * torch.tensor([0.4, 1.0, 1.2]) + torch.tensor([0, 0.1, 0.3])
    pairs = PN.PenetrationPairs(proxy, margin=0.05, slack=0.01)
    pairs.refresh(p0[0], torch.eye(3).repeat(2, 1, 1), torch.zeros(2, 3), j0)  # both frames: same points
    grads = []
    for sparse in (True, False):
        j, p = j0.clone().requires_grad_(True), p0[:1].expand(2, -1, -1).clone().requires_grad_(True)
        loss = pairs.loss(p, j, 0) if sparse else torch.relu(-PN.capsule_sdf(p, j, proxy)).pow(2).sum(-1).mean()
        loss.backward()
        grads.append((loss.item(), j.grad, p.grad))
    (ls, gj, gp), (ld, gj_d, gp_d) = grads
    assert ls == pytest.approx(ld, rel=1e-5) and ls > 0
    assert torch.allclose(gj, gj_d, atol=1e-6) and torch.allclose(gp, gp_d, atol=1e-6)
    assert int((gp.norm(dim=-1) > 0).sum()) > 10  # many points inside: the test is not vacuous


def test_window_covers_ends_and_schedule():
    rng = np.random.default_rng(0)
    hits = np.zeros(300)
    for _ in range(2000):
        s, e = window(rng, 300, 192)
        assert e - s == 192 and 0 <= s and e <= 300
        hits[s:e] += 1
    assert hits[0] / 2000 > 0.25  # frame 0 in ~W / (2T) = 32 % of the windows (a uniform start: 1 %)
    assert window(rng, 50, 192) == (0, 50)
    cfg = JointOptConfig(n_steps=100)
    assert lr_factor(cfg, 0) == 1.0 and lr_factor(cfg, 50) == pytest.approx(0.5)
    cos = replace(cfg, lr_schedule="cosine", warmup_steps=10)
    assert lr_factor(cos, 4) == pytest.approx(0.5) and lr_factor(cos, 55) == pytest.approx(0.5)


# ---------------------------------------------------------------------------------------------- body
@pytest.fixture(scope="module")
def body():
    from cari4d.body import load_body_model

    torch.set_num_threads(1)
    return load_body_model("anny")


def _standing(bm, T, z=3.0):
    p = bm.zero_params(T)
    return replace(p, transl=torch.tensor([[0.0, 0.0, z]]).repeat(T, 1))


def test_fast_joints_match_model_forward(body):
    g = torch.Generator().manual_seed(1)
    p = body.zero_params(5)
    p = replace(p, body_pose=0.3 * torch.randn(p.body_pose.shape, generator=g),
                hand_pose=0.3 * torch.randn(5, 2, 15, 3, generator=g), global_orient=torch.randn(5, 3, generator=g),
                transl=torch.randn(5, 3, generator=g), shape=torch.full((1, 6), 0.3))
    fn, fast = make_joint_function(body, p, JointOptConfig())
    assert fast is not None  # the fast path was accepted
    with torch.no_grad():
        err = (fn(p) - body.forward(p, vertices=False).joints).abs().max().item()
    assert err < 1e-5


def test_keypoints_from_observations_maps_and_gates(body):
    from cari4d.perception.human_pose import HumanObservations

    obs = HumanObservations.empty(2)
    obs.pose_conf[:] = 0.9
    obs.hands_conf[:, 1] = 0.8
    obs.detected[:] = [True, False]
    k = keypoints_from_observations(obs, body)
    n_pose = int((body.mediapipe_pose_indices() >= 0).sum())
    assert k.uv.shape == (2, len(k.joint), 2) and len(k.joint) >= n_pose
    assert np.allclose(k.conf[1], 0.0) and k.conf[0, :n_pose].min() == pytest.approx(0.9)


def _box_signed_distance(joints, idx, pose, half):
    """(T, P) signed distance of points ``joints[:, idx]`` to a cube of half-size ``half``."""
    q = np.abs(np.einsum("tji,tpj->tpi", pose[:, :3, :3], joints[:, idx] - pose[:, None, :3, 3]))
    outside = np.linalg.norm(np.maximum(q - half, 0.0), axis=-1)
    return np.where((q < half).all(-1), -(half - q).min(-1), outside)


def _hand_box_distance(joints, idx, pose, half):
    return np.maximum(_box_signed_distance(joints, idx, pose, half), 0.0).min(-1)


def _box_beside_right_hand(body, T, gap):
    """A standing body and a 10 cm box beside its right hand (the body's right is -x), the box's +x
    face ``gap`` metres from the hand: (params, joints, hand point indices, box poses, track)."""
    p = _standing(body, T)
    with torch.no_grad():
        J = body.forward(p, vertices=False).joints.numpy()
    idx = body.hand_point_indices("right")
    palm = J[0, body.palm_index("right")]
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, :3, 3] = [J[0, idx, 0].min() - gap - 0.05, palm[1], palm[2]]
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    return p, J, idx, pose, ObjectTrack(np.asarray(box.vertices), np.asarray(box.faces), pose)


def test_hand_5cm_from_box_ends_in_contact(body):
    T = 4
    p, J, idx, pose, obj = _box_beside_right_hand(body, T, 0.05)
    d0 = _hand_box_distance(J, idx, pose, 0.05)
    assert np.allclose(d0, 0.05, atol=0.01)
    contacts = np.tile([0.0, 1.0], (T, 1))
    # No penetration term: the hands are not in the body proxy anyway (pen_exclude_hands).
    res = optimize_joint(p, body, obj, contacts, CAM, cfg=JointOptConfig(n_steps=150, w_pen=0.0))
    d1 = _hand_box_distance(res.human.joints, idx, res.object.pose, 0.05)
    assert d1.max() < 0.01
    # Both sides moved towards each other: the object along +x (the prior holds it back), the hand along -x.
    dx = res.object.pose[:, 0, 3] - pose[:, 0, 3]
    assert (dx > 0.0).all() and (dx < 0.05).all()
    assert (res.human.joints[:, idx, 0].min(1) < J[:, idx, 0].min(1) - 0.005).all()
    assert len(res.loss_log["contact"]) == res.steps_run and res.loss_log["contact"][-1] < res.loss_log["contact"][0]


@pytest.mark.parametrize("skin_points", [48, 0])
def test_hand_inside_the_box_is_pushed_out_to_the_skin(body, skin_points):
    from cari4d.joint.body_proxy import hand_joints, joint_parents

    T = 3
    p, J, idx, pose, obj = _box_beside_right_hand(body, T, -0.03)  # the face 3 cm past the hand's tip
    assert _box_signed_distance(J, idx, pose, 0.05).min() < -0.01
    skin = np.nonzero(np.isin(body._weights.argmax(1).numpy(),
                              sorted(hand_joints(body, joint_parents(body), ("right",)))))[0]
    contacts = np.tile([0.0, 1.0], (T, 1))
    cfg = JointOptConfig(n_steps=150, w_pen=0.0, hand_skin_points=skin_points)
    # The contact term alone is content with a hand point one skin depth inside the surface.
    res = optimize_joint(p, body, obj, contacts, CAM, cfg=replace(cfg, w_hand_pen=0.0))
    assert _box_signed_distance(res.human.joints, idx, res.object.pose, 0.05).min() < -0.01
    inside_before = (_box_signed_distance(res.human.vertices, skin, res.object.pose, 0.05) < 0).sum()
    res = optimize_joint(p, body, obj, contacts, CAM, cfg=cfg)
    # joints outside to within the signed-distance grid's cell (2.5 mm here) ...
    assert _box_signed_distance(res.human.joints, idx, res.object.pose, 0.05).min() > -0.0025
    assert _hand_box_distance(res.human.joints, idx, res.object.pose, 0.05).max() < 0.01  # ... and touching
    assert res.loss_log["hand_pen"][-1] < 0.01 * res.loss_log["hand_pen"][0]
    if skin_points:  # the skin itself (1 602 hand vertices, 48 of them kept out)
        sd_skin = _box_signed_distance(res.human.vertices, skin, res.object.pose, 0.05)
        assert sd_skin.min() > -0.006 and (sd_skin < 0).sum() < 0.25 * inside_before


def test_hand_skin_depth_zero_at_surface_keypoints_and_a_finger_radius_inside(body):
    idx = np.array([body.hand_point_indices(s) for s in ("left", "right")])
    d = hand_skin_depth(body, body.zero_params(1).shape, idx)
    names = [body.joint_names[i] for i in idx[0]]
    tips = [i for i, n in enumerate(names) if n.startswith("kp_")]  # palm and fingertip keypoints lie on the skin
    inner = [i for i, n in enumerate(names) if n.startswith("finger")]
    assert d.shape == idx.shape and d[:, tips].max() < 1e-3
    assert 0.002 < d[:, inner].min() and d[:, inner].max() < 0.02
    assert np.allclose(d[0], d[1], atol=2e-3)  # the two hands are mirror images


def test_body_prior_holds_the_body_against_conflicting_keypoints(body):
    T = 3
    p = _standing(body, T)
    with torch.no_grad():
        J0 = body.forward(p, vertices=False).joints.numpy()
    kp_idx = np.arange(len(body.joint_names))
    uv = CAM.project(J0[:, kp_idx]) + np.array([6.0, 0.0])  # every keypoint 6 px to the right
    obs = Keypoints2D(uv.astype(np.float32), np.ones(uv.shape[:2], np.float32), kp_idx)
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, :3, 3] = [1.0, 0.0, 3.0]
    obj = ObjectTrack(np.asarray(box.vertices), np.asarray(box.faces), pose)
    moved = {}
    for w in (0.0, 100.0):
        cfg = JointOptConfig(n_steps=100, w_pen=0.0, w_j2d=0.03, w_body_prior=w, early_stop=False)
        res = optimize_joint(p, body, obj, np.zeros((T, 2)), CAM, obs2d=obs, cfg=cfg)
        moved[w] = np.linalg.norm(res.human.joints - J0, axis=-1).mean()
        assert len(res.loss_log["body_prior"]) == res.steps_run
    assert moved[0.0] > 0.005  # the keypoints pull the limbs
    assert moved[100.0] < 0.6 * moved[0.0]


def test_contact_far_from_object_at_start_is_ignored(body):
    T = 2
    p, _, _, pose, obj = _box_beside_right_hand(body, T, 0.30)  # 30 cm beside the hand
    contacts = np.tile([0.0, 1.0], (T, 1))
    cfg = JointOptConfig(n_steps=60, w_pen=0.0)
    res = optimize_joint(p, body, obj, contacts, CAM, cfg=cfg)
    assert not res.contacts_used.any()  # beyond the 10 cm gate: not pulled
    assert np.abs(res.object.pose[:, :3, 3] - pose[:, :3, 3]).max() < 1e-4
    res = optimize_joint(p, body, obj, contacts, CAM, cfg=replace(cfg, contact_gate=None))
    assert res.contacts_used[:, 1].all()
    assert (res.object.pose[:, 0, 3] - pose[:, 0, 3]).min() > 0.005  # without the gate both are pulled


def test_tracked_nearest_follows_moving_samples():
    g = torch.Generator().manual_seed(0)
    P3 = torch.rand(300, 3, generator=g)
    y0 = P3[None, :, :2] * 100.0  # "projected" samples, px
    x = torch.rand(4, 50, 2, generator=g).mul(100.0)[None].reshape(1, 200, 2)
    cur = L.nearest_index(x, y0)
    graph = L.knn_graph(P3[:, :2], 16)
    assert (graph[:, 0] == torch.arange(300)).all()
    y = y0 + torch.tensor([1.5, -1.0])  # all samples shift by ~1/3 of their spacing
    moved = L.track_nearest(x, y, cur, graph)
    exact = L.nearest_index(x, y)
    assert (moved == exact).float().mean() > 0.99
    d = lambda i: (x - torch.gather(y, 1, i[..., None].expand(-1, -1, 2))).norm(dim=-1)  # noqa: E731
    assert (d(moved) - d(exact)).max() < 1.0  # px: a miss costs less than the spacing
    # The chamfer with the given nearest samples equals the exact search when they are exact.
    uv = y.expand(1, -1, -1)
    mt = L.build_mask_targets([_square_mask()], None, (48, 64), roi_size=32, n_pixels=16)
    a = L.mask_chamfer_loss(uv, mt.dt, mt.roi, mt.pixels, mt.pix_valid, mt.has_mask)
    b = L.mask_chamfer_loss(uv, mt.dt, mt.roi, mt.pixels, mt.pix_valid, mt.has_mask,
                            nearest=L.nearest_index(mt.pixels, uv))
    assert a.item() == pytest.approx(b.item(), rel=1e-6)


def test_object_3cm_inside_body_ends_outside(body):
    from cari4d.geometry.mesh_query import signed_distance
    from cari4d.geometry.sampling import sample_surface

    T = 2
    p = _standing(body, T)
    with torch.no_grad():
        out = body.forward(p.frames(slice(0, 1)), vertices=True)
    V, J = out.vertices[0].numpy(), out.joints[0].numpy()
    chest = J[body.joint_names.index("spine01")]
    near = V[(np.abs(V[:, 0] - chest[0]) < 0.04) & (np.abs(V[:, 1] - chest[1]) < 0.04)]
    front = near[:, 2].min()  # the body faces the camera: its front is at the smallest z
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, :3, 3] = [chest[0], chest[1], front + 0.03 - 0.05]  # back face 3 cm inside the chest
    obj = ObjectTrack(np.asarray(box.vertices), np.asarray(box.faces), pose)
    q, _, _ = sample_surface(np.asarray(box.vertices), np.asarray(box.faces), 3000, seed=1)
    sdf0 = signed_distance(q + pose[0, :3, 3], V, body.faces)
    assert sdf0.min() == pytest.approx(-0.03, abs=0.01)
    cfg = JointOptConfig(n_steps=150, pen_last_fraction=1.0, n_pen_points=3000)
    res = optimize_joint(p, body, obj, np.zeros((T, 2)), CAM, cfg=cfg)
    for t in range(T):
        qt = q @ res.object.pose[t, :3, :3].T + res.object.pose[t, :3, 3]
        sdf = signed_distance(qt, res.human.vertices[t], body.faces)
        assert sdf.min() > -0.005, (t, sdf.min())
    assert np.abs(res.object.pose[:, :3, 3] - pose[:, :3, 3]).max() < 0.08  # pushed out, not flung


def test_jittered_trajectory_becomes_smoother_without_drift(body):
    T = 24
    rng = np.random.default_rng(0)
    p = _standing(body, T)
    clean_bp = 0.2 * np.sin(np.linspace(0, 2, T))[:, None, None] * np.ones((1, 21, 3)) * 0.3
    clean = replace(p, body_pose=torch.tensor(clean_bp, dtype=torch.float32))
    noisy = replace(clean, body_pose=clean.body_pose + torch.tensor(rng.normal(0, 0.03, clean_bp.shape),
                                                                   dtype=torch.float32))
    with torch.no_grad():
        Jc = body.forward(clean, vertices=False).joints.numpy()
        Jn = body.forward(noisy, vertices=False).joints.numpy()
    kp_idx = np.arange(len(body.joint_names))
    uv = CAM.project(Jc[:, kp_idx])
    obs = Keypoints2D(uv.astype(np.float32), np.ones(uv.shape[:2], np.float32), kp_idx)
    # Object 40 cm to the side of the body, moving 1 cm / frame, with 1 cm jitter.
    true_t = np.stack([0.8 + 0.01 * np.arange(T), np.zeros(T), np.full(T, 3.0)], -1)
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, :3, 3] = true_t + rng.normal(0, 0.01, (T, 3))
    box = trimesh.creation.box((0.1, 0.2, 0.1))
    obj = ObjectTrack(np.asarray(box.vertices), np.asarray(box.faces), pose)
    cfg = JointOptConfig(n_steps=200, w_pen=0.0)  # the object is 40 cm from the body
    res = optimize_joint(noisy, body, obj, np.zeros((T, 2)), CAM, obs2d=obs, cfg=cfg)

    def acc(x):
        return np.linalg.norm(x[2:] - 2 * x[1:-1] + x[:-2], axis=-1).mean()

    t1 = res.object.pose[:, :3, 3]
    assert acc(t1) < 0.35 * acc(pose[:, :3, 3])
    # No drift: closer to the true trajectory than the jittered input, and the mean stays put.
    assert np.linalg.norm(t1 - true_t, axis=-1).mean() < 0.8 * np.linalg.norm(pose[:, :3, 3] - true_t, axis=-1).mean()
    assert np.linalg.norm(t1.mean(0) - pose[:, :3, 3].mean(0)) < 0.005
    J1 = res.human.joints
    assert acc(J1) < 0.5 * acc(Jn)
    err = lambda J: np.linalg.norm(CAM.project(J[:, kp_idx]) - uv, axis=-1).mean()  # noqa: E731
    assert err(J1) < err(Jn)


def test_translation_free_switch_smooths_a_jittered_root(body):
    """optimize_transl: the body's translation moves, and its acceleration term removes the root's
    jitter while the 2D keypoints of the smooth truth hold it in place."""
    T = 24
    rng = np.random.default_rng(3)
    clean = _standing(body, T)
    clean = replace(clean, transl=clean.transl + torch.tensor(
        np.stack([0.01 * np.arange(T), np.zeros(T), np.zeros(T)], -1), dtype=torch.float32))
    noisy = replace(clean, transl=clean.transl + torch.tensor(rng.normal(0, 0.015, (T, 3)), dtype=torch.float32))
    with torch.no_grad():
        Jc = body.forward(clean, vertices=False).joints.numpy()
    kp_idx = np.arange(len(body.joint_names))
    uv = CAM.project(Jc[:, kp_idx])
    obs = Keypoints2D(uv.astype(np.float32), np.ones(uv.shape[:2], np.float32), kp_idx)
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, :3, 3] = [1.2, 0.0, 3.0]  # a box far from the body: no contact, no penetration
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    obj = ObjectTrack(np.asarray(box.vertices), np.asarray(box.faces), pose)

    def run(free: bool):
        cfg = JointOptConfig(n_steps=150, w_pen=0.0, optimize_transl=free)
        return optimize_joint(noisy, body, obj, np.zeros((T, 2)), CAM, obs2d=obs, cfg=cfg).human.joints[:, 0]

    def acc(x):
        return np.linalg.norm(x[2:] - 2 * x[1:-1] + x[:-2], axis=-1).mean()

    fixed, free = run(False), run(True)
    assert np.allclose(fixed, noisy.transl.numpy(), atol=1e-5)  # the default keeps the translation
    assert acc(free) < 0.5 * acc(noisy.transl.numpy())
    err = lambda x: np.linalg.norm(x - clean.transl.numpy(), axis=-1).mean()  # noqa: E731
    assert err(free) < 0.8 * err(noisy.transl.numpy())


def test_tied_frames_share_one_object_pose(body):
    """Frames tied to one (a resting object's run) end with exactly one pose; the others move."""
    T = 12
    rng = np.random.default_rng(4)
    p = _standing(body, T)
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, :3, 3] = np.array([0.8, 0.0, 3.0]) + rng.normal(0, 0.01, (T, 3))
    pose[:6, :3, 3] = pose[0, :3, 3]  # at rest in frames 0-5
    box = trimesh.creation.box((0.1, 0.2, 0.1))
    obj = ObjectTrack(np.asarray(box.vertices), np.asarray(box.faces), pose)
    tied = np.r_[np.zeros(6, int), np.arange(6, T)]
    cfg = JointOptConfig(n_steps=60, w_pen=0.0)
    res = optimize_joint(p, body, obj, np.zeros((T, 2)), CAM, cfg=cfg, tied=tied)
    out = res.object.pose
    assert np.abs(out[1:6] - out[0]).max() == 0.0
    assert np.abs(out[6:, :3, 3] - pose[6:, :3, 3]).max() > 1e-4  # the acceleration term moved the jittered frames
    free = optimize_joint(p, body, obj, np.zeros((T, 2)), CAM, cfg=cfg).object.pose
    assert np.abs(free[1:6, :3, 3] - free[0, :3, 3]).max() > 1e-4  # untied, its neighbours pull the rest apart


def test_tied_frames_under_a_moving_camera_share_one_pose_in_the_world(body):
    """With the camera's motion from each tie frame, a resting run ends still in the world: each
    tied frame's pose is that motion applied to the anchor's."""
    from cari4d.perception.object_pose import rotvec_to_matrix

    T = 12
    p = _standing(body, T)
    M = np.tile(np.eye(4), (T, 1, 1))
    for t in range(6):  # 1 cm sideways and 0.3 deg of pan a frame
        M[t, :3, :3] = rotvec_to_matrix(np.array([0.0, np.radians(0.3 * t), 0.0]))
        M[t, :3, 3] = [-0.01 * t, 0.0, 0.0]
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, :3, 3] = [0.8, 0.0, 3.0]
    pose = M @ pose
    box = trimesh.creation.box((0.1, 0.2, 0.1))
    obj = ObjectTrack(np.asarray(box.vertices), np.asarray(box.faces), pose)
    tied = np.r_[np.zeros(6, int), np.arange(6, T)]
    cfg = JointOptConfig(n_steps=60, w_pen=0.0)
    out = optimize_joint(p, body, obj, np.zeros((T, 2)), CAM, cfg=cfg, tied=tied, tie_motion=M).object.pose
    assert np.abs(out[1:6] - M[1:6] @ out[0]).max() < 1e-5
    assert np.abs(out[1:6, :3, 3] - out[0, :3, 3]).max() > 0.02  # in the camera it moved with the camera


def _silhouette(cam, pose, verts):
    """(H, W) bool silhouette of a convex object: the convex hull of its projected vertices."""
    from scipy.spatial import Delaunay

    uv = cam.project(verts @ pose[:3, :3].T + pose[:3, 3])
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    return (Delaunay(uv).find_simplex(np.stack([u.ravel(), v.ravel()], -1)) >= 0).reshape(cam.size)


def test_mask_term_pulls_object_onto_mask_and_ignores_occluded_part(body):
    CAM = Camera.from_fov(320, 240, 60.0)  # 1 px = 4.3 mm at the object
    T = 2
    p = _standing(body, T)
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    V = np.asarray(box.vertices)
    true = np.eye(4)
    true[:3, 3] = [0.3, 0.0, 1.2]
    mask = _silhouette(CAM, true, V)
    init = np.tile(true, (T, 1, 1))
    init[:, :3, 3] += [0.03, -0.02, 0.0]
    obj = ObjectTrack(V, np.asarray(box.faces), init)
    # The term's geometry at the paper's weight (the figures below were measured with it); the
    # default is 80x lower (docs: mask weight) and converges more slowly against the prior.
    cfg = JointOptConfig(n_steps=120, w_pen=0.0, optimize_object_rotation=False, w_mask=0.002)
    res = optimize_joint(p, body, obj, np.zeros((T, 2)), CAM, object_masks=[mask] * T, cfg=cfg)
    # The mask fixes the image position (init: 6.6 px off; measured after, window seeds 0-3:
    # 0.9-4.0 px with the exact search in every step, 1.2-3.9 px with the tracked nearest samples
    # (the default); the chamfer's minimum sits at a ~2 % smaller projection, see docs); depth
    # along the ray only weakly.
    px = np.linalg.norm(CAM.project(res.object.pose[:, :3, 3]) - CAM.project(true[:3, 3]), axis=-1)
    assert np.linalg.norm(CAM.project(init[0, :3, 3]) - CAM.project(true[:3, 3])) > 6.0
    assert px.max() < 4.5, px
    assert np.abs(res.object.pose[:, 2, 3] - true[2, 3]).max() < 0.04  # measured 2.5-3 cm farther
    # The person hides the right half of the object: only the left half is in the object mask.
    u = np.arange(CAM.width)[None].repeat(CAM.height, 0)
    u_mid = CAM.project(true[:3, 3])[0]
    human = mask & (u > u_mid)
    visible = mask & ~human
    ok = optimize_joint(p, body, replace(obj, pose=np.tile(true, (T, 1, 1))), np.zeros((T, 2)), CAM,
                        object_masks=[visible] * T, human_masks=[human] * T, cfg=cfg)
    blind = optimize_joint(p, body, replace(obj, pose=np.tile(true, (T, 1, 1))), np.zeros((T, 2)), CAM,
                           object_masks=[visible] * T, cfg=cfg)
    shift_ok = np.abs(ok.object.pose[:, 0, 3] - true[0, 3]).max()
    shift_blind = np.abs(blind.object.pose[:, 0, 3] - true[0, 3]).max()
    # measured 1.1 cm (mostly the depth bias above, seen along x) vs 4.9 cm without the person mask
    assert shift_ok < 0.015 and shift_blind > 3 * shift_ok, (shift_ok, shift_blind)


def test_hand_near_the_object_is_kept_out_without_predicted_contact(body):
    T = 3
    p, J, idx, pose, obj = _box_beside_right_hand(body, T, -0.03)
    no_contact = np.zeros((T, 2))
    res = optimize_joint(p, body, obj, no_contact, CAM, cfg=JointOptConfig(n_steps=150, w_pen=0.0))
    assert _box_signed_distance(res.human.joints, idx, res.object.pose, 0.05).min() > -0.003
    far = optimize_joint(p, body, obj, no_contact, CAM, cfg=JointOptConfig(n_steps=150, w_pen=0.0, hand_pen_near=0.0))
    assert _box_signed_distance(far.human.joints, idx, far.object.pose, 0.05).min() < -0.01
