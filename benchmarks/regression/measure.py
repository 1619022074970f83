"""Timing a benchmark against its reference, round by round, and recording the result.

Each round runs the reference loop, then the measured code, so that both see the same machine
conditions; pytest-benchmark times the measured code (its wall-clock table), and this module also
takes the CPU time of both. The ratio the baseline guards is taken on CPU time: offbench runs
every benchmark on one torch thread, so CPU time is the work done, and unlike wall time it does
not grow when other processes take the cores away (on a shared machine every round is preempted
many times). Each side's best round estimates its cost with the least interference, so the ratio
is the ratio of the two minimums.
"""

from __future__ import annotations

import os
import resource
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .metrics import EXTRA_INFO_KEY, Measurement

__all__ = ["cpu_seconds", "Timing", "PairedTiming", "time_against_reference", "record", "load_average"]


def cpu_seconds() -> float:
    """CPU seconds used so far by this process and by its children that have been waited for.

    Children count so that a benchmark of a subprocess (the CLI) is measured the same way as one
    that runs in this process.
    """
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def load_average() -> list[float]:
    """The 1-, 5- and 15-minute load averages, rounded (empty where the OS has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


@dataclass
class Timing:
    """Per-round times of one side of a paired measurement.

    Attributes:
        cpu: CPU seconds of each round.
        wall: wall-clock seconds of each round.
    """

    cpu: list[float] = field(default_factory=list)
    wall: list[float] = field(default_factory=list)

    def run(self, fn: Callable[[], Any]) -> Any:
        """Call ``fn`` once and append its times."""
        cpu, wall = cpu_seconds(), time.perf_counter()
        result = fn()
        self.wall.append(time.perf_counter() - wall)
        self.cpu.append(cpu_seconds() - cpu)
        return result

    @property
    def best_cpu(self) -> float:
        """The least CPU time of a round."""
        return min(self.cpu)

    @property
    def best_wall(self) -> float:
        """The least wall time of a round."""
        return min(self.wall)


@dataclass
class PairedTiming:
    """Interleaved rounds of a reference and of the measured code.

    Attributes:
        reference: times of the reference rounds.
        subject: times of the measured rounds.
        load: load averages before and after.
        result: what the measured code returned in its last round.
    """

    reference: Timing
    subject: Timing
    load: dict[str, list[float]]
    result: Any = None

    def time_ratio(self) -> float:
        """Measured CPU time over reference CPU time (best rounds): lower is faster."""
        return self.subject.best_cpu / self.reference.best_cpu

    def pair_ratios(self) -> list[float]:
        """Measured over reference CPU time of each round, to show the spread."""
        return [s / r for s, r in zip(self.subject.cpu, self.reference.cpu)]

    def detail(self) -> dict[str, Any]:
        """Samples and their spread, for the record."""
        ratios = self.pair_ratios()
        return {
            "rounds": len(self.subject.cpu),
            "subject_cpu_s": [round(x, 4) for x in self.subject.cpu],
            "reference_cpu_s": [round(x, 4) for x in self.reference.cpu],
            "subject_wall_s": [round(x, 4) for x in self.subject.wall],
            "reference_wall_s": [round(x, 4) for x in self.reference.wall],
            "round_time_ratio_median": round(statistics.median(ratios), 4),
            "round_time_ratio_range": [round(min(ratios), 4), round(max(ratios), 4)],
            "wall_time_ratio": round(self.subject.best_wall / self.reference.best_wall, 4),
            "load_average": self.load,
        }


def time_against_reference(
    benchmark: Any,
    subject: Callable[[], Any],
    reference: Callable[[], Any],
    *,
    rounds: int,
    warmup: int = 1,
) -> PairedTiming:
    """Time ``subject`` with pytest-benchmark, running ``reference`` before each of its rounds.

    Args:
        benchmark: pytest-benchmark's fixture.
        subject: the code whose speed is guarded; called ``warmup + rounds`` times.
        reference: the yardstick; called as often, each time just before ``subject``.
        rounds: measured rounds (>= 1).
        warmup: rounds of both run first and not recorded (first-call costs, caches).

    Returns:
        Both sides' times and the load average.
    """
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    for _ in range(warmup):
        reference()
        subject()
    paired = PairedTiming(Timing(), Timing(), {"before": load_average()})

    def setup() -> None:
        paired.reference.run(reference)

    def target() -> Any:
        return paired.subject.run(subject)

    # pytest-benchmark calls setup (untimed), then target (timed), once per round.
    paired.result = benchmark.pedantic(target, setup=setup, rounds=rounds, iterations=1, warmup_rounds=0)
    paired.load["after"] = load_average()
    return paired


def record(benchmark: Any, measurement: Measurement) -> Measurement:
    """Store ``measurement`` in the benchmark's ``extra_info``, where the compare step reads it."""
    benchmark.extra_info[EXTRA_INFO_KEY] = measurement.to_dict()
    return measurement
