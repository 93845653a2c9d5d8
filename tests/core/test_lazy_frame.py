"""LazyFrame: each array decoded on first use and once; an assigned field is never decoded."""

import numpy as np

from cari4d.core.types import Frame, LazyFrame


def _counting(value, calls, name):
    def load():
        calls.append(name)
        return value
    return load


def test_fields_decode_once_on_first_use():
    calls = []
    rgb = np.zeros((2, 3, 3), np.uint8)
    f = LazyFrame(4, loaders={"rgb": _counting(rgb, calls, "rgb"), "depth": _counting(np.ones((2, 3)), calls, "depth")})
    assert isinstance(f, Frame) and f.index == 4 and calls == []
    assert f.rgb is rgb and f.rgb is rgb
    assert calls == ["rgb"]
    assert f.object_mask is None and f.human_mask is None  # no loader: absent, as in Frame
    assert calls == ["rgb"]


def test_assignment_replaces_without_decoding():
    calls = []
    f = LazyFrame(0, loaders={"depth": _counting(np.ones((2, 3)), calls, "depth")})
    f.depth = np.full((2, 3), 2.0)
    assert float(f.depth[0, 0]) == 2.0 and calls == []
    f.depth = None
    assert f.depth is None and calls == []


def test_sequence_frames_decode_only_what_is_read(tmp_path, monkeypatch):
    from cari4d.io import sequence
    from cari4d.io.sequence import open_sequence, write_sequence
    from tests.fixtures_io import tiny_camera, tiny_frames

    reader = open_sequence(write_sequence(tmp_path / "seq", tiny_camera(), tiny_frames()))
    decoded = []
    real_rgb, real_depth = sequence.read_rgb, sequence.read_depth
    monkeypatch.setattr(sequence, "read_rgb", lambda p: decoded.append("rgb") or real_rgb(p))
    monkeypatch.setattr(sequence, "read_depth", lambda p: decoded.append("depth") or real_depth(p))
    f = reader[2]
    f.depth = np.zeros((24, 32), np.float32)  # a stage's own depth replaces the file's
    assert f.human_mask.any() and decoded == []
    ref = list(tiny_frames())[2]
    np.testing.assert_array_equal(f.rgb, ref.rgb)
    assert decoded == ["rgb"]


def test_replace_and_pickle_give_frames_with_the_arrays():
    import dataclasses
    import pickle

    calls = []
    f = LazyFrame(3, loaders={"rgb": _counting(np.ones((2, 3, 3), np.uint8), calls, "rgb"),
                              "depth": _counting(np.ones((2, 3), np.float32), calls, "depth")})
    g = dataclasses.replace(f, depth=np.zeros((2, 3), np.float32))
    assert g.index == 3 and float(g.depth.sum()) == 0.0 and int(g.rgb.sum()) == 18 and g.human_mask is None
    assert float(f.depth.sum()) == 6.0  # the original keeps its own
    h = pickle.loads(pickle.dumps(f))
    assert type(h) is Frame and h.index == 3 and int(h.rgb.sum()) == 18 and float(h.depth.sum()) == 6.0


def test_window_frames_stay_lazy_and_carry_the_start_mask(tmp_path, monkeypatch):
    from cari4d.io import sequence
    from cari4d.io.frame_window import FrameWindow
    from cari4d.io.sequence import open_sequence, write_sequence
    from tests.fixtures_io import tiny_camera, tiny_frames

    seq = write_sequence(tmp_path / "seq", tiny_camera(), tiny_frames())
    (seq / "masks" / "object" / "000001.png").unlink()  # the window's start frame has no mask of its own
    reader = open_sequence(seq)
    start = np.zeros((24, 32), bool)
    start[1:3, 1:3] = True
    window = FrameWindow(reader, 1, 4, start_mask=start)
    decoded = []
    real_rgb = sequence.read_rgb
    monkeypatch.setattr(sequence, "read_rgb", lambda p: decoded.append("rgb") or real_rgb(p))
    f = window[0]
    assert isinstance(f, LazyFrame) and f.index == 0 and decoded == []
    np.testing.assert_array_equal(f.object_mask, start)
    np.testing.assert_array_equal(window[1].object_mask, list(tiny_frames())[2].object_mask)
    assert decoded == []
    np.testing.assert_array_equal(f.rgb, list(tiny_frames())[1].rgb)
    assert decoded == ["rgb"]
