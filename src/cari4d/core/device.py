"""The torch device a run asks for, checked before any stage runs."""

from __future__ import annotations

from cari4d.core.errors import InputError


def check_device(device: str) -> None:
    """A CUDA device that is asked for must exist before the first stage runs (torch otherwise
    fails deep inside the body model, minutes in)."""
    if not str(device).startswith("cuda"):
        return
    import torch

    if not torch.cuda.is_available():
        raise InputError(f"--device {device} was asked for, but this torch sees no CUDA device (a CPU build, or "
                         "no GPU or driver): run with --device cpu, or install a CUDA build of torch.")
    index = torch.device(device).index
    if index is not None and index >= torch.cuda.device_count():
        raise InputError(f"--device {device} was asked for, but this machine has {torch.cuda.device_count()} CUDA "
                         f"device(s): pick cuda:0 to cuda:{torch.cuda.device_count() - 1}.")
