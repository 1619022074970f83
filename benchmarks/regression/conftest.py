"""Settings of the regression benchmarks: one torch thread per process, as every offbench cell.

The benchmarks need pytest-benchmark (in the ``test`` extra). They live outside ``tests/`` and
``testpaths`` names only ``tests``, so a plain ``python -m pytest`` never collects them; run them
by path (see docs/ci.md).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from offbench.threads import torch_threads


@pytest.fixture(scope="session", autouse=True)
def one_cell_thread_count() -> Iterator[int]:
    """Run every benchmark on the thread count offbench gives a cell (``OFFBENCH_NUM_THREADS``)."""
    with torch_threads() as count:
        yield count
