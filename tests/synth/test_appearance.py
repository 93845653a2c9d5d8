"""Photographs, light and sensor of the synthetic camera, and the bodies' statures."""

import numpy as np
import pytest

from cari4d.synth import appearance as ap


def test_photographs_are_real_images_tiled_exactly():
    for name in ap.PHOTOS:
        img = ap.load_photo(name)
        assert img.ndim == 3 and min(img.shape[:2]) >= 300
        # A photograph, not a flat colour: strong local detail and a wide range of levels.
        lap = np.abs(img[1:-1, 1:-1] - 0.25 * (img[2:, 1:-1] + img[:-2, 1:-1] + img[1:-1, 2:] + img[1:-1, :-2]))
        assert lap.mean() > 1.5 and np.ptp(img) > 120, name
    tex = ap.Texture("coffee", 2.0, np.ones(3))
    img = ap.load_photo("coffee")
    H, W = img.shape[:2]
    y, x = np.mgrid[0:H, 0:W]
    scale = W / 2.0  # pixels per metre: the longer side spans one period
    u, v = (x + 0.5) / scale, -(y + 0.5) / scale
    np.testing.assert_array_equal(tex.sample(u, v), img)
    np.testing.assert_array_equal(tex.sample(u + 2.0, v - H / scale), img)  # one tile further: the same


def test_background_shows_the_photograph():
    from cari4d.core.types import Camera
    from cari4d.synth.render import Background, look_at

    rng = np.random.default_rng(0)
    bg = Background(np.zeros(3), ap.Texture("gravel", 2.0, np.ones(3)), ap.Texture("coffee", 3.0, np.ones(3)),
                    np.array([3.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]))
    cam = Camera.from_fov(160, 120, 60.0)
    rgb, depth = bg.render(cam, look_at(np.array([0.0, 0.0, 1.5]), np.array([3.0, 0.0, 1.5])))
    assert (depth > 0).all() and np.allclose(depth[60, 80], 3.0, atol=0.02)
    # The wall's pixels are the photograph's (shaded): their colours correlate with the photo's
    # pixels at the same wall coordinates, sampled independently here.
    ys, xs = np.mgrid[10:50, 20:140]
    rays = cam.pixel_rays()[ys, xs]
    hit = rays * (3.0 / rays[..., 2:3])  # camera frame: the wall is the plane z = 3
    rel, wz = -hit[..., 0], 1.5 - hit[..., 1]
    ref = bg.wall.sample(rel, wz - bg.wall_height)
    got = rgb[ys, xs].astype(float)
    c = np.corrcoef(got.reshape(-1), ref.reshape(-1))[0, 1]
    assert c > 0.9, c
    del rng


def test_directional_light_shades_by_the_angle():
    from cari4d.core.types import Camera
    from cari4d.geometry.render import MeshInstance, render

    cam = Camera.from_fov(64, 48, 60.0)
    quad = np.array([[-1, -1, 2.0], [1, -1, 2.0], [1, 1, 2.0], [-1, 1, 2.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    col = np.full((4, 3), 200, np.uint8)
    m = [MeshInstance(quad, faces, col)]
    head_on = render(cam, m, ambient=0.2, light=(np.array([0.0, 0.0, -1.0]), 1.0)).rgb[0, 24, 32]
    grazing = render(cam, m, ambient=0.2, light=(np.array([np.sin(1.2), 0.0, -np.cos(1.2)]), 1.0)).rgb[0, 24, 32]
    behind = render(cam, m, ambient=0.2, light=(np.array([0.0, 0.0, 1.0]), 1.0)).rgb[0, 24, 32]
    np.testing.assert_allclose(head_on, 200, atol=1)
    np.testing.assert_allclose(grazing, 200 * (0.2 + 0.8 * np.cos(1.2)), atol=1)
    np.testing.assert_allclose(behind, 200 * 0.2, atol=1)


def test_sensor_noise_blur_and_compression():
    rng = np.random.default_rng(1)
    flat = np.full((64, 64, 3), 100, np.uint8)
    clean = ap.Sensor(0.0, 0.0, 0.0, 100).apply(flat, None, rng)
    assert np.abs(clean.astype(int) - 100).max() <= 1
    noisy = ap.Sensor(3.0, 0.2, 0.0, 100).expose(flat, None, rng).astype(float)
    want = np.sqrt(3.0 ** 2 + 0.2 ** 2 * 100)
    assert abs(noisy.std() - want) < 0.2 * want
    prev = np.zeros_like(flat)
    blurred = ap.Sensor(0.0, 0.0, 0.3, 100).apply(flat, prev, rng)
    np.testing.assert_allclose(blurred, 70, atol=1)
    # Compression: a low quality loses detail that a high quality keeps.
    img = np.repeat((np.random.default_rng(2).random((64, 64, 1)) * 255).astype(np.uint8), 3, -1)
    lo = ap.Sensor(0.0, 0.0, 0.0, 40).apply(img, None, rng).astype(float)
    hi = ap.Sensor(0.0, 0.0, 0.0, 95).apply(img, None, rng).astype(float)
    assert np.abs(lo - img).mean() > 2 * np.abs(hi - img).mean()


def test_statures_span_the_range_and_are_hit():
    from cari4d.body import load_body_model
    from cari4d.synth.people import draw_shape, stature

    body = load_body_model("anny")
    rng = np.random.default_rng(3)
    got = []
    for _ in range(4):
        shape, h = draw_shape(body, rng)
        assert 1.5 - 0.005 <= h <= 1.95 + 0.005
        assert abs(stature(body, shape) - h) < 1e-9 and (0 <= shape).all() and (shape <= 1).all()
        got.append(h)
    assert np.ptp(got) > 0.1  # not one body
    # Deterministic per generator state.
    a, _ = draw_shape(body, np.random.default_rng(9))
    b, _ = draw_shape(body, np.random.default_rng(9))
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("view", ["full", "upper", "arm"])
def test_camera_ranges_views_and_handheld(view):
    from cari4d.synth.render import CameraConfig, place_camera

    focus = np.array([0.4, 0.2, 1.0])
    for seed in range(6):
        cfg = CameraConfig(view=view, handheld_prob=1.0, move_prob=0.0)
        cam, ext, motion = place_camera(np.random.default_rng(seed), np.zeros(3), 0.0, 60, cfg, focus)
        eye = -np.einsum("tji,tj->ti", ext[:, :3, :3], ext[:, :3, 3])
        fov = np.degrees(2 * np.arctan(cam.width / 2 / cam.fx))
        assert motion == "handheld" and 45 <= fov <= 75
        step = np.linalg.norm(np.diff(eye, axis=0), axis=1)
        assert 0 < step.max() < 0.01  # a slow sway, flagged
        if view == "full":
            d = np.linalg.norm(eye[0, :2])
            assert 1.5 - 1e-9 <= d <= 5.0 + 1e-9 and 0.8 <= eye[0, 2] <= 2.0
        else:
            # The focus (the hands at the grasp) is near the image centre, and close.
            p = ext[0, :3, :3] @ focus + ext[0, :3, 3]
            u, v = cam.fx * p[0] / p[2] + cam.cx, cam.fy * p[1] / p[2] + cam.cy
            assert abs(u - cam.cx) < 0.1 * cam.width and abs(v - cam.cy) < 0.1 * cam.height
            assert p[2] < (2.3 if view == "upper" else 1.15)
    with pytest.raises(ValueError, match="camera view"):
        place_camera(np.random.default_rng(0), np.zeros(3), 0.0, 5, CameraConfig(view="bird"))
