"""The temporal model: jitter removed without lag, gaps bridged, outliers ignored, rotations smooth."""

import numpy as np
import pytest

from cari4d.human.temporal import TemporalConfig, smooth_series, smoothing_weight, temporal_body_fit


@pytest.fixture(scope="module")
def body():
    from cari4d.body import load_body_model

    return load_body_model("anny")


def _onset_track(T=120, onset=40, speed=0.02):
    """Root at rest, then walking at ``speed`` m/frame along x from frame ``onset`` (a real onset:
    the velocity jumps within a few frames)."""
    t = np.arange(T, dtype=float)
    x = np.where(t < onset, 0.0, speed * (t - onset))
    return np.stack([x, np.zeros(T), np.full(T, 3.0)], -1)


def test_weight_is_the_squared_noise_to_acceleration_ratio():
    # sigma_acc = 9 m/s^2 / 30^2 = 0.01 m/frame^2; (0.02 / 0.01)^2 = 4
    assert smoothing_weight(0.02, 9.0, 30.0) == pytest.approx(4.0)
    # twice the frame rate: the same acceleration is 4x smaller per frame^2, lambda 16x larger
    assert smoothing_weight(0.02, 9.0, 60.0) == pytest.approx(64.0)


def test_jittered_root_becomes_smooth_without_lag_at_the_onset():
    rng = np.random.default_rng(0)
    truth = _onset_track()
    noisy = truth + rng.normal(0, 0.02, truth.shape)
    out = smooth_series(noisy, None, 0.02, 3.0, 30.0)
    acc = lambda x: np.linalg.norm(x[2:] - 2 * x[1:-1] + x[:-2], axis=-1).mean()  # noqa: E731
    assert acc(noisy) > 0.045
    assert acc(out) < 0.2 * acc(noisy)
    err = np.linalg.norm(out - truth, axis=-1)
    assert err.mean() < 0.012  # below the 2 cm noise (mean 3D noise norm ~3.2 cm)
    # No lag: ten frames after the onset the track is where the person is, not behind it.
    assert np.all(err[45:60] < 0.03)
    lag = (out[50:80, 0] - truth[50:80, 0]).mean()
    assert abs(lag) < 0.005
    # A causal exponential filter with the same noise reduction lags by centimetres.
    ema = noisy.copy()
    for t in range(1, len(ema)):
        ema[t] = 0.8 * ema[t - 1] + 0.2 * noisy[t]
    assert (truth[50:80, 0] - ema[50:80, 0]).mean() > 0.05


def test_missed_frames_are_bridged_with_the_motion():
    truth = _onset_track(onset=0, speed=0.01)
    truth[:, 2] += 0.3 * np.sin(np.arange(len(truth)) / 15.0)
    w = np.ones(len(truth))
    w[50:58] = 0.0
    garbage = truth.copy()
    garbage[50:58] = 100.0  # what the missed frames hold must not matter
    out = smooth_series(garbage, w, 0.02, 3.0, 30.0)
    assert np.abs(out[50:58] - truth[50:58]).max() < 0.01


def test_an_outlier_frame_does_not_drag_its_neighbours():
    truth = _onset_track(onset=0, speed=0.01)
    y = truth.copy()
    y[60, 2] += 0.5  # a depth glitch of 50 cm
    robust = smooth_series(y, None, 0.02, 3.0, 30.0)
    plain = smooth_series(y, None, 0.02, 3.0, 30.0, robust_scale=0.0)
    assert np.abs(plain[58:63, 2] - truth[58:63, 2]).max() > 0.05
    assert np.abs(robust[55:66, 2] - truth[55:66, 2]).max() < 0.01


def test_a_single_estimate_is_held_for_the_sequence():
    y = np.zeros((5, 3))
    y[2] = [1.0, 2.0, 3.0]
    w = np.array([0, 0, 1.0, 0, 0])
    assert np.allclose(smooth_series(y, w, 0.02, 3.0, 30.0), [[1.0, 2.0, 3.0]] * 5)


def test_body_fit_smooths_the_joints_and_keeps_one_shape_and_the_fingers(body):
    import torch

    from cari4d.human.fit import make_track

    rng = np.random.default_rng(2)
    T = 40
    p = body.zero_params(T)
    t = np.arange(T) / 30.0
    with torch.no_grad():
        # A smooth true motion: walking sideways at 0.6 m/s and a slow turn, the left elbow bending.
        truth = p.clone()
        truth.transl[:] = torch.as_tensor(np.stack([0.6 * t, np.zeros(T), np.full(T, 3.0)], -1))
        truth.global_orient[:, 1] = torch.as_tensor(0.5 * t)
        elbow = list(body.pose_joint_names).index("lowerarm01.L")
        truth.body_pose[:, elbow, 0] = torch.as_tensor(-0.3 - 0.6 * t)
        noisy = truth.clone()
        noisy.transl += torch.as_tensor(rng.normal(0, 0.02, (T, 3)), dtype=noisy.transl.dtype)
        noisy.global_orient += torch.as_tensor(rng.normal(0, 0.05, (T, 3)), dtype=noisy.transl.dtype)
        noisy.body_pose += torch.as_tensor(rng.normal(0, 0.05, noisy.body_pose.shape), dtype=noisy.transl.dtype)
        hands = rng.normal(0, 0.1, (T, 2) + tuple(np.shape(body.zero_params(1).hand_pose)[2:])) \
            if body.zero_params(1).hand_pose is not None else None
        if hands is not None:
            noisy.hand_pose = torch.as_tensor(hands, dtype=noisy.transl.dtype)
    w = np.ones(T)
    w[20:24] = 0.0  # a missed detection, bridged
    out, info = temporal_body_fit(noisy, body, w, TemporalConfig(), fps=30.0)
    J = lambda q: make_track(q, body).joints  # noqa: E731
    acc = lambda x: np.linalg.norm(x[2:] - 2 * x[1:-1] + x[:-2], axis=-1).mean()  # noqa: E731
    err = lambda x: np.linalg.norm(x - J(truth), axis=-1).mean()  # noqa: E731
    assert info["temporal"] and acc(J(out)) < 0.25 * acc(J(noisy))
    assert err(J(out)) < 0.7 * err(J(noisy))
    assert np.abs(out.transl[20:24].numpy() - truth.transl[20:24].numpy()).max() < 0.03
    assert out.shape.shape[0] == 1 and torch.equal(out.shape, noisy.shape)
    if hands is not None:
        assert torch.equal(out.hand_pose, noisy.hand_pose)
    same, info = temporal_body_fit(noisy, body, w, TemporalConfig(enabled=False), fps=30.0)
    assert same is noisy and not info["temporal"]


def test_a_fast_real_movement_is_followed_not_taken_for_outliers():
    """A hand swinging 30 cm at 1 Hz (12 m/s^2 peak) under 2 cm noise: the smoothed track stays on
    the motion; re-weighting against the smooth curve instead of the neighbours' median would flag
    the swing's turning points."""
    rng = np.random.default_rng(5)
    t = np.arange(90) / 30.0
    truth = np.stack([0.3 * np.sin(2 * np.pi * t), np.zeros_like(t), np.full_like(t, 3.0)], -1)
    noisy = truth + rng.normal(0, 0.02, truth.shape)
    out = smooth_series(noisy, None, 0.03, 15.0, 30.0)
    err = np.linalg.norm(out - truth, axis=-1)
    assert err.mean() < 0.6 * np.linalg.norm(noisy - truth, axis=-1).mean()
    assert err.max() < 0.045
