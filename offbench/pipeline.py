"""The one pipeline: build env and policy from the registries, train if it learns, evaluate.

:func:`run_cell` runs one cell (env, algorithm, seed, options) into its own run directory;
:func:`run_grid` runs many through an executor (this process, local worker processes or Ray);
:func:`reevaluate` plays a finished run's policy again from what it saved.

A cell is resumed by content (:mod:`offbench.resume`): a finished cell whose fingerprint
(:func:`offbench.checking.check_cells`) and table are unchanged is skipped. A cell runs in a
staging directory and replaces its run directory only when it finished (:mod:`offbench.staging`),
so a rerun never replaces an ``ok`` result with a failed one: the failure is recorded beside the
old result (``last_failure.json``) and the old result stays.

The cell model, checking, resume, staging and executors live in modules of their own; their names
stay importable from here.
"""

from __future__ import annotations

import shutil
import time
import traceback
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import pandas as pd

from offbench.atomic import atomic_write_json
from offbench.building import resolve_algo_config
from offbench.cells import Cell, CellOutcome, CheckedCell, cell_from_run, cell_of, run_header
from offbench.checking import LARGE, GridTooLargeError, cell_fingerprint, check_cells, dispatch_order
from offbench.context import build_context, build_policy, episodes_table
from offbench.contract import AlgoEntry
from offbench.errors import one_line
from offbench.executors import EXECUTORS, make_executor, quiet_torchrl
from offbench.fleet_eval import build_fleet_policy, fleet_context, fleet_episodes_table
from offbench.fleets import get_algo_entry, is_fleet
from offbench.grid import quick_train
from offbench.results import atomic_write_parquet, file_sha256, read_run
from offbench.resume import verify_episodes, why_stale
from offbench.schema import EPISODES_FILE, FAILURE_FILE, RUN_FILE
from offbench.sharing import plan_sharing, write_copy
from offbench.staging import publish, staging_dir, sweep_staging
from offbench.threads import torch_threads

__all__ = [
    "run_cell",
    "run_item",
    "run_grid",
    "reevaluate",
    # Importable from here too; defined in offbench.cells, .checking, .resume, .executors.
    "Cell",
    "CellOutcome",
    "CheckedCell",
    "GridTooLargeError",
    "LARGE",
    "FAILURE_FILE",
    "EXECUTORS",
    "check_cells",
    "cell_fingerprint",
    "cell_from_run",
    "dispatch_order",
    "resolve_algo_config",
    "verify_episodes",
    "quiet_torchrl",
]


# ----------------------------------------------------------------------------- running
def run_cell(
    cell: Cell,
    out_dir: str | Path,
    *,
    resume: bool = True,
    progress: bool = False,
    fingerprint: dict[str, Any] | None = None,
) -> CellOutcome:
    """Run one cell into ``out_dir/<run_id>``.

    The cell runs in a staging directory under ``out_dir/.staging`` that replaces the run
    directory only when the cell finished; ``run.json`` is written last. With ``resume``, a cell
    whose finished result is unchanged (see :mod:`offbench.resume`) is skipped.

    Args:
        cell: the cell.
        out_dir: the results directory.
        resume: skip an unchanged finished result.
        progress: let training show a progress bar.
        fingerprint: the cell's fingerprint from :func:`check_cells` (computed here if None).

    Returns:
        The outcome; errors are caught, recorded and returned, never raised.
    """
    with torch_threads():
        return _run_cell(cell, Path(out_dir), resume=resume, progress=progress, fingerprint=fingerprint)


def run_item(item: Cell | CheckedCell, out_dir: str | Path, resume: bool, progress: bool = False) -> CellOutcome:
    """:func:`run_cell` of a cell or of a checked cell (with its fingerprint): what executors run."""
    fingerprint = item.fingerprint if isinstance(item, CheckedCell) else None
    return run_cell(cell_of(item), out_dir, resume=resume, progress=progress, fingerprint=fingerprint)


def _run_cell(cell: Cell, out_dir: Path, *, resume: bool, progress: bool, fingerprint: dict[str, Any] | None) -> CellOutcome:
    started = time.time()
    run_dir = out_dir / cell.run_id
    previous = read_run(run_dir)
    if fingerprint is None:
        try:
            fingerprint = check_cells([cell], allow_large=True)[0].fingerprint
        except Exception as exc:  # an invalid cell fails like any other, with its reason
            return _record_failure(cell, run_dir, previous, exc, started, None, {}, note=None)
    note = why_stale(previous, fingerprint, run_dir, cell)
    if resume and note is None:
        return CellOutcome(cell, "skipped", run_dir)
    if note == "new":
        note = None
    elif not resume and note is None:
        note = "--no-resume"

    staging = staging_dir(out_dir, cell.run_id)
    timings: dict[str, float] = {}
    record: dict[str, Any] = run_header(cell, fingerprint, started)
    try:
        entry = get_algo_entry(cell.env_id, cell.algo)
        algo_config = resolve_algo_config(entry, cell.algo_options, cell.env_id)
        record["algo_config"] = algo_config
        fleet = is_fleet(cell.env_id)
        tic = time.perf_counter()
        ctx = (fleet_context if fleet else build_context)(cell, entry, algo_config, progress)
        policy = (build_fleet_policy if fleet else build_policy)(cell, entry, ctx)
        timings["build_s"] = time.perf_counter() - tic
        if entry.train is not None:
            record["train_budget"] = _train_budget(entry, cell, algo_config)
            tic = time.perf_counter()
            record["train"] = entry.train(ctx, policy, staging)
            timings["train_s"] = time.perf_counter() - tic
        tic = time.perf_counter()
        episodes = (fleet_episodes_table if fleet else episodes_table)(cell, entry, ctx, policy)
        timings["eval_s"] = time.perf_counter() - tic
        atomic_write_parquet(staging / EPISODES_FILE, episodes)
        record["episodes_sha256"] = file_sha256(staging / EPISODES_FILE)
        record["episodes"] = len(episodes)
        record["env"] = ctx.env.describe() if hasattr(ctx.env, "describe") else {}
        record["policy"] = _policy_notes(policy)
        record["status"] = "ok"
        record["timings"] = {**timings, "total_s": time.time() - started}
        atomic_write_json(staging / RUN_FILE, record)
        publish(staging, run_dir)
    except Exception as exc:  # a failed cell must not stop the grid: record and move on
        return _record_failure(cell, run_dir, previous, exc, started, staging, record, note=note, timings=timings)
    return CellOutcome(cell, "ok", run_dir, time.time() - started, note=note)


def _record_failure(
    cell: Cell,
    run_dir: Path,
    previous: dict[str, Any] | None,
    exc: BaseException,
    started: float,
    staging: Path | None,
    record: dict[str, Any],
    *,
    note: str | None,
    timings: dict[str, float] | None = None,
) -> CellOutcome:
    error = one_line(exc)
    record = {
        **record,
        "run_id": cell.run_id,
        "config": cell.config(),
        "status": "failed",
        "error": error,
        "traceback": traceback.format_exc(),
        "timings": {**(timings or {}), "total_s": time.time() - started},
    }
    if previous is not None and previous.get("status") == "ok":
        # Never replace a finished result with a failure: record it beside the result.
        try:
            atomic_write_json(run_dir / FAILURE_FILE, record)
        finally:
            if staging is not None:
                shutil.rmtree(staging, ignore_errors=True)
        kept = "the previous result is kept"
        return CellOutcome(cell, "failed", run_dir, time.time() - started, error, note=kept, kept_previous=True)
    try:
        target = staging if staging is not None else run_dir
        target.mkdir(parents=True, exist_ok=True)
        atomic_write_json(target / RUN_FILE, record)
        if staging is not None:
            publish(staging, run_dir)
    except OSError:
        pass  # the outcome still carries the error
    return CellOutcome(cell, "failed", run_dir, time.time() - started, error, note=note)


def _train_budget(entry: AlgoEntry, cell: Cell, config: dict[str, Any]) -> dict[str, Any]:
    """The training budget a learner uses and its name: the default, the quick one, or custom."""
    given = {k: cell.algo_options[k] for k in ("frames", "time_limit") if k in cell.algo_options}
    if not given:
        name = "default"
    elif given == quick_train(entry):
        name = "quick"
    else:
        name = "custom"
    return {"name": name, "frames": config.get("frames"), "time_limit": config.get("time_limit")}


def _policy_notes(policy: Any) -> dict[str, Any]:
    notes = {"class": type(policy).__qualname__}
    tuning = getattr(policy, "tuning", None)
    if tuning is not None:
        notes["tuning"] = tuning
    return notes


# ----------------------------------------------------------------------------- re-evaluation
def reevaluate(run_dir: str | Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Evaluate a finished run again from what it saved, without training.

    A learned policy is rebuilt from the run's resolved config and its saved weights (through its
    entry's ``load`` hook); a fixed policy is rebuilt as the run built it.

    Returns:
        ``(new, stored)``: the episodes table just computed and the one the run stored.

    Raises:
        ValueError: if the directory holds no finished run, or its weights are missing, truncated,
            tampered with or do not fit the policy.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"{run_dir} is not a run directory")
    run = read_run(run_dir)
    if run is None:
        raise ValueError(f"{run_dir} has no readable {RUN_FILE}")
    if run.get("status") != "ok" or not (run_dir / EPISODES_FILE).exists():
        raise ValueError(f"{run_dir} is not a finished run (status {run.get('status')!r})")
    cell = cell_from_run(run)
    entry = get_algo_entry(cell.env_id, cell.algo)
    if not isinstance(run.get("algo_config"), dict):
        raise ValueError(f"{run_dir}/{RUN_FILE} has no algo_config")
    fleet = is_fleet(cell.env_id)
    ctx = (fleet_context if fleet else build_context)(cell, entry, dict(run["algo_config"]), progress=False)
    with torch_threads():
        policy = (build_fleet_policy if fleet else build_policy)(cell, entry, ctx)
        if entry.learns:
            if entry.load is None:
                raise ValueError(f"{cell.algo} does not say how to load its weights (AlgoEntry.load)")
            try:
                entry.load(policy, run_dir)
            except ValueError:
                raise
            except Exception as exc:  # torch.load and load_state_dict raise many types
                raise ValueError(f"{run_dir}: the saved weights cannot be loaded ({one_line(exc)})") from None
        new = (fleet_episodes_table if fleet else episodes_table)(cell, entry, ctx, policy)
    try:
        stored = pd.read_parquet(run_dir / EPISODES_FILE)
    except Exception as exc:
        raise ValueError(f"{run_dir}/{EPISODES_FILE} cannot be read ({one_line(exc)})") from None
    return new, stored


# ----------------------------------------------------------------------------- grids
def run_grid(
    cells: Iterable[Cell | CheckedCell],
    out_dir: str | Path,
    *,
    workers: int = 1,
    resume: bool = True,
    on_done: Callable[[CellOutcome], None] | None = None,
    progress: bool = False,
    executor: str = "local",
    address: str | None = None,
    on_start: Callable[[Cell], None] | None = None,
    share_seeds: bool = True,
) -> list[CellOutcome]:
    """Run every cell: in this process, in local worker processes, or as Ray tasks.

    Results do not depend on ``workers`` or the executor: each cell seeds everything it uses from
    its own seed, and writes its run directory itself. With ``resume``, a checked cell whose
    finished result is unchanged is reported skipped at once, before any cell is started, and
    is given to no worker (a worker would skip it the same way).

    Args:
        cells: the cells, ideally checked with :func:`check_cells` (unchecked cells are checked
            one by one as they run, and fail with their reason).
        out_dir: the results directory (with Ray on a cluster: a path every node can see).
        workers: local worker processes (``"local"``), or the CPUs of the Ray cluster started
            for the run (``"ray"`` without ``address``).
        resume: skip cells already finished and unchanged.
        on_done: called with each outcome as it completes (progress reporting).
        progress: let training show progress bars (in-process runs only).
        executor: ``"local"`` or ``"ray"`` (needs the ``ray`` extra); see :mod:`offbench.executors`.
        address: with ``"ray"``, an existing cluster's address (``"auto"`` finds the one
            ``ray start --head`` started); None starts a local Ray for the run.
        on_start: called with each cell as it starts (progress reporting).
        share_seeds: a seed-invariant policy (``AlgoEntry.seed_invariant``) runs on the lowest
            seed of each group of cells that differ only in their seed, and the others copy its
            table (:mod:`offbench.sharing`); False runs every cell.

    Returns:
        The outcomes, in the order of ``cells``.
    """
    runner = make_executor(executor, workers=workers, address=address, progress=progress)
    items = list(cells)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    outcomes: dict[int, CellOutcome] = {}
    if resume:
        for i, item in enumerate(items):
            if isinstance(item, CheckedCell) and _unchanged(item, out):
                outcomes[i] = CellOutcome(item.cell, "skipped", out / item.cell.run_id)
                if on_done:
                    on_done(outcomes[i])
    # A seed-invariant policy runs on its lowest seed; its other seeds copy that table.
    copies = {i: source for i, source in (plan_sharing(items) if share_seeds else {}).items() if i not in outcomes}
    followers: dict[int, list[int]] = {}
    for i, source in copies.items():
        followers.setdefault(source, []).append(i)

    def copy_after(source: int) -> None:
        for i in followers.pop(source, []):
            if on_start:
                on_start(cell_of(items[i]))
            outcomes[i] = _copy_cell(items[i], outcomes[source], out)
            if on_done:
                on_done(outcomes[i])

    for source in [s for s in followers if s in outcomes]:  # sources skipped as unchanged
        copy_after(source)
    todo = [i for i in range(len(items)) if i not in outcomes and i not in copies]
    if todo:
        rest = [items[i] for i in todo]
        position = {cell_of(item).run_id: todo[k] for k, item in enumerate(rest)}

        def finished(outcome: CellOutcome) -> None:
            index = position[outcome.cell.run_id]
            outcomes[index] = outcome
            if on_done:
                on_done(outcome)
            copy_after(index)

        done = runner.run(rest, out, run_item, resume=resume, order=dispatch_order(rest), on_done=finished,
                          on_start=on_start)
        outcomes.update({todo[k]: outcome for k, outcome in done.items()})
        for source in list(followers):  # an executor that did not report a source as it ended
            if source in outcomes:
                copy_after(source)
    sweep_staging(out)
    return [outcomes[i] for i in range(len(items))]


def _copy_cell(item: Cell | CheckedCell, source: CellOutcome, out: Path) -> CellOutcome:
    """The outcome of a seed-invariant cell made as a copy of its source's finished result."""
    cell, started = cell_of(item), time.time()
    run_dir = out / cell.run_id
    if source.status == "failed":
        error = f"not run: seed {source.cell.seed}'s cell ({source.cell.run_id}) failed, and this seed copies its table"
        previous = read_run(run_dir)
        if previous is not None and previous.get("status") == "ok":
            return CellOutcome(cell, "failed", run_dir, 0.0, error, note="the previous result is kept", kept_previous=True)
        return CellOutcome(cell, "failed", run_dir, 0.0, error)
    try:
        fingerprint = item.fingerprint if isinstance(item, CheckedCell) else check_cells([cell], allow_large=True)[0].fingerprint
        write_copy(source.run_dir, cell, fingerprint, out)
    except Exception as exc:
        return _record_failure(cell, run_dir, read_run(run_dir), exc, started, None, {}, note=None)
    return CellOutcome(cell, "ok", run_dir, time.time() - started, shared_from=source.cell.run_id)


def _unchanged(item: CheckedCell, out: Path) -> bool:
    """Whether a checked cell's finished result in ``out`` can be reused as it is (the same test
    :func:`run_cell` makes before it runs a cell)."""
    run_dir = out / item.cell.run_id
    try:
        return why_stale(read_run(run_dir), item.fingerprint, run_dir, item.cell) is None
    except Exception:  # an odd run directory: the cell's own run decides, with its reason
        return False


def validate_cells(cells: Iterable[Cell], **kwargs: Any) -> list[Cell]:
    """Deprecated: :func:`check_cells` checks cells (and returns them with their fingerprints)."""
    warnings.warn("offbench.pipeline.validate_cells is deprecated; use check_cells (its cells: [c.cell for c in "
                  "check_cells(...)])", DeprecationWarning, stacklevel=2)
    return [c.cell for c in check_cells(cells, **kwargs)]
