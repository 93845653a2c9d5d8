"""Depth alignment of the fitted body: known offset and scale, fallback, refit."""

from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from cari4d.geometry.render import MeshInstance, render  # noqa: E402
from cari4d.human.alignment import (  # noqa: E402
    HumanAlignmentConfig, align_to_depth, icp_translation,
)
from cari4d.human.fit import make_track  # noqa: E402
from cari4d.core.types import Camera, Frame  # noqa: E402

CAM = Camera.from_fov(160, 120, 60.0)


@pytest.fixture(scope="module")
def body():
    from cari4d.body import load_body_model

    return load_body_model("anny")


@pytest.fixture(scope="module")
def scene(body):
    """Two frames of a posed body at ~3 m, its rendered depth and mask."""
    p = body.zero_params(2)
    p.body_pose[:, body.pose_joint_names.index("upperarm01.L"), 2] = -0.6
    p.body_pose[1, body.pose_joint_names.index("lowerleg01.R"), 0] = 0.5
    p.global_orient[:] = torch.tensor([0.0, 0.4, 0.0])
    p.transl[:] = torch.tensor([[0.05, 0.0, 3.0], [0.1, 0.0, 3.05]])
    track = make_track(p, body)
    frames = []
    for t in range(2):
        r = render(CAM, [MeshInstance(track.vertices[t], track.faces)], maps=("instance", "depth"))
        frames.append(Frame(t, np.zeros((120, 160, 3), np.uint8), depth=r.depth[0], human_mask=r.mask(0)[0]))
    return p, track, frames


def scaled_estimate(track, s0, d0):
    """The track the alignment must map back: true = s0 * estimate + d0."""
    return replace(track, vertices=((track.vertices - d0) / s0).astype(np.float32),
                   joints=(track.joints - d0) / s0)


def test_recovers_known_offset_and_scale(body, scene):
    """Monocular error model of the method: a scale about the camera centre (size / depth
    ambiguity) plus a small lateral offset."""
    p, track, frames = scene
    s0, d0 = 1.12, np.array([0.04, -0.03, 0.0])
    est = scaled_estimate(track, s0, d0)
    params = p.clone()
    params.transl = (p.transl - torch.tensor(d0, dtype=torch.float32)) / s0
    res = align_to_depth(params, body, frames, CAM, HumanAlignmentConfig(refit_iters=0), track=est)
    assert not res.fell_back
    assert res.scale == pytest.approx(s0, rel=0.01)
    np.testing.assert_allclose(res.offset, np.tile(d0, (2, 1)), atol=0.015)
    err = np.linalg.norm(res.track.vertices - track.vertices, axis=-1).mean()
    assert err < 0.015, err
    # Translation error before / after: the alignment removes >80 % of it.
    before = np.linalg.norm(params.transl.numpy() - p.transl.numpy(), axis=-1).mean()
    after = np.linalg.norm(res.params.transl.numpy() - p.transl.numpy(), axis=-1).mean()
    assert after < 0.2 * before, (before, after)


def test_depth_offset_is_removed(body, scene):
    """A body 25 cm too close: the method turns the depth shift into a scale about the camera
    (z_new / z_old) and ends with the body on the depth points."""
    p, track, frames = scene
    d0 = np.array([0.0, 0.0, 0.25])
    est = replace(track, vertices=(track.vertices - d0).astype(np.float32), joints=track.joints - d0)
    params = p.clone()
    params.transl = p.transl - torch.tensor(d0, dtype=torch.float32)
    res = align_to_depth(params, body, frames, CAM, HumanAlignmentConfig(refit_iters=0), track=est)
    z_est = est.vertices[..., 2].mean()
    assert res.scale == pytest.approx((z_est + 0.25) / z_est, rel=0.02)
    before = np.linalg.norm(est.joints[:, 0] - track.joints[:, 0], axis=-1).mean()
    after = np.linalg.norm(res.track.joints[:, 0] - track.joints[:, 0], axis=-1).mean()
    assert before == pytest.approx(0.25, abs=1e-6) and after < 0.03, after


def test_implausible_depth_falls_back(body, scene):
    p, track, frames = scene
    near = [replace(f, depth=f.depth * 0.25) for f in frames]  # ~0.75 m: below the 1 m floor
    res = align_to_depth(p, body, near, CAM, HumanAlignmentConfig(refit_iters=0), track=track)
    assert res.fell_back and "scale 0.2" in res.reason  # first guard: the scale range
    wide = HumanAlignmentConfig(refit_iters=0, scale_range=(0.1, 10.0))
    res = align_to_depth(p, body, near, CAM, wide, track=track)
    assert res.fell_back and "mean depth 0.7" in res.reason  # second guard: the reference's 1 m (docs/method.md §3)
    assert res.scale == 1.0 and np.all(res.offset == 0)
    assert res.track is track


def test_no_depth_falls_back(body, scene):
    p, track, frames = scene
    res = align_to_depth(p, body, [replace(f, depth=None) for f in frames], CAM, track=track)
    assert res.fell_back and "frames" in res.reason


def test_refit_matches_the_scaled_body(body, scene):
    p, track, frames = scene
    # Estimate: the right body pushed 5 % farther along the camera rays.
    params = p.clone()
    params.transl = p.transl * 1.05
    est = make_track(params, body)
    res = align_to_depth(params, body, frames, CAM, HumanAlignmentConfig(refit_iters=40), track=est)
    assert not res.fell_back
    assert res.scale == pytest.approx(1 / 1.05, rel=0.03)
    # The scaled body is 5 % too small (scaling keeps the image); the depth refit moves towards
    # the true body, away from that target: measured 2.3 cm from the target, 1.9 cm from the truth.
    assert res.refit_error < 0.035, res.refit_error
    truth_err = np.linalg.norm(res.track.joints - track.joints, axis=-1).mean()
    assert truth_err < 0.025, truth_err
    root_err = np.linalg.norm(res.track.joints[:, 0] - track.joints[:, 0], axis=-1).max()
    assert root_err < 0.04, root_err


def test_icp_translation_recovers_a_shift():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    body = rng.uniform(-0.3, 0.3, (2000, 3)) * [1, 2, 0.3] + [0, 0, 3]
    shift = np.array([0.02, -0.05, 0.08])
    obs = body[:1500] + shift  # a partial view, shifted
    t = icp_translation(obs, cKDTree(body), (25, 10, 5), (0.3, 0.1, 0.04))
    np.testing.assert_allclose(t, shift, atol=0.005)


def test_depth_refit_fixes_orientation_in_depth(body, scene):
    """A fit turned 25 deg about the vertical (what a monocular fit gets wrong: the image barely
    changes) is turned back by the refit's depth term; without it, it stays wrong."""
    import roma

    p, track, frames = scene
    wrong = p.clone()
    turn = roma.rotvec_to_rotmat(torch.tensor([0.0, np.radians(25.0), 0.0], dtype=torch.float32))
    wrong.global_orient = roma.rotmat_to_rotvec(turn @ roma.rotvec_to_rotmat(p.global_orient)).float()
    est = make_track(wrong, body)

    def angle_deg(params):
        R = roma.rotvec_to_rotmat(params.global_orient.double())
        return np.degrees(roma.rotmat_geodesic_distance(R, roma.rotvec_to_rotmat(p.global_orient.double())).numpy())

    assert angle_deg(wrong) == pytest.approx([25.0, 25.0], abs=1e-3)
    res = align_to_depth(wrong, body, frames, CAM, HumanAlignmentConfig(refit_iters=40), track=est)
    off = align_to_depth(wrong, body, frames, CAM, HumanAlignmentConfig(refit_iters=30, refit_w_depth=0), track=est)
    err = lambda r: np.linalg.norm(r.track.vertices - track.vertices, axis=-1).mean()  # noqa: E731
    assert angle_deg(res.params).max() < 10.0, angle_deg(res.params)  # measured 7.3-7.9 deg (from 25)
    assert angle_deg(off.params).min() > 20.0, angle_deg(off.params)
    assert err(res) < 0.6 * err(off), (err(res), err(off))  # measured 6.0 vs 12.0 cm


def test_projective_depth_term_measures_the_depth_error(body, scene):
    """On its own rendered depth the body's visible vertices have ~0 residual; pushed 10 cm
    back, each residual is 10 cm: GM = 0.1^2 / (0.1^2 + sigma^2)."""
    from cari4d.human.depth_points import visible
    from cari4d.human.refit import _projective_loss, projective_maps, surface_vertex_subset

    p, track, frames = scene
    cfg = HumanAlignmentConfig(refit_map_downscale=1)
    vidx = surface_vertex_subset(body, 500)
    vis = np.stack([visible(track.vertices[t][vidx].astype(np.float64), track.vertices[t], track.faces, CAM, 0.02)
                    for t in range(2)])
    maps = {k: torch.as_tensor(v) for k, v in projective_maps(frames, CAM, cfg, 2).items() if k != "camera"}
    maps["camera"] = CAM
    V = torch.as_tensor(track.vertices[:, vidx], dtype=torch.float64)
    maps["depth"] = maps["depth"].double()
    at_truth = float(_projective_loss(V, maps, torch.as_tensor(vis), cfg))
    back = float(_projective_loss(V + torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64), maps,
                                  torch.as_tensor(vis), cfg))
    assert vis.sum() > 200
    assert at_truth < 0.01, at_truth
    assert back == pytest.approx(0.01 / (0.01 + cfg.refit_proj_sigma ** 2), abs=0.03), back


def test_pelvis_turn_keeps_the_chest(body):
    """The pelvis-only turn moves the hips and legs and leaves the shoulders and head in place."""
    from cari4d.human.refit import _PelvisTurn

    p = body.zero_params(1)
    p.transl[:] = torch.tensor([0.0, 0.0, 3.0])
    p.global_orient[:] = torch.tensor([0.1, 0.3, 0.0])
    p.body_pose[:, 0] = torch.tensor([0.2, 0.1, 0.0])
    turn = _PelvisTurn(p, body)
    mp = body.mediapipe_pose_indices()
    with torch.no_grad():
        turn.delta[:] = torch.tensor([0.0, 0.5, 0.0])
        a, b = body.forward(p, vertices=False).joints[0], body.forward(turn.apply(p), vertices=False).joints[0]
    chest, hips = mp[[0, 11, 12]], mp[[23, 24]]
    np.testing.assert_allclose(b[chest].numpy(), a[chest].numpy(), atol=1e-4)
    assert (b[hips] - a[hips]).norm(dim=-1).min() > 0.03  # the hips turn by 0.5 rad about the root


def test_voxel_down_is_the_centroid_per_voxel():
    from cari4d.human.depth_points import voxel_down

    pts = np.array([[0.001, 0.002, 3.001], [0.009, 0.008, 3.009],  # one voxel
                    [-0.005, 0.0, 3.0], [0.5, -0.2, 2.0]])
    out = voxel_down(pts, 0.01)
    # Lexicographic voxel order: x = -0.005 first, then the two-point voxel, then x = 0.5.
    np.testing.assert_allclose(out, [[-0.005, 0.0, 3.0], [0.005, 0.005, 3.005], [0.5, -0.2, 2.0]], atol=1e-12)


def test_points_and_normals_of_a_tilted_plane():
    """A plane z = 3 + 0.5 x seen by the camera: normals from the crop's finite differences
    equal the plane's normal, (0.5, 0, -1) / |.| towards the camera, on every pixel kept."""
    from cari4d.human.depth_points import depth_points, points_and_normals

    rays = CAM.pixel_rays()
    z = 3.0 / (1.0 - 0.5 * rays[..., 0])  # ray r * z hits z = 3 + 0.5 x
    mask = np.zeros((120, 160), bool)
    mask[30:90, 50:120] = True
    frame = Frame(0, np.zeros((120, 160, 3), np.uint8), depth=np.where(mask, z, 0.0), human_mask=mask)
    p, n = points_and_normals(frame, CAM, 1, 2)
    assert len(p) == (60 - 4) * (70 - 4)  # eroded by the 2 px step
    np.testing.assert_allclose(p[:, 2], 3.0 + 0.5 * p[:, 0], atol=1e-9)
    np.testing.assert_allclose(n, np.tile(np.array([0.5, 0.0, -1.0]) / np.sqrt(1.25), (len(n), 1)), atol=1e-6)
    q = depth_points(frame, CAM, 1)
    assert len(q) == 58 * 68
    np.testing.assert_allclose(q[:, 2], 3.0 + 0.5 * q[:, 0], atol=1e-9)


def test_nearest_vertices_match_brute_force():
    from cari4d.human.refit import _nearest_vertices

    rng = np.random.default_rng(0)
    V = rng.normal(size=(3, 50, 3))
    q = rng.normal(size=(3, 40, 3))
    w = np.ones((3, 40))
    w[1, 10:] = 0.0  # padding
    nn = _nearest_vertices(q, w, V)
    brute = np.linalg.norm(q[:, :, None] - V[:, None], axis=-1).argmin(-1)
    assert (nn[w > 0] == brute[w > 0]).all() and (nn[w == 0] == 0).all()
