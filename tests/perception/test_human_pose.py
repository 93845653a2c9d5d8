"""Human observations: gap filling, hand assignment, synthetic observations, mediapipe on a render."""

from types import SimpleNamespace

import numpy as np
import pytest

from cari4d.perception.factory import make_human_estimator
from cari4d.perception.human_pose import HumanObservations, fill_gaps, observations_from_joints
from cari4d.perception.mediapipe_pose import MediapipeConfig, _assign_hands
from cari4d.core.types import Camera, Frame


def _obs_with_gaps(T, missing):
    obs = HumanObservations.empty(T)
    t = np.arange(T, dtype=np.float32)
    obs.pose2d[:] = (10.0 * t)[:, None, None] + np.arange(33)[None, :, None]
    obs.pose3d[:] = 0.01 * t[:, None, None]
    obs.pose_conf[:] = 0.9
    obs.detected[:] = True
    obs.detected[missing] = False
    obs.pose2d[missing] = 0.0
    obs.pose3d[missing] = 0.0
    obs.pose_conf[missing] = 0.0
    return obs


def test_short_gaps_are_interpolated_long_ones_marked():
    obs = _obs_with_gaps(20, [3, 4] + list(range(10, 17)) + [19])
    out = fill_gaps(obs, max_gap=5, conf_scale=0.5)
    # Linear motion: interpolation is exact.
    np.testing.assert_allclose(out.pose2d[3, 0], [30.0, 30.0], atol=1e-4)
    np.testing.assert_allclose(out.pose2d[13, 5], [135.0, 135.0], atol=1e-4)
    np.testing.assert_allclose(out.pose_conf[3], 0.45, atol=1e-6)  # 0.9 x 0.5
    assert (out.pose_conf[10:17] == 0).all()  # long gap: untrusted
    np.testing.assert_allclose(out.pose2d[19, 0], [180.0, 180.0])  # short gap at the end: held
    np.testing.assert_allclose(out.pose_conf[19], 0.45, atol=1e-6)
    assert out.long_gaps == [(10, 17)]
    assert out.interpolated.sum() == 10 and list(out.detected) == list(obs.detected)


def test_nothing_detected_is_one_long_gap():
    out = fill_gaps(HumanObservations.empty(4))
    assert out.long_gaps == [(0, 4)] and not out.detected.any()


def _fake_hand(label, score, wrist_px, shape):
    h, w = shape
    lm = [SimpleNamespace(x=(wrist_px[0] + 0.5 + i) / w, y=(wrist_px[1] + 0.5) / h, z=0.0) for i in range(21)]
    return (SimpleNamespace(landmark=lm), SimpleNamespace(landmark=[SimpleNamespace(x=0.01 * i, y=0, z=0) for i in range(21)]),
            SimpleNamespace(classification=[SimpleNamespace(label=label, score=score)]))


def test_hands_go_to_the_nearest_pose_wrist_else_to_the_swapped_label():
    shape = (120, 160)
    a = _fake_hand("Left", 0.9, (40.0, 60.0), shape)  # mediapipe "Left" on a non-mirrored image
    res = SimpleNamespace(multi_hand_landmarks=[a[0]], multi_hand_world_landmarks=[a[1]], multi_handedness=[a[2]])
    obs = HumanObservations.empty(2)
    # Frame 0: no pose -> the label decides, swapped: "Left" is the person's right hand (slot 1).
    _assign_hands(res, obs, 0, shape, MediapipeConfig())
    assert obs.hands_conf[0, 1, 0] == pytest.approx(0.9) and obs.hands_conf[0, 0].max() == 0
    np.testing.assert_allclose(obs.hands2d[0, 1, 0], [40.0, 60.0], atol=1e-4)
    # Frame 1: the pose's left wrist (landmark 15) is at the hand: the wrist wins over the label.
    obs.detected[1] = True
    obs.pose2d[1, 15] = [41.0, 61.0]
    obs.pose2d[1, 16] = [120.0, 60.0]
    _assign_hands(res, obs, 1, shape, MediapipeConfig())
    assert obs.hands_conf[1, 0, 0] == pytest.approx(0.9) and obs.hands_conf[1, 1].max() == 0
    np.testing.assert_allclose(obs.hands3d[1, 0, 3], [0.03, 0, 0], atol=1e-6)


def test_observations_from_joints_project_and_centre():
    cam = Camera.from_fov(160, 120, 60.0)
    J = np.zeros((1, 40, 3))
    J[0, :, 2] = 2.0
    J[0, 5] = [0.2, -0.1, 2.0]
    J[0, 6], J[0, 7] = [0.1, 0.3, 2.0], [-0.1, 0.3, 2.0]  # hips
    idx = np.full(33, -1)
    idx[0], idx[23], idx[24] = 5, 6, 7
    obs = observations_from_joints(J, cam, idx)
    u = cam.fx * 0.2 / 2.0 + cam.cx
    np.testing.assert_allclose(obs.pose2d[0, 0], [u, cam.fy * -0.1 / 2.0 + cam.cy], atol=1e-5)
    np.testing.assert_allclose(obs.pose3d[0, 0], [0.2, -0.4, 0.0], atol=1e-6)  # minus the hip centre
    assert obs.pose_conf[0, 1] == 0 and obs.pose_conf[0, 0] == 1


def test_unknown_backend_name():
    with pytest.raises(ValueError, match="mediapipe"):
        make_human_estimator("openpose")


@pytest.fixture(scope="module")
def rendered_person():
    torch = pytest.importorskip("torch")
    from cari4d.body import load_body_model
    from cari4d.geometry.render import MeshInstance, render

    body = load_body_model("anny")
    p = body.zero_params(1)
    p.body_pose[0, body.pose_joint_names.index("upperarm01.L"), 2] = -0.5  # left arm raised sideways
    p.transl[0] = torch.tensor([0.0, 0.0, 2.6])
    out = body.forward(p)
    V, J = out.vertices[0].detach().numpy(), out.joints[0].detach().numpy()
    cam = Camera.from_fov(320, 320, 60.0)
    skin = np.tile(np.array([[224, 172, 140]], np.uint8), (len(V), 1))
    r = render(cam, [MeshInstance(V, body.faces, skin)], smooth=True)
    rgb = np.where(r.mask(0)[0][..., None], r.rgb[0], np.uint8(90))  # grey background
    return body, cam, rgb, J, r.mask(0)[0]


def test_mediapipe_finds_the_rendered_body(rendered_person):
    pytest.importorskip("mediapipe")
    body, cam, rgb, J, mask = rendered_person
    est = make_human_estimator("mediapipe", MediapipeConfig(detect_hands=False))
    frames = [Frame(0, rgb), Frame(1, rgb)]
    obs = est.estimate(frames, cam)
    assert obs.detected.all()
    gt = cam.project(J[body.mediapipe_pose_indices()])
    torso = [11, 12, 23, 24]
    err = np.linalg.norm(obs.pose2d[0, torso] - gt[torso], axis=-1)
    assert err.max() < 12.0, err  # px at 320x320; mediapipe's hips sit higher than anny's hip joints
    # Sides are the person's own: the left shoulder is on the image's right (+x) for a body facing us.
    assert obs.pose2d[0, 11, 0] > obs.pose2d[0, 12, 0]
    assert obs.pose3d[0, 11, 0] > obs.pose3d[0, 12, 0]  # world landmarks: camera-aligned x
    assert obs.pose3d[0, 0, 1] < -0.3  # nose well above the hips (y down)
    iou = (obs.person_mask[0] & mask).sum() / (obs.person_mask[0] | mask).sum()
    assert iou > 0.6, iou
