import numpy as np
import pytest
from PIL import Image

from cari4d.core.errors import InputError
from cari4d.io.images import read_mask, read_rgb


def _pil_rgb(path):
    return np.asarray(Image.open(path).convert("RGB"))


@pytest.mark.parametrize("mode", ["RGB", "RGBA", "L", "P", "I;16"])
def test_colour_frames_read_as_pil_reads_them_whatever_the_png_kind(tmp_path, mode):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (21, 34, 3), dtype=np.uint8)
    img = Image.fromarray(rgb)
    if mode == "RGBA":
        img = Image.fromarray(np.dstack([rgb, rng.integers(0, 256, (21, 34), dtype=np.uint8)]))
    elif mode == "P":
        img = img.quantize(16)
    elif mode == "I;16":
        img = Image.fromarray(rng.integers(0, 65536, (21, 34), dtype=np.uint16))
    elif mode != "RGB":
        img = img.convert(mode)
    img.save(tmp_path / "f.png")
    got = read_rgb(tmp_path / "f.png")
    assert got.dtype == np.uint8 and got.shape == (21, 34, 3)
    np.testing.assert_array_equal(got, _pil_rgb(tmp_path / "f.png"))


@pytest.mark.parametrize("mode", ["L", "1", "RGB", "P"])
def test_masks_read_as_pil_reads_them(tmp_path, mode):
    m = np.zeros((16, 20), np.uint8)
    m[3:9, 5:14] = 255
    img = Image.fromarray(m).convert(mode)
    if mode == "P":  # palette index 0 is not black: the mask is the indices, as before
        img.putpalette([255, 255, 255] * 256)
    img.save(tmp_path / "m.png")
    pil = np.asarray(Image.open(tmp_path / "m.png")).reshape(16, 20, -1)[..., :3].max(-1) > 0
    np.testing.assert_array_equal(read_mask(tmp_path / "m.png"), pil)
    assert read_mask(tmp_path / "m.png").sum() == 6 * 9


def test_truncated_png_gets_one_sentence(tmp_path):
    Image.fromarray(np.full((40, 40, 3), 90, np.uint8)).save(tmp_path / "f.png")
    data = (tmp_path / "f.png").read_bytes()
    (tmp_path / "f.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="corrupt, re-export it"):
        read_rgb(tmp_path / "f.png")
    with pytest.raises(InputError, match="does not exist"):
        read_rgb(tmp_path / "missing.png")
