"""Opening what users have: a plain video file, a folder with only colour frames, optional camera.json,
depth and masks, a working-size limit and a choice of intrinsics (cari4d.io.input_options)."""

import json
import math
import warnings

import numpy as np
import pytest

from cari4d.core.errors import InputError
from cari4d.core.types import Camera
from cari4d.io.images import write_depth, write_mask, write_png
from cari4d.io.input_options import InputOptions, resize_to, validate_input_options
from cari4d.io.sequence import MissingCameraWarning, open_sequence
from cari4d.io.video import VideoReader, VideoWriter, display_rotation, quarter_turns, upright


def _frame(w, h, t=0):
    """A smooth gradient (H.264 keeps it close) with a bright 1/4-size block in the top-left corner."""
    x = np.linspace(0, 120, w, dtype=np.float32)[None, :] + 10 * t
    rgb = np.repeat(np.broadcast_to(x, (h, w))[..., None], 3, -1).astype(np.uint8)
    rgb[: h // 4, : w // 4] = 250
    return rgb


def write_video(path, w, h, frames=3, fps=30.0, rotation=None, codec="libx264"):
    """A video; ``rotation`` (counter-clockwise degrees) is stored as the display matrix."""
    if rotation is None and codec == "libx264":
        with VideoWriter(path, fps=fps) as writer:
            for t in range(frames):
                writer.write(_frame(w, h, t))
        return path
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    container = av.open(str(path), "w")
    stream = container.add_stream(codec, rate=int(fps))
    stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
    if rotation is not None:
        stream.set_display_rotation(rotation)
    for t in range(frames):
        for packet in stream.encode(av.VideoFrame.from_ndarray(_frame(w, h, t), format="rgb24")):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
    container.close()
    return path


def _block_mask(w, h):
    """An object mask aligned to 2x2 pixel blocks, so that a 2x downscale keeps it exactly."""
    m = np.zeros((h, w), bool)
    m[h // 4 : h // 2, w // 4 : w // 2] = True
    return m


def _png_folder(path, w, h, frames=3, depth=False, camera=None):
    for t in range(frames):
        write_png(path / "rgb" / f"{t:06d}.png", _frame(w, h, t))
        if depth:
            d = np.full((h, w), 1.0, np.float32)
            d[:, w // 2 :] = 2.0  # a depth edge that nearest neighbour must keep sharp
            write_depth(path / "depth" / f"{t:06d}.png", d)
    write_mask(path / "masks" / "object" / "000000.png", _block_mask(w, h))
    if camera is not None:
        (path / "camera.json").write_text(json.dumps(camera))
    return path


def _quiet_open(path, options=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MissingCameraWarning)
        return open_sequence(path, options)


@pytest.fixture(scope="module")
def hd_video(tmp_path_factory):
    return write_video(tmp_path_factory.mktemp("hd") / "clip.mp4", 1280, 720, frames=3, fps=24)


@pytest.fixture(scope="module")
def hd_mask(tmp_path_factory):
    path = tmp_path_factory.mktemp("mask") / "mask0.png"
    write_mask(path, _block_mask(1280, 720))
    return path


# ------------------------------------------------------------------- a bare video file
def test_a_720p_video_at_max_size_640_is_halved_with_its_intrinsics(hd_video, hd_mask):
    with pytest.warns(MissingCameraWarning, match="--fx .*--fov"):
        r = open_sequence(hd_video, InputOptions(max_size=640, object_mask=str(hd_mask)))
    assert (r.path, r.name, r.folder, r.ground_truth_path()) == (hd_video, "clip", None, None)
    assert r.original_size == (1280, 720) and (r.camera.width, r.camera.height) == (640, 360)
    assert r[1].rgb.shape == (360, 640, 3) and len(r) == 3
    full = Camera.from_fov(1280, 720, 60.0)
    assert r.camera_source == "default"
    assert r.camera.fx == full.fx * 0.5 and r.camera.fy == full.fy * 0.5  # exactly, k = 640 / 1280
    assert (r.camera.cx, r.camera.cy) == (319.5, 179.5)  # pixel centres: (639.5 + 0.5) / 2 - 0.5
    np.testing.assert_allclose(r.camera.K, Camera.from_fov(640, 360, 60.0).K, rtol=1e-12)
    # the frames are the area-averaged native frames, the same ones a VideoReader gives any consumer
    native = VideoReader(hd_video)[1]
    np.testing.assert_array_equal(r[1].rgb, resize_to(native, (640, 360), nearest=False))
    np.testing.assert_array_equal(VideoReader(hd_video, max_size=640)[1], r[1].rgb)


def test_the_object_mask_option_supplies_frame_0_at_either_size(hd_video, hd_mask, tmp_path):
    r = _quiet_open(hd_video, InputOptions(max_size=640, object_mask=str(hd_mask)))
    expected = _block_mask(1280, 720)[::2, ::2]
    assert expected.sum() == 160 * 90
    np.testing.assert_array_equal(r.object_mask(0), expected)
    np.testing.assert_array_equal(r[0].object_mask, expected)
    assert r.object_mask(1) is None and r[2].depth is None and not r.has_depth and not r.has_human_masks
    small = tmp_path / "small.png"
    write_mask(small, expected)  # already at the working size
    np.testing.assert_array_equal(_quiet_open(hd_video, InputOptions(640, object_mask=str(small))).object_mask(0),
                                  expected)
    write_mask(small, np.ones((100, 100), bool))
    with pytest.raises(InputError, match=r"--object-mask .* is 100x100 but the frames are 1280x720 or 640x360"):
        _quiet_open(hd_video, InputOptions(640, object_mask=str(small)))
    with pytest.raises(InputError, match="--object-mask .*nope.png does not exist"):
        _quiet_open(hd_video, InputOptions(640, object_mask=str(tmp_path / "nope.png")))


def test_a_bare_video_opens_without_a_mask(hd_video):
    """The object is marked later: --object-box / --object-point or the run's own proposal."""
    assert _quiet_open(hd_video).object_mask_frames == []


def test_fps_comes_from_the_container(hd_video, hd_mask):
    assert _quiet_open(hd_video, InputOptions(640, object_mask=str(hd_mask))).camera.fps == 24.0


def test_other_extensions_are_refused_and_the_case_does_not_matter(hd_video, hd_mask, tmp_path):
    (tmp_path / "notes.txt").write_text("a video?")
    with pytest.raises(InputError, match=r"notes.txt is a file, not a sequence folder or a video "
                                         r"\(.mp4, .mov, .avi, .mkv or .webm, any case\)"):
        open_sequence(tmp_path / "notes.txt")
    upper = tmp_path / "PHONE.MP4"
    upper.write_bytes(hd_video.read_bytes())
    r = _quiet_open(upper, InputOptions(0, object_mask=str(hd_mask)))
    assert r.name == "PHONE" and r.camera.width == 1280  # max_size 0: never resized


@pytest.mark.parametrize("kind", ["video", "rgb folder"])
def test_a_clip_of_two_frames_is_refused(tmp_path, kind):
    if kind == "video":
        path = write_video(tmp_path / "short" / "rgb.webm", 64, 48, frames=2, codec="libvpx").parent
        write_mask(path / "masks" / "object" / "000000.png", _block_mask(64, 48))
    else:
        path = _png_folder(tmp_path / "short", 64, 48, frames=2)
    with pytest.raises(InputError, match=r"has 2 frame\(s\); the method needs at least 3 frames"):
        _quiet_open(path, InputOptions())
    assert len(_quiet_open(path)) == 2  # no options: opened as stored, e.g. to check a conversion


# ------------------------------------------------------------------- intrinsics
CAMERA = {"fx": 100.0, "fy": 110.0, "cx": 64.5, "cy": 47.0, "width": 128, "height": 96, "fps": 25.0}


@pytest.mark.parametrize("camera, fx, fov, source, expected_fx", [
    (CAMERA, 90.0, 50.0, "camera.json", 50.0),
    (None, 90.0, 50.0, "--fx", 45.0),
    (None, None, 50.0, "--fov", 32.0 / math.tan(math.radians(25))),
    (None, None, None, "default", 32.0 / math.tan(math.radians(30))),
])
def test_intrinsics_precedence(tmp_path, camera, fx, fov, source, expected_fx):
    seq = _png_folder(tmp_path / "s", 128, 96, camera=camera)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = open_sequence(seq, InputOptions(max_size=64, fx=fx, fov_deg=fov))
    assert r.camera_source == source and r.original_size == (128, 96) and r.camera.size == (48, 64)
    assert r.camera.fx == pytest.approx(expected_fx, rel=1e-12)
    missing = [w for w in caught if issubclass(w.category, MissingCameraWarning)]
    assert len(missing) == (source == "default")
    if source == "default":
        assert "--fx" in str(missing[0].message) and "--fov" in str(missing[0].message)
        assert r.camera.fps == 30.0  # image folders: 30 unless camera.json says otherwise
    if source == "camera.json":
        assert any("--fx/--fov is ignored" in str(w.message) for w in caught)
        # every intrinsic scaled by 64 / 128 about pixel centres, and camera.json's fps kept
        assert (r.camera.fy, r.camera.cx, r.camera.cy, r.camera.fps) == (55.0, 32.0, 23.25, 25.0)


def test_fov_60_on_a_640_wide_frame(tmp_path):
    seq = _png_folder(tmp_path / "s", 640, 360)
    r = open_sequence(seq, InputOptions(fov_deg=60.0))
    assert r.camera.fx == pytest.approx(320.0 / math.tan(math.radians(30.0)), rel=1e-12)
    assert (r.camera.cx, r.camera.cy, r.camera_source) == (319.5, 179.5, "--fov")


def test_camera_json_describes_the_original_frames(tmp_path):
    seq = write_video(tmp_path / "s" / "rgb.mp4", 1280, 720, fps=24).parent
    write_mask(seq / "masks" / "object" / "000000.png", _block_mask(1280, 720))
    write_mask(seq / "masks" / "human" / "000001.png", _block_mask(1280, 720))
    cam = {"fx": 1000.0, "fy": 1000.0, "cx": 640.5, "cy": 359.5, "width": 1280, "height": 720}
    (seq / "camera.json").write_text(json.dumps(cam))
    r = open_sequence(seq, InputOptions(max_size=640))
    assert r.camera == Camera(500.0, 500.0, 320.0, 179.5, 640, 360, 24.0)  # no fps in camera.json: the video's
    np.testing.assert_array_equal(r.human_mask(1), _block_mask(1280, 720)[::2, ::2])
    # a point seen at pixel (u, v) of the original is at ((u + 0.5) / 2 - 0.5, ...) of the working frame
    point = np.array([0.3, -0.2, 2.0])
    uv = Camera(**cam).project(point)
    np.testing.assert_allclose(r.camera.project(point), (uv + 0.5) / 2 - 0.5, atol=1e-9)
    (seq / "camera.json").write_text(json.dumps({**cam, "width": 640, "height": 360}))
    with pytest.raises(InputError, match="says 640x360 but the frames are 1280x720"):
        open_sequence(seq, InputOptions(max_size=640))


def test_an_rgb_folder_is_resized_when_read_and_checked_at_its_original_size(tmp_path):
    seq = _png_folder(tmp_path / "s", 128, 96, depth=True)
    r = _quiet_open(seq, InputOptions(max_size=64))
    f = r[0]
    assert f.rgb.shape == (48, 64, 3) and f.depth.shape == (48, 64) and f.object_mask.shape == (48, 64)
    np.testing.assert_array_equal(r[2].rgb, resize_to(_frame(128, 96, 2), (64, 48), nearest=False))
    assert set(np.unique(f.depth)) == {1.0, 2.0}  # nearest neighbour: no depth between the two planes
    np.testing.assert_array_equal(f.depth[:, :32], 1.0)
    np.testing.assert_array_equal(f.object_mask, _block_mask(128, 96)[::2, ::2])
    write_mask(seq / "masks" / "human" / "000001.png", np.ones((48, 64), bool))  # at the working size
    with pytest.raises(InputError, match="000001.png is 64x48 but the frames are 128x96"):
        _quiet_open(seq, InputOptions(max_size=64))


# ------------------------------------------------------------------- options
@pytest.mark.parametrize("options, flag", [
    (InputOptions(fov_deg=5.0), "--fov 5.0 .*between 10 and 170"),
    (InputOptions(fov_deg=175.0), "--fov 175.0 .*between 10 and 170"),
    (InputOptions(fov_deg=10.0), "--fov 10.0"),
    (InputOptions(fov_deg=float("nan")), "--fov nan"),
    (InputOptions(fx=0.0), "--fx 0.0 is not a focal length"),
    (InputOptions(fx=-300.0), "--fx -300.0"),
    (InputOptions(fx=float("inf")), "--fx inf"),
    (InputOptions(max_size=32), "--max-size 32 is too small"),
    (InputOptions(max_size=-1), "--max-size -1"),
])
def test_unusable_options_are_one_sentence_naming_the_flag(tmp_path, options, flag):
    with pytest.raises(InputError, match=flag) as err:
        validate_input_options(options)
    assert "\n" not in str(err.value) and str(err.value).endswith(".")
    with pytest.raises(InputError, match=flag):  # open_sequence checks them too
        open_sequence(tmp_path, options)


def test_usable_options_pass():
    for options in (InputOptions(), InputOptions(max_size=0, fov_deg=10.5, fx=1e-3), InputOptions(64, 169.9)):
        assert validate_input_options(options) is options


# ------------------------------------------------------------------- display rotation
@pytest.mark.parametrize("rotation, block_at", [(90, "bottom-left"), (-90, "top-right"), (180, "bottom-right")])
def test_a_rotated_video_is_read_upright(tmp_path, rotation, block_at):
    path = write_video(tmp_path / "phone.mp4", 128, 64, rotation=rotation)
    reader = VideoReader(path)
    rgb = reader[0]
    expected_shape = (64, 128) if rotation == 180 else (128, 64)
    assert rgb.shape[:2] == expected_shape and reader.original_size == expected_shape[::-1]
    assert reader.rotation == rotation % 360 and rgb.flags["C_CONTIGUOUS"]
    h, w = rgb.shape[:2]
    corners = {"top-left": rgb[: h // 8, : w // 8], "top-right": rgb[: h // 8, -w // 8 :],
               "bottom-left": rgb[-h // 8 :, : w // 8], "bottom-right": rgb[-h // 8 :, -w // 8 :]}
    assert {name for name, c in corners.items() if c.mean() > 200} == {block_at}  # the stored top-left block


def test_a_rotated_video_is_resized_after_turning(tmp_path):
    path = write_video(tmp_path / "phone.mp4", 256, 128, rotation=90)
    mask = tmp_path / "m.png"
    write_mask(mask, _block_mask(128, 256))  # drawn on the upright frame
    r = _quiet_open(path, InputOptions(max_size=128, object_mask=str(mask)))
    assert r.original_size == (128, 256) and r[0].rgb.shape == (128, 64, 3)
    assert r.camera.fx == pytest.approx(Camera.from_fov(64, 128, 60.0).fx, rel=1e-12)


def test_a_rotation_off_the_right_angles_is_one_sentence(tmp_path):
    path = write_video(tmp_path / "tilted.mp4", 64, 48, rotation=45)
    with pytest.raises(InputError, match="rotated by 45 degrees and only multiples of 90 degrees can be applied; "
                                         "re-encode it upright, e.g. ffmpeg -i in.mp4") as err:
        VideoReader(path)
    assert "\n" not in str(err.value)


def test_the_old_rotate_tag_is_the_fallback():
    class Frame:
        rotation = 0

    class Stream:
        metadata = {"rotate": "90"}  # clockwise, as phones wrote it before display matrices

    assert display_rotation(Frame(), Stream()) == -90.0
    assert quarter_turns(-90.0, "v.mp4") == 3 and quarter_turns(269.5, "v.mp4") == 3
    a = np.arange(6).reshape(2, 3)
    np.testing.assert_array_equal(upright(a, 3), [[3, 0], [4, 1], [5, 2]])  # a clockwise quarter turn


def test_a_mask_that_vanishes_at_the_working_size_says_so(tmp_path):
    seq = _png_folder(tmp_path / "s", 128, 96)
    one_pixel = np.zeros((96, 128), bool)
    one_pixel[0, 0] = True  # nearest neighbour at a 2x downscale samples the odd pixels (1, 3, ...)
    write_mask(seq / "masks" / "object" / "000000.png", one_pixel)
    with pytest.raises(InputError, match="so few pixels that none is left at the working size 64x48; .*--max-size"):
        _quiet_open(seq, InputOptions(max_size=64))
    assert _quiet_open(seq, InputOptions(max_size=0)).object_mask(0).sum() == 1
