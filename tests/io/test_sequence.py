import json
import shutil

import numpy as np
import pytest

from cari4d.core.errors import InputError
from cari4d.io.images import write_depth, write_png
from cari4d.io.sequence import MissingCameraWarning, open_sequence, write_sequence
from cari4d.core.types import Camera

from fixtures_io import tiny_camera, tiny_frames, tiny_track


@pytest.fixture
def seq(tmp_path):
    return write_sequence(tmp_path / "seq", tiny_camera(), tiny_frames(), gt=tiny_track(4))


def test_png_sequence_round_trip(seq):
    r = open_sequence(seq)
    assert len(r) == 4 and r.has_depth and r.camera == tiny_camera()
    ref = list(tiny_frames())
    f = r[2]
    np.testing.assert_array_equal(f.rgb, ref[2].rgb)
    np.testing.assert_allclose(f.depth, ref[2].depth, atol=5e-4)  # millimetre quantisation
    np.testing.assert_array_equal(f.object_mask, ref[2].object_mask)
    np.testing.assert_array_equal(f.human_mask, ref[2].human_mask)
    assert r.ground_truth_path() is not None
    assert [fr.index for fr in r] == [0, 1, 2, 3]


def test_mp4_sequence_is_read_lazily_and_in_any_order(tmp_path):
    frames = list(tiny_frames(T=6, w=32, h=24))
    for f in frames:  # smooth colour so that H.264 keeps it close
        f.rgb = np.full_like(f.rgb, 40 * f.index)
    path = write_sequence(tmp_path / "v", tiny_camera(), frames, video=True)
    r = open_sequence(path)
    assert len(r) == 6
    for t in (5, 0, 3, 3, 1):
        assert abs(float(r[t].rgb.mean()) - 40 * t) < 4


def test_missing_folder():
    with pytest.raises(InputError, match="does not exist"):
        open_sequence("/nonexistent/seq")


def test_no_frames(tmp_path):
    (tmp_path / "s").mkdir()
    with pytest.raises(InputError, match="no colour frames"):
        open_sequence(tmp_path / "s")


def test_corrupt_and_truncated_video(tmp_path, seq):
    s = tmp_path / "c"
    shutil.copytree(seq, s)
    shutil.rmtree(s / "rgb")
    (s / "rgb.mp4").write_bytes(b"\x00" * 1000)
    with pytest.raises(InputError, match="cannot be opened|corrupt"):
        open_sequence(s)
    frames = list(tiny_frames(T=30))
    good = write_sequence(tmp_path / "g", tiny_camera(), frames, video=True)
    data = (good / "rgb.mp4").read_bytes()
    (s / "rgb.mp4").write_bytes(data[: len(data) // 3])
    with pytest.raises(InputError, match="truncated|corrupt|cannot be opened|no decodable"):
        r = open_sequence(s)
        if len(r) == 30:  # a truncated file must not silently report all frames
            pytest.fail("truncated video read as complete")


def test_frame_count_mismatch(seq):
    (seq / "depth" / "000003.png").unlink()
    with pytest.raises(InputError, match=r"no image for frame 3 \(000003.png; 3 images for 4 frames\)"):
        open_sequence(seq)


def test_a_hole_in_the_colour_frames_names_the_missing_frame(seq):
    for folder in ("rgb", "depth", "masks/object", "masks/human"):
        (seq / folder / "000002.png").unlink(missing_ok=True)
    with pytest.raises(InputError, match=r"no frame 2 \(000002.png\) although later frames exist"):
        open_sequence(seq)


def test_colour_frames_are_numbered_from_zero(seq):
    for p in sorted((seq / "rgb").iterdir(), reverse=True):
        p.rename(p.with_name(f"{int(p.stem) + 1:06d}.png"))
    with pytest.raises(InputError, match="starts at frame 1 .*numbered from 000000"):
        open_sequence(seq)


def test_unpadded_frame_names_are_read_in_frame_order(tmp_path):
    frames = list(tiny_frames(T=12))
    seq = write_sequence(tmp_path / "s", tiny_camera(), frames)
    for p in (seq / "rgb").iterdir():
        p.rename(p.with_name(f"{int(p.stem)}.png"))  # 0.png 1.png ... 10.png 11.png: name order differs
    r = open_sequence(seq)
    np.testing.assert_array_equal(r[10].rgb, frames[10].rgb)
    np.testing.assert_array_equal(r[2].rgb, frames[2].rgb)


def test_two_files_for_one_frame(seq):
    shutil.copy(seq / "rgb" / "000001.png", seq / "rgb" / "1.png")
    with pytest.raises(InputError, match="two images for frame 1"):
        open_sequence(seq)


def test_mask_beyond_video(seq):
    shutil.copy(seq / "masks/object/000000.png", seq / "masks/object/000009.png")
    with pytest.raises(InputError, match="frame index 9"):
        open_sequence(seq)


def test_wrong_image_size(seq):
    write_depth(seq / "depth" / "000002.png", np.ones((10, 10), np.float32))
    with pytest.raises(InputError, match="000002.png is 10x10 but the frames are 32x24"):
        open_sequence(seq)  # found from the file's header, before any frame is decoded


def test_empty_and_missing_first_mask(seq):
    write_png(seq / "masks/object/000000.png", np.zeros((24, 32), np.uint8))
    with pytest.raises(InputError, match="is empty"):
        open_sequence(seq)
    (seq / "masks/object/000000.png").unlink()
    # no frame-0 mask: the run's object_masks stage starts from another frame's mask or a prompt
    reader = open_sequence(seq)
    assert 0 not in reader.object_mask_frames and reader.object_mask(0) is None


def test_later_masks_are_optional(seq):
    (seq / "masks/object/000002.png").unlink()
    assert open_sequence(seq)[2].object_mask is None


def test_depth_in_metres_is_refused(seq):
    write_png(seq / "depth" / "000001.png", np.full((24, 32), 2, np.uint16))
    with pytest.raises(InputError, match="looks like metres"):
        open_sequence(seq)[1].depth
    write_png(seq / "depth" / "000001.png", np.full((24, 32), 2, np.uint8))
    with pytest.raises(InputError, match="16-bit PNG"):
        open_sequence(seq)[1].depth


def test_missing_camera_json_uses_60_degrees(seq):
    (seq / "camera.json").unlink()
    with pytest.warns(MissingCameraWarning, match="60 degree.*give --fx .*or --fov"):
        r = open_sequence(seq)
    assert r.camera.fx == pytest.approx(16.0 / np.tan(np.radians(30)))
    assert (r.camera_source, r.original_size, r.camera.fps) == ("default", (32, 24), 30.0)


def test_bad_camera_json(seq):
    (seq / "camera.json").write_text("{not json")
    with pytest.raises(InputError, match="camera.json is invalid"):
        open_sequence(seq)
    (seq / "camera.json").write_text(json.dumps({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 64, "height": 48}))
    with pytest.raises(InputError, match="says 64x48"):
        open_sequence(seq)


GOOD_CAMERA = {"fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5, "width": 32, "height": 24, "fps": 30.0}


@pytest.mark.parametrize("change, message", [
    ({"fx": -30.0}, "fx = -30.0; focal lengths must be positive"),
    ({"fy": 0.0}, "fy = 0.0; focal lengths must be positive"),
    ({"fx": float("nan")}, "fx = nan"),
    ({"fy": float("inf")}, "fy = inf"),
    ({"fx": 1e7}, "over 100 times the image size"),
    ({"cx": 40.0}, "cx = 40, outside the 32x24 image"),
    ({"cy": -3.0}, "cy = -3, outside the 32x24 image"),
    ({"fps": 0.0}, "fps = 0.0"),
])
def test_camera_intrinsics_are_checked(seq, change, message):
    (seq / "camera.json").write_text(json.dumps({**GOOD_CAMERA, **change}))
    with pytest.raises(InputError, match=message.replace("(", r"\(")):
        open_sequence(seq)


def test_principal_point_may_be_slightly_outside_the_image(seq):
    # a decentred crop: 10 % of the width outside is accepted (PRINCIPAL_POINT_MARGIN)
    (seq / "camera.json").write_text(json.dumps({**GOOD_CAMERA, "cx": 34.5, "cy": -2.0}))
    assert open_sequence(seq).camera.cx == 34.5


def test_camera_projection_round_trip():
    cam = Camera(500.0, 480.0, 319.5, 239.5, 640, 480)
    depth = np.full((480, 640), 2.0, np.float32)
    xyz = cam.backproject(depth)
    uv = cam.project(xyz[100, 200])
    np.testing.assert_allclose(uv, [200, 100], atol=1e-4)
    crop = cam.crop((100, 50, 164, 114), (32, 32))  # 64 px region at half resolution
    # the crop spans full-image edges 99.5..163.5, so full pixel centre 131 is 31.5 px from its edge;
    # at half resolution: (131 - 99.5) / 2 - 0.5 = 15.25
    np.testing.assert_allclose(crop.project(cam.backproject(depth)[81, 131]), [15.25, 15.25], atol=1e-4)
