"""Whole-sequence body fitting: recovery of a known synthetic pose, missing frames, joint limits."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from cari4d.core.errors import InputError  # noqa: E402
from cari4d.perception.human_pose import fill_gaps, observations_from_joints  # noqa: E402
from cari4d.human.fit import HumanFitConfig, fit_body_to_observations  # noqa: E402
from cari4d.human.fit_init import translation_init  # noqa: E402
from cari4d.human.priors import hinge_axes, hinge_limit_loss  # noqa: E402
from cari4d.core.types import Camera  # noqa: E402


@pytest.fixture(scope="module")
def body():
    from cari4d.body import load_body_model

    return load_body_model("anny")


def known_motion(body, T, fps=30.0):
    """A plausible, smooth motion: bent knees and elbows, raised arms, a turn, a walk sideways."""
    t = torch.arange(T, dtype=torch.float32)[:, None] / fps
    p = body.zero_params(T)
    bp = torch.zeros(T, len(body.pose_joint_names), 3)
    wave = 1.0 + 0.3 * torch.sin(2 * np.pi * t)
    for name, v in {"lowerleg01.L": [0.6, 0, 0], "lowerleg01.R": [0.3, 0, 0],
                    "upperleg01.L": [-0.5, 0, 0.1], "upperleg01.R": [-0.2, 0, -0.1],
                    "upperarm01.L": [0.3, 0.2, -0.6], "upperarm01.R": [-0.4, 0.2, 0.5],
                    "lowerarm01.L": [-0.5, 0.5, 0.0], "lowerarm01.R": [-0.3, -0.3, 0.0],
                    "spine03": [0.2, 0.1, 0.0], "head": [0.1, 0.3, 0.0]}.items():
        bp[:, body.pose_joint_names.index(name)] = torch.tensor(v) * wave
    p.body_pose = bp
    p.shape = torch.tensor([[0.5, 0.67, 0.5, 0.5, 0.5, 0.5]])  # the fit's adult start (size is not observable here)
    p.global_orient = torch.tensor([[0.1, 0.5, 0.05]]).repeat(T, 1)
    p.transl = torch.tensor([[0.1, 0.0, 3.0]]) + torch.cat([0.2 * torch.sin(np.pi * t), 0 * t, 0.1 * t], 1)
    with torch.no_grad():
        joints = body.forward(p, vertices=False).joints.numpy()
    return p, joints


CAM = Camera.from_fov(160, 120, 60.0)
FAST = dict(init_iters=200, steps=5)  # the test's budget (2 shared CPU cores, ~5 s); defaults 150 + 100


def test_fit_recovers_known_pose(body):
    gt, joints = known_motion(body, 2)
    obs = observations_from_joints(joints, CAM, body.mediapipe_pose_indices())
    params, track = fit_body_to_observations(obs, CAM, body, HumanFitConfig(**FAST))
    mpjpe = np.linalg.norm(track.joints - joints, axis=-1).mean()
    rel = np.linalg.norm((track.joints - track.joints[:, :1]) - (joints - joints[:, :1]), axis=-1).mean()
    assert mpjpe < 0.02, mpjpe  # all 131 anny joints (fingers included), absolute, metres
    assert rel < 0.02, rel
    assert np.abs(params.transl.numpy() - gt.transl.numpy()).max() < 0.03
    assert track.vertices.shape == (2, body.num_vertices, 3) and track.detected.all()


def test_missing_frames_are_filled_and_reported(body):
    _, joints = known_motion(body, 5)
    obs = observations_from_joints(joints, CAM, body.mediapipe_pose_indices())
    obs.detected[[2, 3]] = False
    obs.pose2d[[2, 3]] = 0.0
    obs.pose3d[[2, 3]] = 0.0
    obs.pose_conf[[2, 3]] = 0.0
    obs = fill_gaps(obs, max_gap=5)
    cfg = HumanFitConfig(init_iters=60, steps=0, fit_shape=False)
    params, track = fit_body_to_observations(obs, CAM, body, cfg)
    assert list(track.detected) == [True, True, False, False, True]
    assert obs.interpolated[[2, 3]].all() and not obs.long_gaps
    assert np.isfinite(track.vertices).all()
    # Interpolated landmarks of a smooth motion keep the missing frames within a few cm.
    err = np.linalg.norm(track.joints - joints, axis=-1).mean(-1)
    assert err[[2, 3]].max() < 1.5 * err[[0, 1, 4]].max() + 0.01, err


def test_no_person_at_all_is_an_input_error(body):
    from cari4d.perception.human_pose import HumanObservations

    with pytest.raises(InputError, match="No person"):
        fit_body_to_observations(HumanObservations.empty(3), CAM, body, HumanFitConfig(**FAST))


def test_hinge_limits_penalise_only_the_wrong_bend(body):
    zero = body.forward(body.zero_params(1), vertices=False).joints[0].numpy()
    hinges = hinge_axes(body, zero)
    names = {body.pose_joint_names[h[0]] for h in hinges}
    assert names == {"lowerleg01.L", "lowerleg01.R", "lowerarm01.L", "lowerarm01.R"}
    info = [(b, torch.tensor(a, dtype=torch.float32), torch.tensor(d, dtype=torch.float32), m)
            for b, a, d, m in hinges]
    for b, a, _d, m in info:
        pose = torch.zeros(1, len(body.pose_joint_names), 3)
        pose[0, b] = 0.8 * a  # flexion: allowed
        ok = float(hinge_limit_loss(pose, [(b, a, _d, m)], 0.05, 1.0, 0.05))
        pose[0, b] = (m - 0.5) * a  # 0.5 rad past straight: penalised by (0.5 - margin)^2
        bad = float(hinge_limit_loss(pose, [(b, a, _d, m)], 0.05, 1.0, 0.05))
        assert ok == pytest.approx(0.0, abs=1e-9)
        assert bad == pytest.approx(0.45**2, rel=1e-4)
    # Flexing about the axis moves the knee's child (ankle) backwards (+z) in the canonical frame.
    knee = next(h for h in info if body.pose_joint_names[h[0]] == "lowerleg01.L")
    p = body.zero_params(1)
    p.body_pose[0, knee[0]] = 0.5 * knee[1]
    moved = body.forward(p, vertices=False).joints[0].numpy() - zero
    ankle = body.mediapipe_pose_indices()[27]
    assert moved[ankle, 2] > 0.1


def test_translation_init_solves_a_known_position():
    rng = np.random.default_rng(0)
    rel = rng.normal(0, 0.3, (2, 33, 3))
    rel[:, [23, 24]] = [[0.1, 0, 0], [-0.1, 0, 0]]
    H = np.array([[0.3, -0.2, 2.5], [-0.5, 0.1, 4.0]])
    from cari4d.perception.human_pose import HumanObservations

    obs = HumanObservations.empty(2)
    obs.pose2d[:] = CAM.project(rel + H[:, None])
    got = translation_init(obs, CAM, rel, np.ones((2, 33)))
    np.testing.assert_allclose(got, H, atol=1e-3)


def test_flip_to_2d_order_turns_a_back_facing_start():
    """A start facing away while the 2D left shoulder/hip lie on the image's right (a body facing
    the camera) is turned by 180 deg about the vertical; a consistent start is kept."""
    from cari4d.perception.human_pose import HumanObservations
    from cari4d.human.fit_init import flip_to_2d_order

    obs = HumanObservations.empty(2)
    hip = np.array([[0.0, 0.0, 3.0], [0.0, 0.0, 3.0]])
    # Facing the camera: left landmarks (11, 23) at +x.
    pts = np.zeros((2, 33, 3)) + hip[:, None]
    pts[:, [11, 23], 0], pts[:, [12, 24], 0] = 0.18, -0.18
    obs.pose2d[:] = CAM.project(pts)
    obs.pose_conf[:] = 1.0
    back = np.diag([-1.0, 1.0, -1.0])  # facing away: the body's left is the camera's -x
    R0 = np.stack([back, np.eye(3)])
    R, flipped = flip_to_2d_order(R0, hip, obs, CAM, min_px=4.0)
    assert list(flipped) == [True, False]
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R[1], np.eye(3), atol=1e-12)
    # A side view (2D width below min_px) is not trusted.
    obs.pose2d[:, [11, 12, 23, 24], 0] = obs.pose2d[:, [11], 0]
    _, flipped = flip_to_2d_order(R0, hip, obs, CAM, min_px=4.0)
    assert not flipped.any()


def test_shape_prior_starts_adult_within_bounds(body):
    from cari4d.human.priors import shape_prior

    init, bounds = shape_prior(body, HumanFitConfig())
    age = body.shape_names.index("age")
    assert init[age] == pytest.approx(0.67) and tuple(bounds[age]) == (0.5, 0.9)
    assert init[body.shape_names.index("gender")] == pytest.approx(0.5)
    cfg = HumanFitConfig(shape_init={"age": 0.2, "nonexistent": 1.0})
    init, _ = shape_prior(body, cfg)
    assert init[age] == pytest.approx(0.5)  # clipped to the adult lower bound
    # The adult start is taller than anny's default (teenage) body: 1.63 m -> > 1.75 m.
    p = body.zero_params(1)
    p.shape = torch.as_tensor(shape_prior(body, HumanFitConfig())[0], dtype=torch.float32)[None]
    with torch.no_grad():
        h = float(np.ptp(body.forward(p).vertices[0, :, 1].numpy()))
    assert 1.75 < h < 1.95, h


def test_fixed_shape_joints_match_the_forward(body):
    """The fit's stage-1 joints (anny's compressed chain for a constant shape) are the model's."""
    from cari4d.human.fit import fixed_shape_joints

    p, joints = known_motion(body, 3)
    fn = fixed_shape_joints(body, p)
    assert fn is not None
    with torch.no_grad():
        np.testing.assert_allclose(fn(p).numpy(), joints, atol=1e-5)
        # Curled fingers and another body shape.
        p.hand_pose = 0.3 * torch.randn(3, 2, len(body.hand_joint_names), 3, generator=torch.Generator().manual_seed(0))
        p.shape = torch.tensor([[0.3, 0.7, 0.4, 0.6, 0.2, 0.55]])
        fn = fixed_shape_joints(body, p)
        np.testing.assert_allclose(fn(p).numpy(), body.forward(p, vertices=False).joints.numpy(), atol=1e-5)


def test_the_root_depth_prior_holds_the_hip_to_the_pnp_solve(body):
    """With the prior on, a body whose 2D was scaled up 10 % in one frame (as a crouch's poor
    landmarks pull the fit) keeps its depth near the initial perspective-n-point solve."""
    from cari4d.human.fit import _root_depth_prior
    from cari4d.human.priors import mp_joint_index

    gt, joints = known_motion(body, 6)
    obs = observations_from_joints(joints, CAM, body.mediapipe_pose_indices())
    params, _ = fit_body_to_observations(obs, CAM, body, HumanFitConfig(**FAST))
    z0 = _root_depth_prior(params, body, mp_joint_index(body), window=1)
    hip = 0.5 * (joints[:, body.mediapipe_pose_indices()[23]] + joints[:, body.mediapipe_pose_indices()[24]])
    np.testing.assert_allclose(z0, hip[:, 2], rtol=0.02)  # the fitted hips are at the true depth
    # the prior of a filtered sequence is the median of its neighbours: one outlier frame is gone
    params.transl[3, 2] += 1.0
    z = _root_depth_prior(params, body, mp_joint_index(body), window=3)
    assert abs(z[3] - hip[3, 2]) < 0.05
