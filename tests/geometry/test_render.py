import numpy as np
import pytest

from cari4d.geometry.render import MeshInstance, View, render, render_frames, render_object_poses, render_views
from cari4d.core.types import Camera

CAM = Camera(fx=100.0, fy=110.0, cx=39.5, cy=29.5, width=80, height=60)


def _quad(x0, x1, y0, y1, z, facing_camera=True):
    """Axis-aligned rectangle at depth z; wound so its normal is -z (towards the camera)."""
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
    # (v1 - v0) x (v2 - v0) = +x * +y = +z in OpenCV; reverse for a camera-facing (-z) normal.
    f = np.array([[0, 2, 1], [0, 3, 2]]) if facing_camera else np.array([[0, 1, 2], [0, 2, 3]])
    return v, f


def _sphere(center, radius, sub=3):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=sub, radius=radius)
    return np.asarray(m.vertices) + center, np.asarray(m.faces)


def _backproject(cam, uv, z):
    return np.stack([(uv[..., 0] - cam.cx) / cam.fx * z, (uv[..., 1] - cam.cy) / cam.fy * z, z], -1)


def test_tiny_triangles_are_drawn_exactly_where_they_project():
    rng = np.random.default_rng(0)
    n = 40
    centre_px = np.stack([rng.integers(2, CAM.width - 2, n), rng.integers(2, CAM.height - 2, n)], -1)
    offset = rng.uniform(-0.15, 0.15, (n, 2))  # sub-pixel: round(projection) must still give centre_px
    z = rng.uniform(0.5, 3.0, n)
    ang = np.radians([90.0, 210.0, 330.0])
    # Circumradius 0.55 px: contains its own pixel centre, reaches no neighbouring centre.
    tri_uv = (centre_px + offset)[:, None] + 0.55 * np.stack([np.cos(ang), np.sin(ang)], -1)[None]
    for k in range(n):
        tri = _backproject(CAM, tri_uv[k], np.full(3, z[k]))
        out = render(CAM, [MeshInstance(tri, np.array([[0, 1, 2]]))])
        uv = CAM.project(tri.mean(0))
        ys, xs = np.nonzero(out.mask(0)[0])
        assert (xs.tolist(), ys.tolist()) == ([round(uv[0])], [round(uv[1])])
        assert out.depth[0, ys[0], xs[0]] == pytest.approx(z[k], rel=1e-6)


def test_hit_points_project_back_to_their_pixel_centres():
    v, f = _sphere([0.05, -0.05, 1.2], 0.2)  # projects inside the image (u 27..60, v 7..44)
    out = render(CAM, [MeshInstance(v, f)])
    ys, xs = np.nonzero(out.mask(0)[0])
    assert len(xs) > 900
    uv = CAM.project(out.xyz[0, ys, xs].astype(np.float64))
    np.testing.assert_allclose(uv, np.stack([xs, ys], -1), atol=1e-3)
    # Visible vertices are drawn in the pixel they project to (depth there within the local relief).
    # Front cap within 41 deg of the view axis: surface slope <= 0.88, so within half a pixel
    # diagonal (0.71 px of 1.2 cm at z = 1.2) the depth changes by < 0.75 cm.
    vis = v[(v[:, 2] < 1.2 - 0.15)]
    pu = np.round(CAM.project(vis)).astype(int)
    assert out.mask(0)[0, pu[:, 1], pu[:, 0]].all()
    np.testing.assert_allclose(out.depth[0, pu[:, 1], pu[:, 0]], vis[:, 2], atol=0.01)


def test_plane_depth_xyz_normal_fronto_parallel_and_tilted():
    v, f = _quad(-5, 5, -5, 5, 1.5)
    out = render(CAM, [MeshInstance(v, f)])
    assert out.mask(0).all()
    np.testing.assert_allclose(out.depth, 1.5, rtol=1e-6)
    np.testing.assert_allclose(out.xyz[0], CAM.pixel_rays() * 1.5, atol=1e-5)
    np.testing.assert_allclose(out.normal[0].reshape(-1, 3), [[0.0, 0.0, -1.0]] * (80 * 60), atol=1e-6)
    # Plane z = 2 + 0.5 x: along a pixel ray x = a z with a = (u - cx) / fx, so z = 2 / (1 - 0.5 a).
    v2 = np.array([[-2, -2, 0.0], [2, -2, 2.0], [2, 2, 2.0], [-2, 2, 0.0]]) + [0, 0, 1.0]
    out2 = render(CAM, [MeshInstance(v2, np.array([[0, 2, 1], [0, 3, 2]]))])
    a = (np.arange(CAM.width) - CAM.cx) / CAM.fx
    np.testing.assert_allclose(out2.depth[0], np.broadcast_to(2.0 / (1.0 - 0.5 * a), (60, 80)), rtol=1e-5)
    n = np.array([0.5, 0.0, -1.0]) / np.linalg.norm([0.5, 0.0, -1.0])
    np.testing.assert_allclose(out2.normal[0, 30, 40], n, atol=1e-5)


def test_occlusion_order_between_two_meshes_is_by_depth_not_list_order():
    near = _quad(-0.2, 0.1, -0.2, 0.2, 1.0)
    far = _quad(-0.1, 0.4, -0.3, 0.3, 2.0)
    for order in ([near, far], [far, near]):
        out = render(CAM, [MeshInstance(*m) for m in order])
        i_near, i_far = (0, 1) if order[0] is near else (1, 0)
        # Pixel columns: x = (u - cx) / fx * z. Centre pixel (40, 30) sees x ~ 0.005 at z = 1: near quad.
        assert out.instance[0, 30, 40] == i_near and out.depth[0, 30, 40] == pytest.approx(1.0)
        u = 55  # x = 0.155 at z = 1 (beyond the near quad's 0.1), x = 0.31 at z = 2 (inside the far one)
        assert out.instance[0, 30, u] == i_far and out.depth[0, 30, u] == pytest.approx(2.0)
        assert out.instance[0, 30, 5] == -1 and out.depth[0, 30, 5] == 0.0
        assert not (out.mask(i_near) & out.mask(i_far)).any()
        assert (out.foreground == (out.instance >= 0)).all()


def test_vertex_colours_and_lambert_shading():
    v, f = _quad(-5, 5, -5, 5, 2.0)
    colors = np.tile(np.array([[200, 100, 50]], np.uint8), (4, 1))
    out = render(CAM, [MeshInstance(v, f, colors)], ambient=0.3)
    # At the principal point the light (at the camera) hits head-on: full colour.
    centre = render(Camera(100, 100, 40.0, 30.0, 81, 61), [MeshInstance(v, f, colors)]).rgb[0, 30, 40]
    np.testing.assert_array_equal(centre, [200, 100, 50])
    d = CAM.pixel_rays()[0, 0]
    shade = 0.3 + 0.7 * (1.0 / np.linalg.norm(d))
    np.testing.assert_allclose(out.rgb[0, 0, 0], np.array([200, 100, 50]) * shade, atol=0.51)
    # No colours: grey; barycentric interpolation between vertex colours on a quad edge-to-edge.
    assert (render(CAM, [MeshInstance(v, f)]).rgb[0, 30, 40] <= 180).all()
    grad = np.array([[0, 0, 0], [250, 0, 0], [250, 0, 0], [0, 0, 0]], np.uint8)
    vq, fq = _quad(-1, 1, -5, 5, 1.0)
    out = render(Camera(100, 100, 40.0, 30.0, 81, 61), [MeshInstance(vq, fq, grad)], ambient=1.0)
    # x = (u - 40) / 100 at z = 1; red = 250 * (x + 1) / 2.
    np.testing.assert_allclose(out.rgb[0, 30, [20, 40, 60], 0], 250 * (np.array([-0.2, 0.0, 0.2]) + 1) / 2, atol=0.51)


def test_roi_render_equals_crop_of_full_render():
    v, f = _sphere([0.05, 0.02, 1.0], 0.25)
    obj = _quad(-0.1, 0.3, -0.1, 0.2, 0.9)
    meshes = [MeshInstance(v, f), MeshInstance(*obj)]
    full = render(CAM, meshes)
    x0, y0, x1, y1 = 20, 10, 56, 42
    roi = render(CAM.crop((x0, y0, x1, y1), (y1 - y0, x1 - x0)), meshes)
    np.testing.assert_array_equal(roi.instance[0], full.instance[0, y0:y1, x0:x1])
    np.testing.assert_allclose(roi.depth[0], full.depth[0, y0:y1, x0:x1], atol=1e-6)
    np.testing.assert_allclose(roi.xyz[0], full.xyz[0, y0:y1, x0:x1], atol=1e-6)
    # Twice the resolution: every other pixel of the crop samples the full image's pixel centres
    # shifted by a quarter pixel; the upsampled mask agrees with the full one except on edges.
    roi2 = render(CAM.crop((x0, y0, x1, y1), (2 * (y1 - y0), 2 * (x1 - x0))), meshes)
    down = roi2.instance[0].reshape(y1 - y0, 2, x1 - x0, 2)
    agree = (down == full.instance[0, y0:y1, x0:x1][:, None, :, None]).mean()
    assert agree > 0.95


def test_pose_hypotheses_batch_equals_separate_renders():
    from cari4d.geometry.rotations import random_rotation

    import trimesh

    box = trimesh.creation.box(extents=[0.1, 0.15, 0.2])
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    colors = (np.arange(len(v))[:, None] * [30, 20, 10] % 256).astype(np.uint8)
    K = 12
    poses = np.tile(np.eye(4), (K, 1, 1))
    poses[:, :3, :3] = random_rotation(0, K)
    poses[:, :3, 3] = np.random.default_rng(1).uniform([-0.1, -0.1, 0.6], [0.1, 0.1, 1.0], (K, 3))
    poses[3, :3, 3] = [0.0, 0.0, -1.0]  # behind the camera: nothing drawn
    batch = render_object_poses(CAM, v, f, poses, colors)
    assert len(batch) == K and not batch.foreground[3].any()
    for k in range(K):
        single = render_object_poses(CAM, v, f, poses[k:k + 1], colors)
        for name in ("instance", "depth", "xyz", "normal", "rgb", "face"):
            np.testing.assert_array_equal(getattr(single, name)[0], getattr(batch, name)[k])
        posed = v @ poses[k, :3, :3].T + poses[k, :3, 3]
        cam_frame = render(CAM, [MeshInstance(posed, f, colors)])
        # Same surfaces, rays in different frames: silhouettes agree up to float32 ties on edges.
        assert (cam_frame.instance[0] != batch.instance[k]).sum() <= 2
        both = cam_frame.foreground[0] & batch.foreground[k]
        np.testing.assert_allclose(cam_frame.depth[0][both], batch.depth[k][both], atol=1e-5)
        np.testing.assert_allclose(cam_frame.normal[0][both], batch.normal[k][both], atol=1e-5)
        assert (np.abs(cam_frame.rgb[0][both].astype(int) - batch.rgb[k][both]) <= 1).all()
    chunked = render_object_poses(CAM, v, f, poses, colors, max_rays=3 * CAM.width * CAM.height)
    for name in ("instance", "depth", "normal", "rgb"):
        np.testing.assert_array_equal(getattr(chunked, name), getattr(batch, name))
    only = render_object_poses(CAM, v, f, poses, maps=("instance",))
    np.testing.assert_array_equal(only.instance, batch.instance)
    assert not only.depth.any()


def test_object_renders_reuse_a_mesh_and_never_a_stale_one():
    import trimesh

    from cari4d.geometry import render as R

    box = trimesh.creation.box(extents=[0.1, 0.15, 0.2])
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    pose = np.eye(4)[None].copy()
    pose[0, :3, 3] = [0.0, 0.0, 0.8]
    R._OBJECTS.entries.clear()
    first = render_object_poses(CAM, v, f, pose, maps=("instance", "depth"))
    again = render_object_poses(CAM, v, f, pose, maps=("instance", "depth"))
    assert len(R._OBJECTS.entries) == 1  # the second call found the first one's BVH
    np.testing.assert_array_equal(first.depth, again.depth)
    bigger = render_object_poses(CAM, 1.5 * v, f, pose, maps=("instance", "depth"))  # the scale search's case
    assert len(R._OBJECTS.entries) == 2
    assert bigger.foreground[0].sum() > 1.5 * first.foreground[0].sum()
    moved = v.copy()
    moved[0] += 0.05  # one vertex edited: a new mesh, not the cached one
    render_object_poses(CAM, moved, f, pose, maps=("instance",))
    assert len(R._OBJECTS.entries) == 3
    for k in range(5):  # the cache keeps a few meshes only
        render_object_poses(CAM, (1.0 + 0.01 * k) * v, f, pose, maps=("instance",))
    assert len(R._OBJECTS.entries) == R._OBJECTS.size


def test_render_frames_stacks_frames_and_geometry_behind_camera():
    a = [MeshInstance(*_quad(-0.2, 0.2, -0.2, 0.2, 1.0))]
    b = [MeshInstance(*_quad(-0.2, 0.2, -0.2, 0.2, -1.0))]  # behind the camera
    c = [MeshInstance(*_quad(-5, 5, -5, 5, 1.0)), MeshInstance(*_quad(-5, 5, -5, 5, -1.0))]  # straddles z = 0
    out = render_frames(CAM, [a, b, c])
    assert out.instance.shape == (3, 60, 80) and out.instance.dtype == np.int16
    np.testing.assert_array_equal(out.instance[0], render(CAM, a).instance[0])
    assert not out.foreground[1].any()
    assert (out.instance[2] == 0).all()
    assert out[2].instance.shape == (1, 60, 80)


def test_smooth_normals_follow_the_sphere():
    v, f = _sphere([0.0, 0.0, 1.5], 0.4, sub=4)
    out = render(CAM, [MeshInstance(v, f)], smooth=True)
    m = out.mask(0)[0]
    expect = (out.xyz[0][m] - [0.0, 0.0, 1.5]) / 0.4
    assert np.degrees(np.arccos(np.clip((out.normal[0][m] * expect).sum(-1), -1, 1))).max() < 3.0
    np.testing.assert_allclose(np.linalg.norm(out.normal[0][m], axis=-1), 1.0, atol=1e-5)


def test_views_share_one_bvh_and_equal_renders_of_moved_meshes(monkeypatch):
    from scipy.spatial.transform import Rotation

    from cari4d.geometry import render as render_module

    sphere = _sphere([0.1, 0.0, 1.5], 0.3, sub=3)
    quad = _quad(-0.5, 0.5, -0.4, 0.4, 2.0)
    colors = [np.full((len(sphere[0]), 3), (200, 40, 40), np.uint8), np.full((4, 3), (30, 180, 60), np.uint8)]
    meshes = [MeshInstance(v, f, c) for (v, f), c in zip([sphere, quad], colors)]
    R = Rotation.from_euler("y", 30, degrees=True).as_matrix()
    t = np.array([-0.6, 0.05, 0.3])
    side_cam = CAM.crop((0, 0, CAM.width, CAM.height), (30, 40))  # half size
    green = np.concatenate([np.full((len(sphere[0]), 3), (0, 255, 0), np.uint8), colors[1]])
    builds = []
    build = render_module._ray_scene
    monkeypatch.setattr(render_module, "_ray_scene", lambda *a, **k: builds.append(1) or build(*a, **k))
    front, side = render_views([View(CAM), View(side_cam, R, t, green)], meshes, smooth=True)
    assert len(builds) == 1
    alone = render(CAM, meshes, smooth=True)
    moved = [MeshInstance(m.vertices @ R.T + t, m.faces, c) for m, c in zip(meshes, [green[:len(sphere[0])], colors[1]])]
    side_alone = render(side_cam, moved, smooth=True)
    for got, want in ((front, alone), (side, side_alone)):
        np.testing.assert_array_equal(got.instance, want.instance)
        fg = want.instance >= 0
        assert fg.sum() > 200
        np.testing.assert_allclose(got.depth[fg], want.depth[fg], atol=1e-5)
        np.testing.assert_allclose(got.xyz[fg], want.xyz[fg], atol=1e-5)
        np.testing.assert_allclose(got.normal[fg], want.normal[fg], atol=1e-4)  # camera frame of each view
        assert np.abs(got.rgb[fg].astype(int) - want.rgb[fg]).max() <= 1
    assert (side.rgb[0][side.instance[0] == 0][:, 1] > side.rgb[0][side.instance[0] == 0][:, 0]).all()  # its colours


def test_direct_buffer_path_equals_embreex_path():
    from cari4d.geometry._embree import RayScene, _fast_api

    v, f = _sphere([0.0, 0.0, 1.0], 0.3)
    d = CAM.pixel_rays().reshape(-1, 3)
    fast = RayScene(v, f, fast=True).first_hit(np.zeros_like(d), d)
    slow = RayScene(v, f, fast=False).first_hit(np.zeros_like(d), d)
    for a, b in zip(fast, slow):
        np.testing.assert_array_equal(a, b)
    assert _fast_api() is not None  # the embreex in this environment has the expected layout


def test_culled_rays_lose_no_hit():
    from cari4d.geometry._embree import RayScene
    from cari4d.geometry.render import _covered_pixels

    rng = np.random.default_rng(4)
    # A soup of random small and large triangles in front of the camera.
    centres = rng.uniform([-0.4, -0.3, 0.8], [0.4, 0.3, 2.0], (30, 1, 3))
    scale = rng.choice([0.005, 0.02, 0.1], size=(30, 1, 1))
    v = (centres + scale * rng.normal(size=(30, 3, 3))).reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    d = CAM.pixel_rays().reshape(-1, 3)
    hits = np.flatnonzero(RayScene(v, f).first_hit(np.zeros_like(d), d)[0] >= 0)
    face = RayScene(v, f).first_hit(np.zeros_like(d), d)[0]
    covered, kept = _covered_pixels(CAM, v.astype(np.float32), f)
    assert len(hits) > 100 and np.isin(hits, covered).all() and kept[face[hits]].all()
    assert len(covered) < 0.9 * len(d)  # and culling does remove rays
    # Tiny triangles between pixel centres and triangles off-screen are dropped.
    extra = np.array([[0.001, 0.001, 1.0], [0.002, 0.001, 1.0], [0.001, 0.002, 1.0],
                      [5.0, 0.0, 1.0], [6.0, 0.0, 1.0], [5.0, 1.0, 1.0]])
    _, kept = _covered_pixels(CAM, extra.astype(np.float32), np.array([[0, 1, 2], [3, 4, 5]]))
    assert not kept.any()


def test_warp_ray_caster_matches_embree():
    from cari4d.geometry._embree import RayScene
    from cari4d.geometry._warp_rays import WarpRayScene

    v, f = _sphere([0.05, 0.0, 1.0], 0.25)
    cam = Camera(40.0, 40.0, 19.5, 14.5, 40, 30)
    d = cam.pixel_rays().reshape(-1, 3)
    fe, te, ue, ve = RayScene(v, f).first_hit(np.zeros_like(d), d)
    fw, tw, uw, vw = WarpRayScene(v, f, device="cpu").first_hit(np.zeros_like(d), d)
    assert (fe >= 0).sum() > 200 and ((fe >= 0) != (fw >= 0)).sum() <= 2
    both = (fe >= 0) & (fw >= 0) & (fe == fw)
    assert both.mean() > 0.95 * (fe >= 0).mean()
    np.testing.assert_allclose(tw[both], te[both], atol=1e-5)
    np.testing.assert_allclose(np.c_[uw, vw][both], np.c_[ue, ve][both], atol=1e-4)


def test_bad_inputs_raise():
    with pytest.raises(ValueError):
        render(CAM, [])
    with pytest.raises(ValueError):
        render(CAM, [MeshInstance(np.zeros((3, 3)), np.array([[0, 1, 3]]))])
    with pytest.raises(ValueError):
        render(CAM, [MeshInstance(*_quad(0, 1, 0, 1, 1))], maps=("mask",))
    with pytest.raises(ValueError):
        render(CAM, [MeshInstance(*_quad(0, 1, 0, 1, 1))], device="tpu")
