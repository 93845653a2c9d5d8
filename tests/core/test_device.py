"""The run's device is resolved once, to one concrete device, with one sentence when it cannot be."""

import pytest
import torch

from cari4d.core.device import resolve_device
from cari4d.core.errors import InputError


def test_cpu_is_cpu():
    assert resolve_device("cpu") == "cpu"
    assert resolve_device(" cpu ") == "cpu"


def test_cuda_resolves_to_one_numbered_device(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 1)
    assert resolve_device("cuda") == "cuda:1"
    assert resolve_device("cuda:0") == "cuda:0"
    with pytest.raises(InputError, match="cuda:0 to cuda:1"):
        resolve_device("cuda:2")


@pytest.mark.parametrize("name", ["gpu", "cuda:x", "mps0"])
def test_unknown_devices_are_one_sentence(name, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    with pytest.raises(InputError, match="cpu, cuda or cuda:N") as err:
        resolve_device(name)
    assert "\n" not in str(err.value)


def test_absent_cuda_names_the_cpu_flag(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(InputError, match="--device cpu"):
        resolve_device("cuda")
