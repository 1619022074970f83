"""The one place that sets torch's intra-op threads.

A batched env step, the oracle's dynamic program and offbench's small networks are many small
ops: a second intra-op thread buys nothing and, when the other core is busy, makes every op wait
for a descheduled thread (a2c-lstm trained at about 13,000 frames/s on one thread and 550 on two
here; the oracle took 0.2 s on one thread and 6-16 s on two with the other core loaded). So every
cell runs on ``OFFBENCH_NUM_THREADS`` threads (default 1); use more worker processes to use more
cores.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

import torch

__all__ = ["THREADS_VARIABLE", "cell_thread_count", "torch_threads"]

#: Environment variable that sets torch's intra-op threads per cell (default 1).
THREADS_VARIABLE = "OFFBENCH_NUM_THREADS"


def cell_thread_count() -> int:
    """Threads a cell runs on: ``OFFBENCH_NUM_THREADS`` (a positive integer), else 1.

    Raises:
        ValueError: if the variable is set to something other than a positive integer.
    """
    text = os.environ.get(THREADS_VARIABLE, "").strip()
    if not text:
        return 1
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"{THREADS_VARIABLE} must be a positive integer, got {text!r}") from None
    if value < 1:
        raise ValueError(f"{THREADS_VARIABLE} must be a positive integer, got {text!r}")
    return value


@contextmanager
def torch_threads(count: int | None = None) -> Iterator[int]:
    """Run the block on ``count`` torch threads (default :func:`cell_thread_count`), then restore.

    Yields:
        The thread count in effect.
    """
    count = cell_thread_count() if count is None else int(count)
    before = torch.get_num_threads()
    if count != before:
        torch.set_num_threads(count)
    try:
        yield count
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)
