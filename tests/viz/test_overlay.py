import numpy as np

from cari4d.geometry.render import MeshInstance, render
from cari4d.io.video import VideoReader
from cari4d.viz._common import hand_joint_indices
from cari4d.viz.overlay import side_view, write_overlay_video

from viz.viz_scene import make_reader, make_track


def test_hand_joint_names():
    assert hand_joint_indices(["pelvis", "wrist.L", "wrist.R", "kp_palm.L", "kp_palm.R"]) == {"left": 3, "right": 4}
    assert hand_joint_indices(["pelvis", "left_wrist", "right_wrist"]) == {"left": 1, "right": 2}
    assert hand_joint_indices(["pelvis"]) == {"left": None, "right": None}


def test_side_view_rotates_about_vertical_axis_and_keeps_scene_in_view():
    cam = make_reader().camera
    pts = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 2.0], [0.0, 0.5, 3.0]])
    v = side_view(cam, pts, 90.0, 0.8)
    # 90 degrees about y maps +x to -z and +z to +x; the y coordinate is unchanged.
    d = v.apply(pts[1]) - v.apply(pts[0])
    np.testing.assert_allclose(d, [0.0, 0.0, -1.0], atol=1e-12)
    q = v.apply(pts)
    uv = cam.project(q)
    assert (q[:, 2] > 0).all()
    assert (np.abs(uv[:, 0] - cam.cx) <= 0.4 * cam.width + 1e-9).all()
    assert (np.abs(uv[:, 1] - cam.cy) <= 0.4 * cam.height + 1e-9).all()
    # the scene centre lands on the principal point
    np.testing.assert_allclose(cam.project(v.apply(0.5 * (pts.min(0) + pts.max(0)))), [cam.cx, cam.cy], atol=1e-9)


def _is_orange(px):
    r, g, b = (int(c) for c in px)
    return r > 90 and r > g + 25 and g > b + 10


def test_overlay_frame_count_size_and_colours(tmp_path):
    track, reader = make_track(T=4), make_reader(T=4, w=63, h=47)
    cam = reader.camera
    calls = []
    path = write_overlay_video(track, reader, tmp_path / "overlay.mp4", progress=lambda d, t: calls.append((d, t)))
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert not list(tmp_path.glob("*.partial*"))
    video = VideoReader(path)
    assert len(video) == 4
    assert (video.height, video.width) == (48, 126)  # 47 x (2 * 63) padded to even
    for t in range(4):
        img = video[t]
        # where the object alone projects (rendered without the body: it is in front anyway)
        obj = render(cam, [MeshInstance(track.object.posed_vertices(t), track.object.faces)]).mask(0)[0]
        ys, xs = np.nonzero(obj)
        cy, cx = int(np.median(ys)), int(np.median(xs))
        assert _is_orange(img[cy, cx]), img[cy, cx]
        # the body (blue) is visible beside the object and the input (black) elsewhere
        body = render(cam, [MeshInstance(track.human.vertices[t], track.human.faces)]).mask(0)[0] & ~obj
        by, bx = np.nonzero(body)
        px = img[int(np.median(by)), int(np.median(bx))].astype(int)
        assert px[2] > 90 and px[2] > px[0] + 30, px
        assert img[:47, :63][~body & ~obj].mean() < 30
        # the side view shows the object in orange somewhere
        side = img[:47, 63:126].reshape(-1, 3)
        assert sum(_is_orange(p) for p in side) >= 3
    # contact marker: a ring around the left palm, in contact in odd frames only
    palm_uv = cam.project(track.human.joints[:, 3])
    yy, xx = np.mgrid[:47, :63]
    for t in range(4):
        ring = np.abs(np.hypot(xx - palm_uv[t, 0], yy - palm_uv[t, 1]) - 3.0) < 1.0  # radius 4, minus the edge
        r, g, b = video[t][:47, :63][ring].astype(int).T
        green = (g > 150) & (g > r + 60) & (g > b + 60)
        assert (green.mean() > 0.3) == (t % 2 == 1), (t, green.mean())


def test_the_object_is_tinted_over_the_input_whatever_its_own_colours(tmp_path):
    """An object coloured like the input (black on black) still shows in orange over the input, and
    in its own colour in the side view."""
    from dataclasses import replace

    track, reader = make_track(T=2), make_reader(T=2, w=63, h=47)
    black = np.zeros((len(track.object.vertices), 3), np.uint8)
    track = replace(track, object=replace(track.object, vertex_colors=black))
    cam = reader.camera
    video = VideoReader(write_overlay_video(track, reader, tmp_path / "overlay.mp4"))
    img = video[0]
    obj = render(cam, [MeshInstance(track.object.posed_vertices(0), track.object.faces)]).mask(0)[0]
    ys, xs = np.nonzero(obj)
    assert _is_orange(img[int(np.median(ys)), int(np.median(xs))])
    assert not any(_is_orange(p) for p in img[:47, 63:126].reshape(-1, 3))


def test_overlay_stride(tmp_path):
    track, reader = make_track(T=5), make_reader(T=5)
    path = write_overlay_video(track, reader, tmp_path / "o.mp4", stride=2)
    video = VideoReader(path)
    assert len(video) == 3 and (video.height, video.width) == (48, 128)
    assert abs(video.fps - reader.camera.fps / 2) < 1e-6


def test_a_contact_marker_is_a_ring_that_leaves_the_hand_visible():
    from cari4d.viz.overlay import _markers
    from cari4d.viz._common import CONTACT_COLOR

    img = np.full((60, 80, 3), 200, np.uint8)
    _markers(img, np.array([[40.0, 30.0], [np.nan, 5.0]]), radius=12.0)
    d = np.hypot(*(np.mgrid[:60, :80] - np.array([30.0, 40.0])[:, None, None]))
    assert (img[d < 7] == 200).all()  # inside the ring: the input untouched (the hand, the grasp)
    assert (img[d > 13] == 200).all()  # outside: untouched, and the NaN row drew nothing
    assert (img[(d > 8.5) & (d < 10.5)] == CONTACT_COLOR).all()  # the green ring
    for edge in ((d > 7.5) & (d < 8.5), (d > 11.5) & (d < 12.5)):  # dark on both sides of it
        assert (img[edge].max(-1) < 60).all()
