"""Metrics on constructed cases with hand-computed answers."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cari4d.eval import metrics as M
from cari4d.eval.surface import draw_samples, sample_posed_surfaces
from cari4d.core.types import HOITrack, HumanTrack, ObjectTrack

JOINTS = ["pelvis", "left_wrist", "right_wrist", "head", "left_knee"]


def box_mesh(half=(0.2, 0.4, 0.1)):
    """Closed box centred at 0 (12 triangles, outward normals)."""
    import trimesh

    m = trimesh.creation.box(extents=2 * np.asarray(half))
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def plane_mesh(size=1.0):
    """Square in the z = 0 plane of the object frame, normal +z."""
    h = size / 2
    v = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float64)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def make_track(T=6, human=None, obj=None, pose=None, joint_names=JOINTS, frames=None, contacts=None,
               symmetry="none"):
    hv, hf = human if human is not None else box_mesh()
    ov, of = obj if obj is not None else plane_mesh(0.3)
    hv = np.broadcast_to(hv, (T, *hv.shape)).copy() if hv.ndim == 2 else hv
    J = len(joint_names)
    joints = hv[:, :J].copy()  # corners of the box: not collinear
    if pose is None:
        pose = np.tile(np.eye(4), (T, 1, 1))
        pose[:, :3, 3] = [0.5, 0.0, 0.2]
    return HOITrack(
        frames=np.arange(T) if frames is None else np.asarray(frames),
        object=ObjectTrack(ov, of, pose, symmetry=symmetry),
        human=HumanTrack(hv.astype(np.float32), hf, joints, list(joint_names), body_model="test"),
        contacts=np.zeros((T, 2)) if contacts is None else contacts,
    )


def moved(track: HOITrack, s, R, t) -> HOITrack:
    sim = M.Similarity(s, R, np.asarray(t, np.float64))
    return M.transform_track(track, sim)


NO_PEN = M.EvalConfig(penetration=False, n_samples=3000)
CHAMFERS = ("cd_h", "cd_o", "cd_c")


def brute_nearest(a, b):
    """(N,) distance of each point of a to its nearest point of b, from the full distance matrix."""
    return np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min(1)


def reference_chamfer_cm(a, b):
    """The reference's chamfer: mean unsquared nearest distance each way, summed (cm)."""
    return 100 * (brute_nearest(a, b).mean() + brute_nearest(b, a).mean())


def test_identical_tracks_score_the_sampling_floor_and_zero_elsewhere():
    gt = make_track()
    r = M.evaluate(gt, gt, NO_PEN)
    for k in ("mpjpe", "mpjpe_abs", "acc_h", "acc_o", "rot_err", "rot_err_rel", "trans_err"):
        assert r.means[k] == pytest.approx(0.0, abs=1e-6), k
    # Independent draws on the same surface: a floor above 0, shrinking with more samples.
    for k in CHAMFERS:
        assert r.means[k] > 0.2, k
    dense = M.evaluate(gt, gt, M.EvalConfig(penetration=False, n_samples=12000))
    for k in CHAMFERS:
        assert dense.means[k] < 0.7 * r.means[k], k
    assert r.info["aligned_on"] == "vertices"
    assert r.means["contact_acc_geom"] == 1.0


def test_chamfers_equal_the_reference_definitions_on_the_same_samples():
    # Prediction off by a rotation, a translation and a scale change of the object, and a body that
    # moves; CD-c is the chamfer of the unions of n human and n object samples of each track.
    gt = make_track(T=4)
    pose = gt.object.pose.copy()
    pose[:, :3, :3] = Rotation.from_euler("xyz", [30, 10, -20], degrees=True).as_matrix()
    pose[:, :3, 3] += [0.05, -0.1, 0.3]
    hv = gt.human.vertices + np.array([0.02, 0.0, -0.03], np.float32) * np.arange(4)[:, None, None]
    pred = make_track(T=4, human=(hv.astype(np.float64), gt.human.faces), pose=pose)
    cfg = M.EvalConfig(penetration=False, n_samples=400, alignment="none")
    r = M.evaluate(pred, gt, cfg)
    ps, gs = draw_samples(pred, gt, 400, cfg.seed, np.arange(4))
    for t in range(4):
        ref_h = reference_chamfer_cm(ps.human[t], gs.human[t])
        ref_o = reference_chamfer_cm(ps.object[t], gs.object[t])
        ref_c = reference_chamfer_cm(np.concatenate([ps.human[t], ps.object[t]]),
                                     np.concatenate([gs.human[t], gs.object[t]]))
        assert r.per_frame["cd_h"][t] == pytest.approx(ref_h, abs=1e-6)
        assert r.per_frame["cd_o"][t] == pytest.approx(ref_o, abs=1e-6)
        assert r.per_frame["cd_c"][t] == pytest.approx(ref_c, abs=1e-6)


def test_prediction_and_ground_truth_are_sampled_independently():
    gt = make_track(T=3)
    ps, gs = draw_samples(gt, gt, 500, 0, np.arange(3))
    assert not np.allclose(ps.human, gs.human)
    assert not np.allclose(ps.object_local, gs.object_local)
    # The body is drawn afresh on every frame (the reference samples each posed mesh).
    assert not np.allclose(ps.human[0], ps.human[1])


def test_body_samples_are_area_weighted_and_on_the_surface():
    # Two triangles of areas 1 and 3 in the z = 0 plane: a quarter of the samples on the first.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [3, 0, 0], [4, 0, 0], [3, 6, 0]], np.float64)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    pts = sample_posed_surfaces(np.stack([v, v + [0, 0, 1]]), f, 20000, np.random.default_rng(1))
    assert pts[0, :, 2] == pytest.approx(0.0) and pts[1, :, 2] == pytest.approx(1.0)
    first = pts[0, :, 0] <= 1.0
    assert first.mean() == pytest.approx(0.25, abs=0.01)
    a = pts[0, first]  # inside the first triangle x / 1 + y / 2 <= 1
    assert (a[:, 0] >= -1e-12).all() and (a[:, 1] >= -1e-12).all() and (a[:, 0] + a[:, 1] / 2 <= 1 + 1e-12).all()


def test_object_offset_along_plane_normal():
    gt = make_track()
    pose = gt.object.pose.copy()
    pose[:, 2, 3] += 0.02
    pred = make_track(pose=pose)
    r = M.evaluate(pred, gt, NO_PEN)
    floor = M.evaluate(gt, gt, NO_PEN)
    assert r.means["trans_err"] == pytest.approx(2.0, abs=1e-6)
    # Each way at least the 2 cm offset, at most the offset plus the in-plane floor.
    assert 4.0 < r.means["cd_o"] < 4.0 + floor.means["cd_o"]
    assert r.means["cd_h"] == pytest.approx(floor.means["cd_h"], abs=1e-9)
    assert floor.means["cd_c"] < r.means["cd_c"] < r.means["cd_o"]


def test_global_similarity_of_prediction_is_undone_by_first_frame_alignment():
    gt = make_track()
    R = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    pred = moved(gt, 1.3, R, [0.4, -0.2, 1.1])
    raw = M.evaluate(pred, gt, M.EvalConfig(alignment="none", penetration=False, n_samples=3000))
    assert raw.means["cd_c"] > 10.0
    r = M.evaluate(pred, gt, NO_PEN)
    floor = M.evaluate(gt, gt, NO_PEN)
    for k in ("mpjpe", "rot_err", "trans_err"):
        assert r.means[k] == pytest.approx(0.0, abs=1e-5), k
    for k in CHAMFERS:
        assert r.means[k] == pytest.approx(floor.means[k], abs=1e-6), k
    assert r.info["scale"] == pytest.approx(1 / 1.3)
    assert r.info["procrustes"] == "reference"
    # The camera-frame view of the same call is the unaligned evaluation.
    for k in CHAMFERS + ("trans_err",):
        assert r.camera_means[k] == pytest.approx(raw.means[k], abs=1e-9), k


def test_reference_fit_is_trimesh_procrustes_and_differs_from_umeyama_on_noisy_points():
    import trimesh

    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 3))
    b = 0.7 * a @ Rotation.from_euler("z", 40, degrees=True).as_matrix().T + [1, 2, 3] + rng.normal(0, 0.2, (50, 3))
    sim = M.fit_similarity(a, b, method="reference")
    mat = trimesh.registration.procrustes(a, b, return_cost=False)
    assert sim.s * sim.R == pytest.approx(mat[:3, :3], abs=1e-12)
    assert sim.t == pytest.approx(mat[:3, 3], abs=1e-12)
    # trimesh's scale is the ratio of RMS radii; Umeyama's shrinks with the noise.
    rms = lambda x: np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean())  # noqa: E731
    assert sim.s == pytest.approx(rms(b) / rms(a), abs=1e-12)
    assert M.fit_similarity(a, b, method="umeyama").s < sim.s - 0.01


def test_root_relative_mpjpe_ignores_a_shift_that_the_absolute_one_sees():
    gt = make_track(T=3)
    pred = make_track(T=3)
    pred.human.joints[1:] += [0.1, 0.0, 0.0]  # frames 1-2 shifted after the frame-0 alignment
    r = M.evaluate(pred, gt, NO_PEN)
    assert r.per_frame["mpjpe"] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert r.per_frame["mpjpe_abs"] == pytest.approx([0.0, 10.0, 10.0], abs=1e-9)
    one = pred.human.joints.copy()
    one[:, 1] += [0.0, 0.05, 0.0]  # one of the 5 joints off by 5 cm relative to the root
    pred.human.joints = one
    r = M.evaluate(pred, gt, M.EvalConfig(penetration=False, n_samples=300, alignment="none"))
    assert r.per_frame["mpjpe"] == pytest.approx([1.0, 1.0, 1.0], abs=1e-9)


def test_relative_rotation_error_is_independent_of_the_object_frame():
    # The prediction's mesh has its own frame (another topology): only its motion since frame 0
    # can be compared. Its frame differs from the truth's by a fixed rotation C.
    import trimesh

    T = 4
    turn = Rotation.from_euler("y", 10 * np.arange(T)[:, None], degrees=True).as_matrix()
    gt_pose = np.tile(np.eye(4), (T, 1, 1))
    gt_pose[:, :3, :3] = turn
    gt_pose[:, :3, 3] = [0.5, 0, 0.2]
    C = Rotation.from_euler("xyz", [50, 20, 5], degrees=True).as_matrix()
    pred_pose = gt_pose.copy()
    pred_pose[:, :3, :3] = turn @ C
    pred_pose[2:, :3, :3] = Rotation.from_euler("x", 15, degrees=True).as_matrix() @ pred_pose[2:, :3, :3]
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    gt = make_track(T=T, pose=gt_pose)
    pred = make_track(T=T, pose=pred_pose, obj=(np.asarray(sphere.vertices), np.asarray(sphere.faces)))
    r = M.evaluate(pred, gt, NO_PEN)
    assert "rot_err" not in r.means and r.info["object_frame"] == "own"
    assert r.per_frame["rot_err_rel"] == pytest.approx([0, 0, 15, 15], abs=1e-6)


def test_relative_rotation_error_respects_a_discrete_symmetry():
    Rg = np.stack([np.eye(3), Rotation.from_euler("x", 30, degrees=True).as_matrix()])
    half = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    Rp = np.stack([np.eye(3), Rg[1] @ half])  # turned and flipped about the object's z axis
    assert M.relative_rotation_error_deg(Rp, Rg, "none")[1] == pytest.approx(180.0, abs=1e-6)
    assert M.relative_rotation_error_deg(Rp, Rg, "discrete:2:z")[1] == pytest.approx(0.0, abs=1e-6)
    assert M.relative_rotation_error_deg(Rp, Rg, "continuous:z")[1] == pytest.approx(0.0, abs=1e-5)


def test_geometric_contact_accuracy_counts_hand_joint_agreement():
    # gt: the left wrist joint (box corner 1) sits 1 cm from the object in frames 0-1, far later.
    names = ["pelvis", "left_wrist", "right_wrist", "head", "left_knee"]
    gt = make_track(T=4, joint_names=names)
    corner = gt.human.joints[0, 1].astype(np.float64)
    pose = np.tile(np.eye(4), (4, 1, 1))
    pose[:, :3, 3] = corner + [0, 0, 0.01]  # the small plane just above the corner
    pose[2:, :3, 3] = corner + [0, 0, 0.5]
    gt = make_track(T=4, joint_names=names, pose=pose, obj=plane_mesh(0.1))
    far = pose.copy()
    far[:, :3, 3] = corner + [0, 0, 0.5]  # the prediction never touches
    pred = make_track(T=4, joint_names=names, pose=far, obj=plane_mesh(0.1))
    r = M.evaluate(pred, gt, M.EvalConfig(penetration=False, n_samples=4000, alignment="none"))
    # Right hand agrees everywhere, left hand disagrees in frames 0-1.
    assert r.per_frame["contact_acc_geom"] == pytest.approx([0.5, 0.5, 1.0, 1.0])

def test_alignment_on_shared_joints_when_topologies_differ():
    # gt is "SMPL-named", the prediction "anny-named" with another mesh topology.
    import trimesh

    gt = make_track()
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.3)
    names = ["root", "wrist.L", "wrist.R", "head", "lowerleg01.L"]
    pred = make_track(human=(np.asarray(sphere.vertices), np.asarray(sphere.faces)), joint_names=names)
    pred.human.joints[:] = gt.human.joints  # same joint positions, different body surface
    R = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    pred = moved(pred, 0.8, R, [1.0, 0.0, 0.0])
    r = M.evaluate(pred, gt, NO_PEN)
    assert r.info["aligned_on"] == "joints (5)"
    assert r.info["shared_joints"] == 5
    assert r.means["trans_err"] == pytest.approx(0.0, abs=1e-5)
    assert r.means["cd_o"] == pytest.approx(M.evaluate(gt, gt, NO_PEN).means["cd_o"], abs=1e-5)
    assert r.means["mpjpe"] == pytest.approx(0.0, abs=1e-5)


def _other_topology_track(names):
    import trimesh

    v, f = box_mesh()
    v2, f2 = trimesh.remesh.subdivide(v, f)  # same surface, other topology
    return make_track(human=(np.asarray(v2), np.asarray(f2)), joint_names=names)


def test_too_few_shared_joints_is_a_clear_error_without_surface_fallback():
    gt = make_track()
    pred = _other_topology_track(["a", "b", "head", "c", "d"])
    with pytest.raises(ValueError, match="share 1 joints"):
        M.evaluate(pred, gt, M.EvalConfig(penetration=False, n_samples=500, surface_fallback=False))


def test_surface_icp_fallback_aligns_bodies_without_shared_joints():
    gt = make_track()
    pred = _other_topology_track(["a", "b", "c", "d", "e"])
    R = Rotation.from_euler("xyz", [6, -4, 8], degrees=True).as_matrix()
    pred = moved(pred, 1.1, R, [0.05, -0.03, 0.1])
    r = M.evaluate(pred, gt, NO_PEN)
    assert r.info["aligned_on"].startswith("surface ICP")
    assert r.info["scale"] == pytest.approx(1 / 1.1, abs=0.01)
    floor = M.evaluate(gt, gt, NO_PEN)
    assert r.means["cd_o"] < floor.means["cd_o"] + 0.1  # cm; the object rides on the recovered transform
    assert np.isnan(r.means.get("mpjpe", np.nan))


def test_window_alignment_undoes_a_different_transform_per_window():
    # Scale 1.2 in both windows (one object mesh), a different rotation + translation in each.
    gt = make_track(T=8)
    a = moved(gt.subset(np.arange(4)), 1.2, Rotation.from_euler("y", 30, degrees=True).as_matrix(), [0.1, 0, 0])
    b = moved(gt.subset(np.arange(4, 8)), 1.2, Rotation.from_euler("x", -25, degrees=True).as_matrix(), [0, 0.3, 0])
    pred = make_track(T=8, obj=(a.object.vertices, gt.object.faces),
                      pose=np.concatenate([a.object.pose, b.object.pose]))
    pred.human.vertices[:] = np.concatenate([a.human.vertices, b.human.vertices])
    pred.human.joints[:] = np.concatenate([a.human.joints, b.human.joints])
    win = M.evaluate(pred, gt, M.EvalConfig(alignment="window", window=4, penetration=False, n_samples=3000))
    assert win.info["aligned_on"] == "vertices + object vertices"
    floor = M.evaluate(gt, gt, NO_PEN)
    for k in ("cd_h", "cd_o", "cd_c"):
        assert win.per_frame[k] == pytest.approx(floor.per_frame[k], abs=1e-5), k
    first = M.evaluate(pred, gt, NO_PEN)
    assert first.per_frame["cd_h"][:4] == pytest.approx(floor.per_frame["cd_h"][:4], abs=1e-5)
    assert np.nanmin(first.per_frame["cd_h"][4:]) > 5.0


def test_constant_acceleration_gives_known_acc_error():
    T, a = 7, np.array([0.0, 0.03, 0.04])  # |a| = 5 cm / frame^2
    gt = make_track(T=T)
    t = np.arange(T, dtype=np.float64)
    shift = 0.5 * t[:, None] ** 2 * a
    pose = gt.object.pose.copy()
    pose[:, :3, 3] += shift
    hv = gt.human.vertices + shift[:, None].astype(np.float32)
    pred = make_track(T=T, human=(hv.astype(np.float64), gt.human.faces), pose=pose)
    r = M.evaluate(pred, gt, NO_PEN)  # frame 0 is unshifted, so the alignment is the identity
    # The end frames repeat their neighbours' values (the reference's padding).
    assert r.per_frame["acc_o"] == pytest.approx(np.full(T, 5.0), abs=1e-6)
    assert r.means["acc_h"] == pytest.approx(5.0, abs=1e-4)
    assert r.means["acc_o"] == pytest.approx(5.0, abs=1e-6)


def test_acceleration_only_over_consecutive_frames():
    x = np.zeros((6, 3))
    g = np.zeros((6, 3))
    x[:, 0] = [0, 1, 4, 9, 16, 25]  # a = 2 m per frame^2 where consecutive
    err = M.acceleration_error(x, g, np.array([0, 1, 2, 4, 5, 6]))
    assert np.isnan(err[[2, 3]]).all()  # around the gap between frames 2 and 4
    assert err[[0, 1, 4, 5]] == pytest.approx([200.0] * 4)  # the ends repeat their neighbours


def test_frames_are_matched_by_index():
    gt = make_track(T=3, frames=[0, 30, 60])
    pred = make_track(T=61)
    pose = pred.object.pose.copy()
    pose[30, 2, 3] += 0.05
    pred.object.pose = pose
    r = M.evaluate(pred, gt, NO_PEN)
    assert list(r.frames) == [0, 30, 60]
    assert r.per_frame["trans_err"] == pytest.approx([0.0, 5.0, 0.0], abs=1e-6)
    floor = M.evaluate(gt, gt, NO_PEN).per_frame["cd_o"]
    assert r.per_frame["cd_o"][[0, 2]] == pytest.approx(floor[[0, 2]], abs=1e-9)
    assert r.per_frame["cd_o"][1] > 10.0
    assert np.isnan(r.means["acc_o"])


def test_contact_scores_on_hand_made_labels():
    pred = np.array([[1, 0], [1, 0], [0, 0], [0, 0], [1, 0], [0, 0.9]], float)
    gt = np.array([[1, 0], [0, 0], [0, 0], [1, 0], [1, 0], [0, 1]], float)
    c = M.contact_metrics(pred, gt)
    # left: tp 2, fp 1, fn 1, tn 2
    assert c["contact_acc_left"] == pytest.approx(4 / 6)
    assert c["contact_precision_left"] == pytest.approx(2 / 3)
    assert c["contact_recall_left"] == pytest.approx(2 / 3)
    assert c["contact_f1_left"] == pytest.approx(2 / 3)
    # right: tp 1, all else negative
    assert c["contact_f1_right"] == pytest.approx(1.0)
    # both hands pooled: tp 3, fp 1, fn 1, tn 7
    assert c["contact_acc_both"] == pytest.approx(10 / 12)
    assert c["contact_f1_both"] == pytest.approx(0.75)
    none = M.binary_scores(np.zeros(4, bool), np.ones(4, bool))
    assert (none["precision"], none["recall"], none["f1"]) == (0.0, 0.0, 0.0)


def test_rotation_error_respects_symmetry():
    Rg = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()[None]
    spin = Rotation.from_euler("z", 70, degrees=True).as_matrix()
    tilt = Rotation.from_euler("x", 20, degrees=True).as_matrix()
    Rp = Rg @ spin  # spin about the object's own z axis
    assert M.rotation_error_deg(Rp, Rg, "none")[0] == pytest.approx(70.0, abs=1e-6)
    assert M.rotation_error_deg(Rp, Rg, "continuous:z")[0] == pytest.approx(0.0, abs=1e-5)
    assert M.rotation_error_deg(Rg @ tilt @ spin, Rg, "continuous:z")[0] == pytest.approx(20.0, abs=1e-5)
    Rp4 = Rg @ Rotation.from_euler("z", 100, degrees=True).as_matrix()
    assert M.rotation_error_deg(Rp4, Rg, "discrete:4:z")[0] == pytest.approx(10.0, abs=1e-5)
    assert M.rotation_error_deg(Rp4, Rg, "discrete:2:x")[0] == pytest.approx(100.0, abs=1e-5)
    with pytest.raises(ValueError, match="symmetry"):
        M.rotation_error_deg(Rp, Rg, "cyl:z")


def test_evaluate_uses_declared_symmetry_for_rotation_error():
    gt = make_track(symmetry="continuous:z")
    pose = gt.object.pose.copy()
    pose[:, :3, :3] = Rotation.from_euler("z", 45, degrees=True).as_matrix()
    pred = make_track(pose=pose)
    r = M.evaluate(pred, gt, NO_PEN)
    assert r.means["rot_err"] == pytest.approx(0.0, abs=1e-5)
    gt_none = make_track()
    assert M.evaluate(pred, gt_none, NO_PEN).means["rot_err"] == pytest.approx(45.0, abs=1e-5)


def test_shared_joints_by_alias_and_explicit_map():
    ip, ig = M.shared_joints(["wrist.L", "root", "spine03"], ["pelvis", "left_wrist", "neck"])
    assert list(zip(ip, ig)) == [(0, 1), (1, 0)]
    ip, ig = M.shared_joints(["a", "b"], ["x", "y"], joint_map={"a": "y", "b": "x"})
    assert list(zip(ip, ig)) == [(0, 1), (1, 0)]


def test_per_frame_json_and_chamfer_stride():
    gt = make_track(T=5)
    r = M.evaluate(gt, gt, M.EvalConfig(penetration=False, n_samples=500, chamfer_stride=2))
    assert np.isfinite(r.per_frame["cd_h"][[0, 2, 4]]).all()
    assert np.isnan(r.per_frame["cd_h"][[1, 3]]).all()
    d = r.to_dict(per_frame=True)
    assert d["units"]["acc_h"] == "cm/frame^2"
    assert d["per_frame"]["cd_h"][1] is None
    assert d["num_frames"] == 5


def test_penetration_depth_of_object_inside_the_body():
    pytest.importorskip("cari4d.geometry.mesh_query")
    # Body: box with half extents (0.2, 0.4, 0.1) at the origin. Object: small square at z = 0.06,
    # inside the box, 4 cm below its top face (the nearest face: the sides are >= 0.15 m away).
    pose = np.tile(np.eye(4), (3, 1, 1))
    pose[:, :3, 3] = [0.0, 0.0, 0.06]
    pose[2, :3, 3] = [0.0, 0.0, 0.5]  # outside in the last frame
    gt = make_track(T=3, obj=plane_mesh(0.05), pose=pose)
    r = M.evaluate(gt, gt, M.EvalConfig(n_samples=2000, penetration_samples=500))
    assert r.per_frame["pen_max"][:2] == pytest.approx([4.0, 4.0], abs=0.05)
    assert r.per_frame["pen_mean"][:2] == pytest.approx([4.0, 4.0], abs=0.05)
    assert r.per_frame["pen_max"][2] == 0.0
    assert r.per_frame["pen_inside"] == pytest.approx([100.0, 100.0, 0.0])


def test_mpjpe_and_acc_h_use_the_shared_body_joints_only():
    # A finger joint that is badly off does not enter MPJPE when >= 3 body joints are shared.
    names = ["pelvis", "left_wrist", "right_wrist", "head", "finger2-1.L"]
    gt = make_track(T=3, joint_names=names)
    pred = make_track(T=3, joint_names=names)
    pred.human.joints[:, 4] += [0.0, 0.3, 0.0]
    r = M.evaluate(pred, gt, M.EvalConfig(penetration=False, n_samples=300, alignment="none"))
    assert r.info["shared_joints"] == 5 and r.info["evaluated_joints"] == 4
    assert r.means["mpjpe"] == pytest.approx(0.0, abs=1e-9)
    assert r.means["mpjpe_abs"] == pytest.approx(0.0, abs=1e-9)
