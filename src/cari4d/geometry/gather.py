"""Row gathers for the optimisation loops' hot paths.

``x[idx]`` with an index tensor goes through torch's general advanced-indexing kernel; on these
CPUs it took 1.45 ms for 200 000 rows of 3 floats against 0.41 ms for `index_select` (and the
backward, `index_add_` instead of an accumulating `index_put_`, is cheaper too). Same values and
gradients as the indexing they replace.
"""

from __future__ import annotations

import torch


def take(x: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
    """``x[i]`` for an integer tensor i of any shape: (*i.shape, *x.shape[1:])."""
    return x.index_select(0, i.reshape(-1)).reshape(*i.shape, *x.shape[1:])


def take2(x: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
    """``x[i, j]`` for integer tensors i, j of one (broadcastable) shape."""
    i, j = torch.broadcast_tensors(i, j)
    return take(x.flatten(0, 1), i * x.shape[1] + j)
