"""The depth stage: a monocular estimate is computed once per frame and cached; sensor depth is
read with each frame, as before, and never copied into the cache."""

from types import SimpleNamespace

import numpy as np

from cari4d.core.types import Camera, Frame
from cari4d.run import stages
from cari4d.run.cache import StageCache
from cari4d.perception.depth import DepthConfig
from cari4d.run.config import RunConfig

CAM = Camera.from_fov(8, 6, 60.0)


class _Reader:
    camera = CAM

    def __init__(self, T):
        self.T = T

    def __len__(self):
        return self.T

    def __getitem__(self, t):
        return Frame(t, np.full((6, 8, 3), t, np.uint8), depth=np.full((6, 8), 2.0, np.float32))


class _Estimate:
    name = "unidepth"

    def __init__(self):
        self.calls = 0

    def depth(self, frame, camera):
        self.calls += 1
        return np.full((camera.height, camera.width), 1.0 + frame.index, np.float32)


def _ctx(T=3):
    return SimpleNamespace(reader=_Reader(T), camera=CAM, cfg=RunConfig(), outputs={}, progress=lambda d, t: None)


def test_an_estimate_is_computed_once_per_frame_and_round_trips_the_cache(tmp_path, monkeypatch):
    est = _Estimate()
    monkeypatch.setattr("cari4d.perception.depth.make_depth_backend", lambda cfg: est)
    ctx = _ctx()
    out = stages.depth(ctx)
    assert est.calls == 3 and out.backend == "unidepth" and out.maps.dtype == np.float32
    ctx.outputs["depth"] = out
    frames = stages._frames(ctx, with_person_masks=False)
    assert [float(frames[t].depth[0, 0]) for t in range(3)] * 2 == [1.0, 2.0, 3.0] * 2
    assert est.calls == 3  # every access reads the stage's maps
    cache = StageCache(tmp_path)
    cache.save("depth", "k", out)
    back = cache.load("depth", "k")
    assert back.backend == "unidepth" and np.array_equal(back.maps, out.maps)


def test_sensor_depth_is_the_sequence_s_own_and_not_cached():
    ctx = _ctx()
    ctx.cfg = RunConfig(depth=DepthConfig("sensor"))
    out = stages.depth(ctx)
    assert out.maps is None and out.backend == "sensor"
    ctx.outputs["depth"] = out
    assert float(stages._frames(ctx, False)[1].depth[0, 0]) == 2.0


def test_the_body_source_hides_a_depth_folder_from_the_object_stages_and_gives_coconet_the_body(monkeypatch):
    """`--depth body` on a sequence that has depth/: no stage may read that depth (the object
    tracker would silently use it), and CoCoNet's frames carry the body's depth only."""
    ctx = _ctx()
    ctx.outputs["depth"] = stages.DepthOutput(None, "body", np.zeros((3, 2, 3)), np.ones(3))

    class _Body:
        def depth(self, t):
            return np.full((6, 8), 10.0 + t, np.float32)

    assert all(stages._frames(ctx, with_person_masks=False)[t].depth is None for t in range(3))
    monkeypatch.setattr(stages, "body_depth_frames", lambda ctx: _Body())  # rendering: tests/human
    assert float(stages._frames(ctx, False, body_depth=True)[2].depth[0, 0]) == 12.0
