"""The torch device of a run: chosen once, before any stage runs, and used by every stage.

`resolve_device` turns what the user asked for into one concrete device (``cpu`` or
``cuda:N``); the runner puts it into the run's configuration, the body model is loaded there, and
the stages place their tensors on the body model's device, so no stage chooses its own.
"""

from __future__ import annotations

from cari4d.core.errors import InputError


def resolve_device(device: str) -> str:
    """``cpu`` -> ``cpu``; ``cuda`` / ``cuda:N`` -> ``cuda:N`` (``cuda`` is the current CUDA device),
    checked to exist. A CUDA device that is asked for but absent is one sentence here rather than a
    traceback from inside the body model minutes into the run."""
    device = str(device).strip()
    if device == "cpu":
        return device
    if device != "cuda" and not device.startswith("cuda:"):
        raise InputError(f"--device {device} is not a torch device this project runs on: use cpu, cuda or cuda:N.")
    import torch

    if not torch.cuda.is_available():
        raise InputError(f"--device {device} was asked for, but this torch sees no CUDA device (a CPU build, or "
                         "no GPU or driver): run with --device cpu, or install a CUDA build of torch.")
    try:
        index = torch.device(device).index
    except RuntimeError:
        raise InputError(f"--device {device} is not a torch device: use cpu, cuda or cuda:N.") from None
    count = torch.cuda.device_count()
    if index is not None and index >= count:
        raise InputError(f"--device {device} was asked for, but this machine has {count} CUDA "
                         f"device(s): pick cuda:0 to cuda:{count - 1}.")
    return f"cuda:{torch.cuda.current_device() if index is None else index}"
