"""Timing helpers shared by the speed benchmarks in this folder.

The benchmarks run as scripts (``python benchmarks/bench_speed.py``), so this folder is first on
``sys.path`` and they import it as ``timing``. Wall-clock figures move with the load of a shared
machine, so every benchmark prints the load average beside them (:func:`load_average`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import TypeVar

__all__ = ["best_of", "timed", "load_average", "collect_once"]

T = TypeVar("T")


def best_of(fn: Callable[[], object], repeats: int) -> float:
    """The shortest wall time, in seconds, of ``repeats`` calls of ``fn``.

    The minimum is the run least disturbed by other processes, the usual figure of a speed
    benchmark on a shared machine.

    Raises:
        ValueError: if ``repeats`` is below 1.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    best = float("inf")
    for _ in range(repeats):
        tic = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - tic)
    return best


def timed(fn: Callable[[], T]) -> tuple[T, float, float]:
    """``(result, wall seconds, CPU seconds of this process)`` of one call of ``fn``."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def load_average() -> str:
    """The 1, 5 and 15 minute load averages and the core count, for the lines a benchmark prints."""
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f}, {five:.2f}, {fifteen:.2f} on {os.cpu_count()} cores"


def collect_once(env, policy, frames: int) -> None:
    """One batch of ``frames`` frames of ``policy`` on ``env`` through TorchRL's ``Collector``.

    With the settings of offbench's own collectors that matter for speed (no policy transforms, a
    trusted policy, everything on the CPU), so that the figure is what a collector adds to
    ``env.rollout``.
    """
    from torchrl.collectors import Collector

    collector = Collector(
        env, policy, frames_per_batch=frames, total_frames=frames,
        auto_register_policy_transforms=False, trust_policy=True,
        policy_device="cpu", env_device="cpu", storing_device="cpu",
    )
    next(iter(collector))
    collector.shutdown()
