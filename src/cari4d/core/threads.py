"""The one function that changes torch's thread count: for a block, restoring the caller's after.

The runner (``RunConfig.cpu_threads``, CPU runs), the joint optimisation called on its own
(``JointOptConfig.cpu_threads``) and a batch task (its ``num_cpus``) all go through it. The
tensors of the stages are small: one thread was 2.5-13x faster than two on a shared 2-core
machine (docs/decisions.md), and the thread count can change the order of a reduction's sums.
"""

from __future__ import annotations

from contextlib import contextmanager


@contextmanager
def torch_threads(n: int | None):
    """Run the block with ``n`` torch threads (None or 0: unchanged), restoring the caller's setting."""
    if not n:
        yield
        return
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
