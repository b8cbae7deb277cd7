"""Scoped torch intra-op thread counts (the rollout loop, the kernel fit and the MLP fit use them)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

__all__ = ["intra_op_threads"]


@contextlib.contextmanager
def intra_op_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads, then restore the previous count.

    Many tiny tensor ops (a rollout step, the native fit's bookkeeping) run fastest on one thread, and
    on a loaded 2-core machine a second worker is often descheduled (measured: 0.35 s vs 0.06 s for one
    kernel fit).

    >>> before = torch.get_num_threads()
    >>> with intra_op_threads(1):
    ...     torch.get_num_threads()
    1
    >>> torch.get_num_threads() == before
    True
    """
    before = torch.get_num_threads()
    if n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
