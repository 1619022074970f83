"""What ``offbench run`` shows while it runs: the header's training budgets, live progress, a line per cell.

:class:`RunProgress` is given the checked cells of a run and told when each one starts and
finishes (the ``on_start`` and ``on_done`` of :func:`offbench.api.execute`). On a terminal it keeps
a live display from the first second: cells done / total, the elapsed time, an estimate of the time
left, and the cells in progress with their elapsed time. Elsewhere (a pipe, a log file, CI) it
prints one line per finished cell with the count, ``[12/84] <run id>: done in 45.2 s``, and the
time left. A cell skipped because its finished result is unchanged counts as done at once.

The time left comes from :class:`CellTimes`. Each cell's expected wall time starts as
:func:`offbench.checking.estimate_seconds` of its resolved config and is refined from the cells
that finished, policy by policy (on the same env when one finished there): a learner from its
measured training frames per second (run.json's ``train``) and its time outside training, any other
policy from its mean wall time per cell. A policy none of whose cells finished yet keeps its first
estimate, scaled by how the finished cells of its kind compared with theirs. The cells left are
then laid out on the workers, longest first as the executors start them.
"""

from __future__ import annotations

import heapq
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.progress_bar import ProgressBar
from rich.table import Table

from offbench.building import resolve_algo_config
from offbench.cells import Cell, CellOutcome, CheckedCell, cell_of
from offbench.checking import estimate_seconds
from offbench.fleets import get_algo_entry
from offbench.results import read_run
from offbench.schema import RUN_FILE
from offbench.sharing import plan_sharing

__all__ = ["RunProgress", "CellTimes", "time_left", "duration", "budget_lines"]

#: Rows of cells in progress the live display shows (the rest are counted).
SHOWN_RUNNING = 10


# ------------------------------------------------------------------------- estimates
#: What a copy of a seed-invariant cell is expected to take (it writes one table).
COPY_SECONDS = 0.5


@dataclass(frozen=True)
class _Expected:
    algo: str
    env_id: str
    learns: bool
    frames: float | None
    time_limit: float | None
    prior: float


@dataclass(frozen=True)
class _Measured:
    algo: str
    env_id: str
    learns: bool
    seconds: float
    prior: float
    train_frames: float | None
    train_seconds: float | None


def _expected(item: Cell | CheckedCell) -> _Expected:
    cell = cell_of(item)
    try:
        entry = get_algo_entry(cell.env_id, cell.algo)
        if isinstance(item, CheckedCell):
            config = dict(item.fingerprint.get("algo_config") or {})
        else:
            config = resolve_algo_config(entry, cell.algo_options, cell.env_id)
        prior, learns = estimate_seconds(entry, config), bool(entry.learns)
    except Exception:  # an unknown id or a bad option fails in its cell, at once
        return _Expected(cell.algo, cell.env_id, False, None, None, 5.0)
    frames = _number(config.get("frames")) if learns else None
    limit = _number(config.get("time_limit")) if learns else None
    return _Expected(cell.algo, cell.env_id, learns, frames, limit, prior)


def _number(value: Any) -> float | None:
    """A finite positive number, else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) and value > 0 else None


class CellTimes:
    """The expected wall time of every cell of a run, refined as cells finish.

    Args:
        items: the run's cells (checked cells carry their resolved algorithm config).
        share_seeds: whether the run copies seed-invariant cells (copies take no time).
    """

    def __init__(self, items: Sequence[Cell | CheckedCell], *, share_seeds: bool = True) -> None:
        self._cells = {cell_of(item).run_id: _expected(item) for item in items}
        # A seed-invariant policy's other seeds copy its first one's table (offbench.sharing).
        self._copies = {cell_of(items[i]).run_id for i in plan_sharing(items)} if share_seeds else set()
        self._measured: list[_Measured] = []

    @property
    def measured(self) -> bool:
        """Whether any finished cell refined the estimates yet."""
        return bool(self._measured)

    def prior(self, run_id: str) -> float:
        """The first estimate of a cell (what the executors order cells by)."""
        return COPY_SECONDS if run_id in self._copies else self._cells[run_id].prior

    def finished(self, run_id: str, seconds: float, run: dict[str, Any] | None) -> None:
        """Learn from a cell that ran to the end in ``seconds`` (``run`` is its run.json, if read)."""
        cell = self._cells.get(run_id)
        if cell is None or not (seconds > 0) or run_id in self._copies:
            return
        train = (run or {}).get("train")
        train = train if isinstance(train, dict) else {}
        frames, train_seconds = _number(train.get("frames")), _number(train.get("seconds"))
        self._measured.append(_Measured(cell.algo, cell.env_id, cell.learns, float(seconds), cell.prior,
                                        frames, train_seconds))

    def seconds(self, run_id: str) -> float:
        """The expected wall time of a cell, from what finished so far."""
        if run_id in self._copies:
            return COPY_SECONDS
        cell = self._cells[run_id]
        same = [m for m in self._measured if m.algo == cell.algo]
        near = [m for m in same if m.env_id == cell.env_id] or same
        if cell.learns and cell.frames is not None:
            trained = [m for m in near if m.train_frames and m.train_seconds]
            if trained:
                fps = sum(m.train_frames for m in trained) / sum(m.train_seconds for m in trained)
                outside = sum(max(0.0, m.seconds - m.train_seconds) for m in trained) / len(trained)
                training = cell.frames / fps
                if cell.time_limit is not None:
                    training = min(training, cell.time_limit)
                return outside + training
        if near:
            return sum(m.seconds for m in near) / len(near)
        # A policy not measured yet: its first estimate, scaled by how this machine compares with
        # the estimates. Learners' training speed measures the machine; a heuristic's first
        # estimate can be far off for one policy (a long fit before it plays), so heuristics are
        # scaled by the learners when any finished, else by the middle policy of those measured.
        learners = [m for m in self._measured if m.learns]
        if learners:
            return cell.prior * sum(m.seconds for m in learners) / sum(m.prior for m in learners)
        if self._measured:
            ratios = sorted(m.seconds / m.prior for m in self._measured if m.prior > 0)
            return cell.prior * (ratios[len(ratios) // 2] if ratios else 1.0)
        return cell.prior


def time_left(running: Sequence[float], waiting: Sequence[float], workers: int) -> float:
    """Seconds until the last cell ends: ``running`` are the seconds left of the cells in progress,
    ``waiting`` the expected seconds of the cells not started, in the order they start; each
    starts on the first of ``workers`` to be free."""
    free = [max(0.0, s) for s in running]
    free += [0.0] * max(0, max(1, workers) - len(free))
    heapq.heapify(free)
    for seconds in waiting:
        heapq.heappush(free, heapq.heappop(free) + max(0.0, seconds))
    return max(free) if (running or waiting) else 0.0


def duration(seconds: float) -> str:
    """``45 s``, ``7 min``, ``2.5 h``: a rough duration."""
    seconds = max(0.0, seconds)
    if seconds < 90:
        return f"{max(1, round(seconds))} s"
    if seconds < 7200:
        return f"{round(seconds / 60)} min"
    return f"{seconds / 3600:.1f} h"


def _clock(seconds: float) -> str:
    seconds = int(max(0.0, seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


# ---------------------------------------------------------------------------- display
class RunProgress:
    """Live progress of a run (a terminal), or a line per finished cell (anything else).

    Use as a context manager around the run, and pass :meth:`start` and :meth:`done` as the
    run's ``on_start`` and ``on_done``. Both are safe to call from any thread.

    Args:
        console: where to show it.
        items: the run's cells.
        workers: how many cells run at once (a cluster that runs more is noticed).
        live: keep a live display (default: when the console is a terminal).
        quiet: show nothing but the lines of failed cells.
        clock: the time source (seconds).
        share_seeds: whether the run copies seed-invariant cells (:mod:`offbench.sharing`).
    """

    def __init__(
        self,
        console: Console,
        items: Sequence[Cell | CheckedCell],
        *,
        workers: int = 1,
        live: bool | None = None,
        quiet: bool = False,
        clock: Callable[[], float] = time.monotonic,
        share_seeds: bool = True,
    ) -> None:
        self.console = console
        self.total = len(items)
        self.times = CellTimes(items, share_seeds=share_seeds)
        ids = [cell_of(item).run_id for item in items]
        # The executors start the longest expected cells first (offbench.checking.dispatch_order).
        self._order = sorted(ids, key=lambda run_id: -self.times.prior(run_id))
        self._workers = max(1, int(workers))
        self._quiet = quiet
        self._clock = clock
        self._lock = threading.Lock()
        self._started: dict[str, float] = {}
        self._finished: set[str] = set()
        self._peak = 0
        self._announced = False
        self._t0 = clock()
        self.live = (console.is_terminal if live is None else live) and not quiet
        self._live = (Live(get_renderable=self.__rich__, console=console, refresh_per_second=2, transient=True)
                      if self.live else None)

    def __enter__(self) -> RunProgress:
        self._t0 = self._clock()
        if self._live is not None:
            self._live.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._live is not None:
            self._live.stop()

    @property
    def elapsed(self) -> float:
        """Seconds since the run started."""
        return self._clock() - self._t0

    def start(self, cell: Cell) -> None:
        """A cell started."""
        with self._lock:
            if cell.run_id in self._finished:
                return
            self._started.setdefault(cell.run_id, self._clock())
            self._peak = max(self._peak, len(self._started))
            first, self._announced = not self._announced, True
        if first and not self.live and not self._quiet:
            self.console.print(f"{self._count()} cells to run, {self._left_text()}", markup=False, highlight=False,
                               soft_wrap=True)

    def done(self, outcome: CellOutcome) -> None:
        """A cell finished (or was skipped, or failed): count it and print its line."""
        run_id = outcome.cell.run_id
        run = read_run(outcome.run_dir) if outcome.status == "ok" else None
        with self._lock:
            self._started.pop(run_id, None)
            self._finished.add(run_id)
            if outcome.status == "ok":
                self.times.finished(run_id, outcome.seconds, run)
            count = f"[{len(self._finished)}/{self.total}]"
        if self._quiet and outcome.status != "failed":
            return
        line = f"{count} {run_id}: {_outcome_text(outcome)}"
        if not self.live and outcome.status != "skipped":
            left = self._left_text()
            line += f"  ({_clock(self.elapsed)} elapsed" + (f", {left})" if left else ")")
        self.console.print(line, markup=False, highlight=False, soft_wrap=True)

    # ------------------------------------------------------------------ what is shown
    def _count(self) -> int:
        return self.total - len(self._finished)

    def _left(self) -> float | None:
        """Seconds left, or None when every cell finished."""
        now = self._clock()
        with self._lock:
            if len(self._finished) >= self.total:
                return None
            running = [self.times.seconds(r) - (now - t) for r, t in self._started.items()]
            waiting = [self.times.seconds(r) for r in self._order
                       if r not in self._finished and r not in self._started]
            workers = max(self._workers, self._peak)
        return time_left(running, waiting, workers)

    def _left_text(self, short: bool = False) -> str:
        left = self._left()
        if left is None:
            return ""
        text = f"about {duration(left)} left"
        if self.times.measured:
            return text
        return text + (" (first guess)" if short else " (a first guess, refined as cells finish)")

    def __rich__(self) -> Group:
        """What the live display shows now (a rich renderable: ``console.print(progress)``)."""
        now = self._clock()
        left = self._left_text(short=True)
        with self._lock:
            done = len(self._finished)
            running = sorted(self._started.items(), key=lambda kv: kv[1])
            expected = {r: self.times.seconds(r) for r, _ in running}
        head = Table.grid(padding=(0, 1))
        head.add_row("cells", ProgressBar(total=max(1, self.total), completed=done, width=30),
                     f"{done}/{self.total}", f"{_clock(now - self._t0)} elapsed", left)
        rows = Table.grid(padding=(0, 2))
        for run_id, started in running[:SHOWN_RUNNING]:
            remaining = expected[run_id] - (now - started)
            rows.add_row(f"  {run_id}", _clock(now - started),
                         f"about {duration(remaining)} left" if remaining >= 0 else "longer than expected")
        if len(running) > SHOWN_RUNNING:
            rows.add_row(f"  ... and {len(running) - SHOWN_RUNNING} more in progress", "", "")
        return Group(head, rows)


def _outcome_text(outcome: CellOutcome) -> str:
    if outcome.status == "skipped":
        return "skipped (finished before)"
    if outcome.status == "ok":
        if outcome.shared_from:
            return f"copied from {outcome.shared_from} (its results do not depend on the seed)"
        return f"done in {outcome.seconds:.1f} s" + (f" (rerun: {outcome.note})" if outcome.note else "")
    where = f" (see {RUN_FILE})" if (outcome.run_dir / RUN_FILE).exists() and not outcome.kept_previous else ""
    return f"FAILED{where}: {outcome.error}" + (f"; {outcome.note}" if outcome.note else "")


# ----------------------------------------------------------------------------- header
def _value(value: Any) -> str:
    """``value`` with thousands separators when it is a number (``none`` for no limit)."""
    if value is None:
        return "none"
    return f"{value:,}" if isinstance(value, (int, float)) and not isinstance(value, bool) else str(value)


def budget_lines(grid: Any, learners: list[str]) -> list[str]:
    """The run header's lines on the learners' training budget: what the budget is, then one
    line per learner with its frames (a learner's own ``frames`` or ``time_limit`` option, which
    wins over the grid's budget, is named on its line), so no line breaks inside the list."""
    extra = "".join(f"; {k}={_value(v)}" for k, v in sorted(grid.train.items()) if k != "frames" or grid.budget != "quick")
    if grid.budget == "quick":
        head = (f"the QUICK budget{extra} (for each one's full budget drop --quick, or run "
                "benchmarks/grids/full.toml)")
    elif grid.train:
        head = f"a custom budget ({extra.removeprefix('; ')}; the rest their defaults)"
    else:
        head = ("their full default budgets (algorithms/configs/<algo>.toml; --quick trains each for its quick "
                "budget, about a minute)")
    lines = [f"learning algorithms train with {head}:"]
    width = max(len(a) for a in learners)
    for algo in learners:
        frames = sorted({_frames(grid, algo, env_id) for env_id in grid.envs if algo in grid.algo_ids(env_id)}, key=str)
        text = " or ".join(f"{_value(f)} frames" if f is not None else "frames unknown" for f in frames)
        own = [f"{algo}.{k}={_value(grid.algo_options[algo][k])}" for k in ("frames", "time_limit")
               if k in grid.algo_options.get(algo, {})]
        lines.append(f"  {algo:<{width}}  {text}" + (f" ({', '.join(own)} from the algorithm options)" if own else ""))
    return lines


def _frames(grid: Any, algo: str, env_id: str) -> Any:
    """The frames ``algo`` trains on ``env_id`` in this grid (its resolved config)."""
    try:
        return resolve_algo_config(get_algo_entry(env_id, algo), grid.cell_algo_options(algo, env_id),
                                   env_id).get("frames")
    except Exception:  # a bad option is reported by the check of the grid, not here
        return grid.cell_algo_options(algo).get("frames")
