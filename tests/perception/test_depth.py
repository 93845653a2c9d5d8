import sys
import types

import numpy as np
import pytest

from cari4d.core.errors import BackendUnavailable, InputError
from cari4d.perception.depth import DepthConfig, make_depth_backend, resolve_depth_source
from cari4d.core.types import Camera, Frame

CAM = Camera(20.0, 20.0, 7.5, 5.5, 16, 12)


def test_sensor_depth_passes_through_and_names_missing_depth():
    d = np.full((12, 16), 2.0, np.float32)
    be = make_depth_backend(DepthConfig("sensor"))
    np.testing.assert_array_equal(be.depth(Frame(0, np.zeros((12, 16, 3), np.uint8), depth=d), CAM), d)
    with pytest.raises(InputError, match="no depth image"):
        be.depth(Frame(3, np.zeros((12, 16, 3), np.uint8)), CAM)


def test_the_depth_source_resolves_at_start_up_with_the_fix_when_it_cannot_run(monkeypatch):
    assert resolve_depth_source(True, DepthConfig()).backend == "sensor"  # auto: the sequence's depth/
    assert resolve_depth_source(False, DepthConfig()).backend == "body"  # auto: the person as the ruler
    assert resolve_depth_source(False, DepthConfig("body")).backend == "body"
    assert resolve_depth_source(True, DepthConfig("body")).backend == "body"  # depth/ ignored on request
    with pytest.raises(InputError, match="no depth/ folder; run with --depth body"):
        resolve_depth_source(False, DepthConfig("sensor"))
    monkeypatch.setitem(sys.modules, "unidepth", None)
    with pytest.raises(InputError, match="--depth unidepth needs the unidepth package"):
        resolve_depth_source(True, DepthConfig("unidepth"))
    with pytest.raises(InputError, match="choose one of auto, sensor, body, unidepth"):
        resolve_depth_source(True, DepthConfig("lidar"))


def test_unidepth_absent_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "unidepth", None)
    monkeypatch.setitem(sys.modules, "unidepth.models", None)
    with pytest.raises(BackendUnavailable, match="unidepth package"):
        make_depth_backend(DepthConfig("unidepth"))


def test_unidepth_adapter_follows_its_interface(monkeypatch):
    import torch

    calls = {}

    class StandIn(torch.nn.Module):
        @classmethod
        def from_pretrained(cls, name):
            calls["name"] = name
            return cls()

        def infer(self, rgb, K):
            calls["rgb_shape"], calls["K"] = tuple(rgb.shape), K.clone()
            depth = torch.full((1, 1, rgb.shape[1], rgb.shape[2]), 1.25)
            depth[..., 0, 0] = float("nan")
            return {"depth": depth}

    models = types.ModuleType("unidepth.models")
    models.UniDepthV2 = StandIn
    monkeypatch.setitem(sys.modules, "unidepth", types.ModuleType("unidepth"))
    monkeypatch.setitem(sys.modules, "unidepth.models", models)
    be = make_depth_backend(DepthConfig("unidepth"))
    out = be.depth(Frame(0, np.zeros((12, 16, 3), np.uint8)), CAM)
    assert calls["rgb_shape"] == (3, 12, 16)
    np.testing.assert_allclose(calls["K"].numpy(), CAM.K, rtol=1e-6)
    assert out.shape == (12, 16) and out[0, 0] == 0 and out[5, 5] == pytest.approx(1.25)
