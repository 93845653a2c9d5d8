"""Simulated monocular depth estimate and mask noise: error statistics match the configuration."""

import numpy as np

from cari4d.synth.render import (DepthNoise, DepthNoiseConfig, MaskNoiseConfig, estimate_depth, look_at,
                                 perturb_mask)
from cari4d.core.types import Camera


def _scene(H=72, W=96):
    d = np.full((H, W), 3.0, np.float32)
    d[20:50, 30:60] = 1.5  # a near box in front of a wall
    return d


def test_scale_and_offset_are_exact_without_warp_blur_holes():
    cfg = DepthNoiseConfig(warp_amplitude=0.0, edge_blur_px=0.0, hole_fraction=0.0, frame_jitter=0.0)
    rng = np.random.default_rng(0)
    n = DepthNoise.draw(rng, cfg)
    d = _scene()
    d[0, :5] = 0.0  # invalid pixels stay invalid
    est = estimate_depth(d, n, cfg, rng)
    v = d > 0
    np.testing.assert_allclose(est[v], n.scale * d[v] + n.offset, rtol=1e-6)
    assert (est[~v] == 0).all()


def test_drawn_errors_follow_the_configured_distributions():
    cfg = DepthNoiseConfig()
    draws = [DepthNoise.draw(np.random.default_rng(s), cfg) for s in range(400)]
    s = np.array([d.scale for d in draws])
    o = np.array([d.offset for d in draws])
    assert np.abs(s - 1).max() <= cfg.scale_error + 1e-12
    # Uniform on [1 - e, 1 + e]: std e / sqrt(3) (0.0577 for 10 %).
    assert abs(s.std() - cfg.scale_error / np.sqrt(3)) < 0.006
    assert np.abs(o).max() <= cfg.offset and abs(o.std() - cfg.offset / np.sqrt(3)) < 0.004
    w = draws[0].warp(72, 96)
    assert np.abs(w).max() <= cfg.warp_amplitude + 1e-12 and np.abs(w).max() > 0.2 * cfg.warp_amplitude
    # Low frequency: neighbouring pixels differ by far less than the amplitude.
    assert np.abs(np.diff(w, axis=1)).max() < cfg.warp_amplitude * 0.2


def test_estimate_error_statistics_on_a_scene():
    cfg = DepthNoiseConfig(hole_fraction=0.01)
    rng = np.random.default_rng(3)
    n = DepthNoise.draw(rng, cfg)
    d = _scene(240, 320)
    est = estimate_depth(d, n, cfg, rng)
    holes = (est == 0) & (d > 0)
    assert 0.3 * cfg.hole_fraction < holes.mean() < 3 * cfg.hole_fraction
    # Away from the depth edge the relative error is scale x warp (+ offset), within the bounds.
    interior = np.zeros_like(d, bool)
    interior[100:140, 130:190] = True  # inside the near box (scaled 240x320 scene)
    interior &= ~holes
    dd = _scene(240, 320)
    ok = interior & (dd == 1.5)
    pred = n.scale * dd * (1 + n.warp(240, 320)) + n.offset
    np.testing.assert_allclose(est[ok], pred[ok], rtol=cfg.frame_jitter * 1.5 + 1e-3)
    # Edges are blurred: a pixel next to the box boundary mixes both depths.
    edge = est[35, 58:62]
    assert ((edge > n.scale * 1.5 * 0.95) & (edge < n.scale * 3.0 * 1.05)).all()


def test_mask_noise_is_boundary_only():
    cfg = MaskNoiseConfig(boundary_px=2, blob_prob=0.0)
    m = np.zeros((72, 96), bool)
    m[20:50, 30:70] = True
    for s in range(5):
        p = perturb_mask(m, cfg, np.random.default_rng(s))
        iou = (p & m).sum() / (p | m).sum()
        assert iou > 0.75
        assert p[30:40, 40:60].all() and not p[:10].any()


def test_look_at_centres_target():
    cam = Camera.from_fov(96, 72, 60)
    T = look_at(np.array([2.0, -1.0, 1.5]), np.array([0.0, 0.5, 0.8]))
    p = T[:3, :3] @ np.array([0.0, 0.5, 0.8]) + T[:3, 3]
    np.testing.assert_allclose(cam.project(p), [cam.cx, cam.cy], atol=1e-9)
    # Up in the world is up in the image (-v).
    q = T[:3, :3] @ np.array([0.0, 0.5, 1.0]) + T[:3, 3]
    assert cam.project(q)[1] < cam.cy
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
