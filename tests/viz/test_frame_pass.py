from collections import Counter

import numpy as np
import pytest

from cari4d.viz.frame_pass import draw_frames
from cari4d.viz.overlay import OverlaySink

from viz.viz_scene import make_reader, make_track


class CountingReader:
    """A reader with the SequenceReader methods the outputs use, counting each decode."""

    def __init__(self, T):
        self._frames = make_reader(T, depth=False)
        self.camera = self._frames.camera
        self.decoded = Counter()

    def __len__(self):
        return len(self._frames)

    def __getitem__(self, t):
        self.decoded["whole", t] += 1
        return self._frames[t]

    def rgb(self, t):
        self.decoded["rgb", t] += 1
        return self._frames[t].rgb

    def object_mask(self, t):
        return self._frames[t].object_mask

    def human_mask(self, t):
        return self._frames[t].human_mask


class Recorder:
    """A sink that notes which frames of which piece it was given."""

    needs_masks, needs_depth = True, False

    def __init__(self, fail_at=None):
        self.seen, self.pieces, self.fail_at, self.closed_with = [], 0, fail_at, "open"

    def __enter__(self):
        return self

    def start_piece(self, track):
        self.pieces += 1
        self.track = track

    def frame(self, i, frame, shared):
        t = int(self.track.frames[i])
        if t == self.fail_at:
            raise RuntimeError("disk full")
        assert frame.index == t and frame.object_mask is not None  # the masks were read for it
        self.seen.append(t)

    def __exit__(self, exc_type, *_):
        self.closed_with = exc_type


def test_each_frame_is_decoded_once_for_every_sink(tmp_path):
    reader, track = CountingReader(6), make_track(T=6)
    rec = Recorder()
    done = draw_frames([track], reader, [OverlaySink(tmp_path / "o.mp4", reader.camera), rec])
    assert done == 6 and rec.seen == list(range(6)) and rec.closed_with is None
    assert set(reader.decoded.values()) == {1} and len(reader.decoded) == 6
    assert (tmp_path / "o.mp4").stat().st_size > 1000


def test_pieces_are_strided_by_their_position_in_the_whole_track():
    whole = make_track(T=9)
    pieces = [whole.subset(np.arange(0, 5)), whole.subset(np.arange(5, 9))]
    rec = Recorder()
    assert draw_frames(pieces, CountingReader(9), [rec], stride=2) == 5
    assert rec.seen == [0, 2, 4, 6, 8] and rec.pieces == 2


def test_a_failing_sink_leaves_no_partial_video(tmp_path):
    reader, track = CountingReader(5), make_track(T=5)
    rec = Recorder(fail_at=3)
    with pytest.raises(RuntimeError, match="disk full"):
        draw_frames([track], reader, [OverlaySink(tmp_path / "o.mp4", reader.camera), rec])
    assert rec.closed_with is RuntimeError and list(tmp_path.iterdir()) == []


def test_sinks_share_what_they_compute_of_a_frame(monkeypatch):
    from cari4d.geometry import render
    from cari4d.viz.frame_pass import body_normals

    calls = []
    real = render.vertex_normals
    monkeypatch.setattr(render, "vertex_normals", lambda v, f: calls.append(1) or real(v, f))

    class NormalsSink(Recorder):
        def frame(self, i, frame, shared):
            self.normals = body_normals(shared, self.track, i)

    track = make_track(T=3)
    sinks = [NormalsSink(), NormalsSink()]
    draw_frames([track], CountingReader(3), sinks)
    assert len(calls) == 3  # once per frame, not once per sink
    np.testing.assert_array_equal(sinks[0].normals, real(track.human.vertices[2], track.human.faces))
