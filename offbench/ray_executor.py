"""Running cells as Ray tasks, on a local Ray started for the run or on an existing cluster.

Each cell is one task (one CPU) that runs :func:`offbench.pipeline.run_cell` on the node Ray picks
and writes its run directory itself, exactly as a local run does, so the tables are the same and
resume works unchanged. On a cluster the results directory must therefore be a path every node
can see (a shared file system); docs/cluster.md shows the commands. A task that raises, or whose
worker dies, marks its cell failed with the reason and the other tasks go on.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["require_ray", "run_on_ray", "RayUnavailableError"]


class RayUnavailableError(ImportError):
    """Ray is not installed (the message names the extra to install)."""


def require_ray() -> Any:
    """The ``ray`` module.

    Raises:
        RayUnavailableError: if Ray is not installed, naming the extra that installs it.
    """
    try:
        import ray
    except ImportError:
        raise RayUnavailableError(
            "--executor ray needs Ray: install offbench's ray extra (pip install -e \".[ray]\")"
        ) from None
    return ray


def _task(item: Any, out_dir: str, resume: bool) -> Any:
    from offbench.pipeline import CheckedCell, run_cell

    if isinstance(item, CheckedCell):
        return run_cell(item.cell, out_dir, resume=resume, fingerprint=item.fingerprint)
    return run_cell(item, out_dir, resume=resume)


def run_on_ray(
    items: list[Any],
    out: Path,
    *,
    resume: bool,
    on_done: Callable[[Any], None] | None,
    workers: int,
    address: str | None,
    order: list[int] | None = None,
) -> dict[int, Any]:
    """Run cells as Ray tasks and return their outcomes by position.

    Args:
        items: cells or checked cells.
        out: the results directory (visible to every node).
        resume: skip cells already finished and unchanged.
        on_done: called with each outcome as it completes.
        workers: CPUs of the local Ray started when ``address`` is None.
        address: an existing cluster (``"auto"`` or ``"host:port"``), or None.
        order: positions of ``items`` in the order to submit them (default: as given).
    """
    from offbench.pipeline import CellOutcome, CheckedCell

    ray = require_ray()
    started_here = not ray.is_initialized()
    if started_here:
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address is None:
            options["num_cpus"] = max(1, int(workers))
        else:
            options["address"] = address
        ray.init(**options)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_task)
        positions = range(len(items)) if order is None else order
        pending = {remote.remote(items[i], str(out), resume): i for i in positions}
        outcomes: dict[int, Any] = {}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            i = pending.pop(ref)
            try:
                outcomes[i] = ray.get(ref)
            except Exception as exc:  # the task raised, or its worker died
                cell = items[i].cell if isinstance(items[i], CheckedCell) else items[i]
                reason = type(exc).__name__
                if "WorkerCrashed" in reason or "ActorDied" in reason or "NodeDied" in reason:
                    error = f"not finished: its Ray worker died ({reason}); rerun to resume"
                else:
                    lines = str(getattr(exc, "cause", None) or exc).strip().splitlines()
                    error = f"Ray task failed: {lines[-1] if lines else reason}"
                outcomes[i] = CellOutcome(cell, "failed", out / cell.run_id, error=error)
            if on_done:
                on_done(outcomes[i])
        return outcomes
    finally:
        if started_here:
            ray.shutdown()
