"""Executors: where the cells of a grid run, behind one interface.

An :class:`Executor` takes the cells of a grid and a *runner* (a module-level function that runs
one cell into the results directory and returns its outcome, :func:`offbench.pipeline.run_item`)
and reports every outcome as it completes. Results never depend on the executor: each cell seeds
everything it uses from its own seed and writes its run directory itself.

* :class:`LocalExecutor`: this process (one worker, with progress bars), or local worker
  processes that start the longest cells first.
* :class:`RayExecutor`: one Ray task (one CPU) per cell, on a local Ray started for the run or on
  an existing cluster (then the results directory must be a path every node can see; see
  docs/cluster.md). Ray is the optional ``ray`` extra, imported only when this executor runs.

Besides every outcome, an executor reports when each cell starts (``on_start``), so that a live
display can show the cells in progress: local workers are given one cell at a time, so a cell
starts when it is handed to a worker; a Ray task says so through a small queue actor.

A worker that dies (killed, or a plugin that exits its process) fails only its own cell, with the
reason; the other cells go on.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Protocol

from offbench.cells import Cell, CellOutcome, CheckedCell, cell_of

__all__ = [
    "Executor",
    "LocalExecutor",
    "RayExecutor",
    "EXECUTORS",
    "make_executor",
    "require_ray",
    "RayUnavailableError",
    "RayConnectionError",
    "check_ray_address",
    "RAY_CONNECT_SECONDS",
    "quiet_torchrl",
]

#: ``runner(item, out_dir, resume, progress)``: runs one cell (or checked cell) and returns its outcome.
Runner = Callable[..., CellOutcome]
#: Called with each outcome as it completes.
OnDone = Callable[[CellOutcome], None]
#: Called with each cell as it starts.
OnStart = Callable[[Cell], None]


class Executor(Protocol):
    """Runs cells and reports each outcome as it completes."""

    def run(
        self,
        items: Sequence[Cell | CheckedCell],
        out: Path,
        runner: Runner,
        *,
        resume: bool,
        order: Sequence[int],
        on_done: OnDone | None = None,
        on_start: OnStart | None = None,
    ) -> dict[int, CellOutcome]:
        """Run every item and return the outcomes by position.

        Args:
            items: the cells (checked ones carry their fingerprint).
            out: the results directory.
            runner: a module-level function (workers import it by name) that runs one item.
            resume: skip cells already finished and unchanged.
            order: positions of ``items`` in the order to start them (where several run at once).
            on_done: called with each outcome as it completes.
            on_start: called with each cell as it starts (in the calling thread, like
                ``on_done``).
        """
        ...


def quiet_torchrl() -> None:
    """Keep TorchRL's INFO lines (e.g. "Initialized LazyTensorStorage") out of a run's output,
    unless the user chose a level with TorchRL's own ``RL_LOGGING_LEVEL``."""
    if "RL_LOGGING_LEVEL" not in os.environ:
        logging.getLogger("torchrl").setLevel(logging.WARNING)


# ---------------------------------------------------------------------------- local
@dataclass
class LocalExecutor:
    """Cells in this process (``workers=1``), or in local worker processes.

    Attributes:
        workers: worker processes; 1 runs every cell here, in the grid's order.
        progress: let training show progress bars (in this process only).
    """

    workers: int = 1
    progress: bool = False

    def run(
        self,
        items: Sequence[Cell | CheckedCell],
        out: Path,
        runner: Runner,
        *,
        resume: bool,
        order: Sequence[int],
        on_done: OnDone | None = None,
        on_start: OnStart | None = None,
    ) -> dict[int, CellOutcome]:
        """See :meth:`Executor.run`."""
        outcomes: dict[int, CellOutcome] = {}
        if self.workers <= 1 or len(items) <= 1:
            for i, item in enumerate(items):
                if on_start:
                    on_start(cell_of(item))
                outcomes[i] = runner(item, out, resume, self.progress)
                if on_done:
                    on_done(outcomes[i])
            return outcomes
        pool = ProcessPoolExecutor(
            max_workers=self.workers, mp_context=get_context("spawn"), initializer=_worker_start,
            initargs=(os.getpid(),),
        )
        waiting = list(order)
        running: dict[Future, int] = {}

        def died(i: int, exc: BaseException) -> CellOutcome:
            cell = cell_of(items[i])
            return CellOutcome(cell, "failed", out / cell.run_id,
                               error=f"not finished: a worker process died ({type(exc).__name__}); rerun to resume")

        def hand_out(finished: list[CellOutcome]) -> None:
            # One cell per worker at a time (in ``order``), so the cells in progress are known. The
            # workers get their next cells first; then the cells that finished are reported, then
            # the ones that started.
            started = []
            while waiting and len(running) < self.workers:
                i = waiting.pop(0)
                try:
                    running[pool.submit(runner, items[i], str(out), resume)] = i
                except BrokenProcessPool as exc:  # a worker died: the pool takes no more cells
                    outcomes[i] = died(i, exc)
                    finished.append(outcomes[i])
                    continue
                started.append(i)
            for outcome in finished:
                if on_done:
                    on_done(outcome)
            for i in started:
                if on_start:
                    on_start(cell_of(items[i]))

        try:
            hand_out([])
            while running:
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                finished = []
                for future in done:
                    i = running.pop(future)
                    try:
                        outcomes[i] = future.result()
                    except Exception as exc:  # a worker that died (e.g. killed) takes its cells with it
                        outcomes[i] = died(i, exc)
                    finished.append(outcomes[i])
                hand_out(finished)
        except BaseException:  # KeyboardInterrupt, SystemExit from SIGTERM, a failing callback
            _stop_pool(pool)
            raise
        pool.shutdown(wait=True)
        return outcomes


def _worker_start(parent: int) -> None:
    """Initialiser of local worker processes: end the worker when the run that started it is gone.

    A run stopped by SIGKILL or SIGTERM cannot tell its pool to stop, and a worker would go on
    training (minutes of CPU) for nobody. A daemon thread checks every second that the worker's
    parent is still the run, and exits the worker otherwise. Finished cells are already published;
    the cell in progress stays in staging and is rerun by the next run.
    """
    quiet_torchrl()

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(143)

    threading.Thread(target=watch, name="offbench-parent-watch", daemon=True).start()


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a pool now (the run was interrupted): cancel queued cells, end running workers."""
    processes = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(timeout=10)


# ------------------------------------------------------------------------------ ray
class RayUnavailableError(ImportError):
    """Ray is not installed (the message names the extra to install)."""


def require_ray() -> Any:
    """The ``ray`` module.

    Raises:
        RayUnavailableError: if Ray is not installed, naming the extra that installs it.
    """
    try:
        # Imported here: Ray is an optional extra, needed only by the Ray executor.
        import ray
    except ImportError:
        raise RayUnavailableError(
            "--executor ray needs Ray: install offbench's ray extra (pip install -e \".[ray]\")"
        ) from None
    return ray


class RayConnectionError(ConnectionError):
    """No Ray cluster answers at the address given (the message names it and how long offbench waited)."""


#: How long offbench waits for a Ray cluster's address to accept a connection before it gives up
#: (Ray itself retries for minutes, silently). ``OFFBENCH_RAY_CONNECT_SECONDS`` overrides it.
RAY_CONNECT_SECONDS = 30.0


def _connect_seconds() -> float:
    text = os.environ.get("OFFBENCH_RAY_CONNECT_SECONDS", "").strip()
    try:
        value = float(text) if text else RAY_CONNECT_SECONDS
    except ValueError:
        value = RAY_CONNECT_SECONDS
    return value if 0 < value < float("inf") else RAY_CONNECT_SECONDS


def _host_and_port(address: str) -> tuple[str, int]:
    """``host:port`` (or ``ray://host:port``, ``[v6]:port``) split, or a one-line ValueError."""
    text = address.strip()
    for scheme in ("ray://", "http://", "https://"):
        if text.startswith(scheme):
            text = text[len(scheme):]
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isascii() or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--address must be auto or HOST:PORT (e.g. 10.0.0.5:6379), got {address!r}")
    return host, int(port)


def check_ray_address(address: str | None, timeout: float | None = None) -> None:
    """Wait until a Ray cluster's address accepts a connection, at most ``timeout`` seconds.

    ``ray.init(address=...)`` retries an address where nothing listens for minutes and says
    nothing offbench can show; this check asks the address itself first (a TCP connection, no
    Ray), every second, and gives up in one line. ``None`` and ``"auto"`` (Ray finds its own
    cluster, and says at once when there is none) are not checked.

    Args:
        address: what ``--address`` gave.
        timeout: seconds to wait (default :data:`RAY_CONNECT_SECONDS`, or
            ``OFFBENCH_RAY_CONNECT_SECONDS`` from the environment).

    Raises:
        ValueError: for an address that is not ``auto`` or ``HOST:PORT``.
        RayConnectionError: if nothing accepted a connection within ``timeout`` seconds.
    """
    if address is None or address.strip().lower() == "auto":
        return
    host, port = _host_and_port(address)
    wait = _connect_seconds() if timeout is None else float(timeout)
    deadline = time.monotonic() + wait
    reason = "no answer"
    while True:
        left = deadline - time.monotonic()
        try:
            with socket.create_connection((host, port), timeout=max(0.1, min(2.0, left))):
                return
        except OSError as exc:
            reason = exc.strerror or type(exc).__name__
        left = deadline - time.monotonic()
        if left <= 0:
            break
        time.sleep(min(1.0, left))
    raise RayConnectionError(
        f"no Ray cluster answers at {host}:{port} ({reason}, for {wait:g} s); start one there with "
        f"`ray start --head --port {port}`, or leave out --address to start a local Ray"
    )


@dataclass
class RayExecutor:
    """Every cell as a Ray task (one CPU), on a local Ray started for the run or on a cluster.

    Attributes:
        workers: CPUs of the local Ray started when ``address`` is None.
        address: an existing cluster (``"auto"`` finds the one ``ray start --head`` started, or
            ``"host:port"``); None starts a local Ray for the run.
    """

    workers: int = 1
    address: str | None = None

    def run(
        self,
        items: Sequence[Cell | CheckedCell],
        out: Path,
        runner: Runner,
        *,
        resume: bool,
        order: Sequence[int],
        on_done: OnDone | None = None,
        on_start: OnStart | None = None,
    ) -> dict[int, CellOutcome]:
        """See :meth:`Executor.run`."""
        ray = require_ray()
        started_here = not ray.is_initialized()
        if started_here and self.address is not None:
            check_ray_address(self.address)
        if started_here:
            options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if self.address is None:
                options["num_cpus"] = max(1, int(self.workers))
            else:
                options["address"] = self.address
            ray.init(**options)
        try:
            notices = _start_notices() if on_start else None
            remote = ray.remote(num_cpus=1, max_retries=0)(_announce_and_run)
            pending = {remote.remote(runner, notices, i, items[i], str(out), resume): i for i in order}
            outcomes: dict[int, CellOutcome] = {}
            announced: set[int] = set()

            def announce() -> None:
                for i in _drain(notices):
                    if i not in announced and i not in outcomes:
                        announced.add(i)
                        on_start(cell_of(items[i]))

            while pending:
                # Wake up now and then to pass on the tasks that started.
                done, _ = ray.wait(list(pending), num_returns=1, timeout=0.5 if notices is not None else None)
                if done:
                    ref = done[0]
                    i = pending.pop(ref)
                    try:
                        outcomes[i] = ray.get(ref)
                    except Exception as exc:  # the task raised, or its worker died
                        cell = cell_of(items[i])
                        outcomes[i] = CellOutcome(cell, "failed", out / cell.run_id, error=_ray_error(exc))
                    if on_start and i not in announced:  # finished before its notice was read
                        announced.add(i)
                        on_start(cell_of(items[i]))
                    if on_done:
                        on_done(outcomes[i])
                if notices is not None:
                    announce()
            return outcomes
        finally:
            if started_here:
                ray.shutdown()


def _announce_and_run(runner: Runner, notices: Any, i: int, item: Cell | CheckedCell, out: str, resume: bool) -> CellOutcome:
    """A Ray task: say that cell ``i`` started (a notice lost is only a display's loss), then run it."""
    if notices is not None:
        try:
            notices.put_nowait(i)
        except Exception:  # the cell must run whatever happens to its notice
            pass
    return runner(item, out, resume)


def _start_notices() -> Any:
    """A queue actor (no CPU of its own) that Ray tasks put their position in when they start,
    or None if it cannot be made (the run goes on without start notices)."""
    try:
        from ray.util.queue import Queue

        return Queue(actor_options={"num_cpus": 0})
    except Exception:  # a display aid, never a reason to fail a run
        return None


def _drain(notices: Any) -> list[int]:
    """The positions put in the notice queue since it was last drained."""
    if notices is None:
        return []
    try:
        size = notices.qsize()
        return list(notices.get_nowait_batch(size)) if size else []
    except Exception:  # the queue actor died: no more notices
        return []


def _ray_error(exc: BaseException) -> str:
    """The one-line error of a Ray task that raised or whose worker died."""
    reason = type(exc).__name__
    if "WorkerCrashed" in reason or "ActorDied" in reason or "NodeDied" in reason:
        return f"not finished: its Ray worker died ({reason}); rerun to resume"
    # A task error's text is the remote traceback: its last line names the exception.
    lines = str(getattr(exc, "cause", None) or exc).strip().splitlines()
    return f"Ray task failed: {lines[-1] if lines else reason}"


# ------------------------------------------------------------------------ choosing
#: Where cells run: this process or local worker processes ("local"), or Ray tasks ("ray").
EXECUTORS = ("local", "ray")


def make_executor(name: str, *, workers: int = 1, address: str | None = None, progress: bool = False) -> Executor:
    """The executor called ``name`` (one of :data:`EXECUTORS`).

    Raises:
        ValueError: for an unknown name.
    """
    if name == "local":
        return LocalExecutor(workers=workers, progress=progress)
    if name == "ray":
        return RayExecutor(workers=workers, address=address)
    raise ValueError(f"unknown executor {name!r}; choose one of {', '.join(EXECUTORS)}")
