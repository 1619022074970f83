"""The one pipeline: build env and policy from the registries, train if it learns, evaluate.

:func:`run_cell` runs one cell (env, algorithm, seed, options) into its own run directory;
:func:`run_grid` runs many, in this process or in local worker processes;
:func:`check_cells` validates a grid before any work starts.

Resume is keyed on content. A finished cell is skipped only when its run.json says ``ok``, its
episodes table reads back whole (schema, row count, run id, the checksum run.json recorded) and
its *fingerprint* is unchanged: the cell's config, the algorithm's resolved config, the source
(distribution, version, and the digest of the defining module and of the modules of its package that
it imports) of the env and policy entries, the digests of the trace
banks of every split it uses, and the versions of the libraries that decide the numbers.
Otherwise it is rerun and the outcome says why.

A cell runs in a staging directory and replaces its run directory only when it finished, so a
rerun never replaces an ``ok`` result with a failed one: the failure is recorded beside the old
result (``last_failure.json``) and the old result stays.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import time
import traceback
import uuid
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from offbench.atomic import atomic_write_json
from offbench.building import check_env_options, make_env, resolve_algo_config
from offbench.evaluation import EPISODE_COLUMNS, ActionCheck, EvalProtocol, evaluate_policy
from offbench.options import OptionError
from offbench.registry import AlgoEntry, BuildContext, algo_registry, env_registry
from offbench.results import (
    EPISODES_FILE,
    RUN_FILE,
    atomic_write_parquet,
    canonical_json,
    file_sha256,
    read_run,
    versions,
)
from offbench.threads import torch_threads

__all__ = [
    "Cell",
    "CellOutcome",
    "CheckedCell",
    "GridTooLargeError",
    "run_cell",
    "run_grid",
    "dispatch_order",
    "check_cells",
    "validate_cells",
    "resolve_algo_config",
    "cell_fingerprint",
    "reevaluate",
    "cell_from_run",
    "LARGE",
    "FAILURE_FILE",
    "EXECUTORS",
]

#: Grids and tuning sweeps above this size need the user's confirmation (``--yes``).
LARGE = 1000
#: Written beside a kept ``ok`` result when a rerun of its cell failed.
FAILURE_FILE = "last_failure.json"
_STAGING = ".staging"
#: Columns the pipeline puts in front of the evaluation's columns.
ID_COLUMNS = ("run_id", "env_id", "env_config", "algo", "seed")


@dataclass(frozen=True)
class Cell:
    """One (env, algorithm, seed, options) combination of a grid.

    Attributes:
        env_id: registered env id.
        algo: registered algorithm id.
        seed: the cell's seed (training, stochastic policies).
        env_options: scenario options passed to ``make_env``.
        algo_options: algorithm config overrides (the training budget included).
        protocol: the evaluation protocol.
    """

    env_id: str
    algo: str
    seed: int = 0
    env_options: dict[str, Any] = field(default_factory=dict)
    algo_options: dict[str, Any] = field(default_factory=dict)
    protocol: EvalProtocol = field(default_factory=EvalProtocol)

    @property
    def env_config(self) -> str:
        """Canonical JSON of the env options ("" when none): episodes pair only within one."""
        return canonical_json(self.env_options) if self.env_options else ""

    def config(self) -> dict[str, Any]:
        """Everything that decides this cell's results (besides code and inputs)."""
        return {
            "env_id": self.env_id,
            "env_options": self.env_options,
            "algo": self.algo,
            "algo_options": self.algo_options,
            "seed": self.seed,
            "protocol": self.protocol.to_dict(),
        }

    def config_hash(self) -> str:
        """Short hash of :meth:`config`."""
        return hashlib.blake2b(canonical_json(self.config()).encode(), digest_size=6).hexdigest()

    @property
    def run_id(self) -> str:
        """Directory name: env, algorithm, seed, plus a hash of the options when there are any."""
        base = f"{self.env_id}__{self.algo}__seed{self.seed}"
        if self.env_options or self.algo_options or self.protocol != EvalProtocol():
            extra = {k: v for k, v in self.config().items() if k not in ("env_id", "algo", "seed")}
            base += "__" + hashlib.blake2b(canonical_json(extra).encode(), digest_size=4).hexdigest()
        return base


@dataclass
class CellOutcome:
    """What happened to a cell.

    Attributes:
        cell: the cell.
        status: ``ok`` (ran and finished), ``skipped`` (finished before, unchanged) or
            ``failed``.
        run_dir: its run directory.
        seconds: wall time of this attempt.
        error: one line, for a failed cell.
        note: why a finished cell was run again (its inputs, code or config changed, its table
            did not verify), or that a failure kept the previous result.
        kept_previous: a failed rerun left the previous ``ok`` result in place.
    """

    cell: Cell
    status: str
    run_dir: Path
    seconds: float = 0.0
    error: str | None = None
    note: str | None = None
    kept_previous: bool = False


@dataclass(frozen=True)
class CheckedCell:
    """A validated cell with its resume fingerprint (from :func:`check_cells`)."""

    cell: Cell
    fingerprint: dict[str, Any]


class GridTooLargeError(ValueError):
    """A grid or a tuning sweep above :data:`LARGE` that the user did not confirm."""


# ----------------------------------------------------------------------------- checking
def _bank_digest(bank: Any) -> str:
    digest = getattr(bank, "digest", None)
    if not callable(digest):
        raise ValueError(f"the env's bank ({type(bank).__name__}) has no digest(): build it on offbench.envs.traces.TraceBank")
    return str(digest())


class _EnvInputs:
    """Builds each (env, options, seed, split) once per process and remembers its bank's digest."""

    def __init__(self) -> None:
        self._digests: dict[tuple[str, str, int, str], str] = {}
        self._traces: dict[tuple[str, str, int, str], int] = {}

    def check(self, cell: Cell, split: str) -> str:
        key = (cell.env_id, cell.env_config, cell.seed, split)
        if key not in self._digests:
            try:
                env = make_env(cell.env_id, num_envs=1, seed=cell.seed, split=split, **cell.env_options)
            except (OptionError, ValueError, OSError, LookupError) as exc:
                raise type(exc)(f"{cell.env_id} ({split} split): {exc}") from None
            bank = getattr(env, "bank", None)
            if bank is None:
                raise ValueError(f"{cell.env_id} built a {type(env).__name__} without a trace bank (env.bank)")
            self._digests[key] = _bank_digest(bank)
            self._traces[key] = int(bank.num_traces)
        return self._digests[key]

    def num_traces(self, cell: Cell, split: str) -> int:
        self.check(cell, split)
        return self._traces[(cell.env_id, cell.env_config, cell.seed, split)]


def _library_versions() -> dict[str, Any]:
    return {k: v for k, v in versions().items() if k not in ("platform", "git_commit")}


def cell_fingerprint(cell: Cell, entry: AlgoEntry, algo_config: dict[str, Any], inputs: dict[str, str]) -> dict[str, Any]:
    """What decides a cell's results: config, code, inputs and library versions.

    Args:
        cell: the cell.
        entry: its algorithm's entry.
        algo_config: the resolved algorithm config.
        inputs: ``{split: digest}`` of every trace bank the cell uses.
    """
    algo_source = algo_registry.source(cell.algo)
    env_source = env_registry.source(cell.env_id)
    return {
        "cell": cell.config(),
        "algo_config": algo_config,
        "algo_source": {**algo_source.to_dict(), "code": algo_source.code_digest()},
        "env_source": {**env_source.to_dict(), "code": env_source.code_digest()},
        "inputs": dict(sorted(inputs.items())),
        "libraries": _library_versions(),
    }


def _cell_splits(entry: AlgoEntry) -> list[str]:
    return ["test", *entry.used_splits]


def _estimate_seconds(entry: AlgoEntry, config: dict[str, Any]) -> float:
    """A rough wall-time estimate of one cell, for the size warning (not a promise)."""
    seconds = 5.0
    if entry.learns:
        frames = float(config.get("frames", 1_000_000))
        seconds += frames / 10_000.0
        limit = config.get("time_limit")
        if limit is not None and math.isfinite(float(limit)):
            seconds = min(seconds, float(limit) + 30.0)
    if entry.sweep_size is not None:
        seconds += 0.05 * entry.sweep_size(config)
    return seconds


def dispatch_order(items: list[Cell | CheckedCell]) -> list[int]:
    """Positions of ``items`` in the order a parallel run starts them: longest expected first.

    Workers take cells in this order, so the long training cells start early and the many short
    ones fill the gaps at the end instead of leaving a worker idle beside the last long cell
    (longest-processing-time-first scheduling). Ties keep the grid's order. Results do not depend
    on the order: every cell seeds everything from its own seed.
    """

    def expected(i: int) -> float:
        item = items[i]
        cell = item.cell if isinstance(item, CheckedCell) else item
        try:
            entry = algo_registry.get(cell.algo)
        except Exception:  # an unknown or broken id fails in its cell, with its reason
            return 0.0
        try:
            if isinstance(item, CheckedCell):
                config = dict(item.fingerprint.get("algo_config") or {})
            else:
                config = resolve_algo_config(entry, cell.algo_options, cell.env_id)
            return _estimate_seconds(entry, config)
        except (TypeError, ValueError):  # a bad option fails in its cell (OptionError is one)
            return 0.0

    return sorted(range(len(items)), key=lambda i: -expected(i))


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def check_cells(cells: Iterable[Cell], *, allow_large: bool = False, workers: int = 1) -> list[CheckedCell]:
    """Check every cell before any work starts and compute its resume fingerprint.

    Checks ids (broken entries included), every env and algorithm option against its declaration,
    duplicate cells, that every split each cell uses builds (and has enough test traces for the
    protocol), and the size of the grid and of every tuning sweep.

    Args:
        cells: the cells.
        allow_large: run grids and sweeps above :data:`LARGE` (the user confirmed).
        workers: worker processes (for the time estimate).

    Returns:
        The cells with their fingerprints, in order.

    Raises:
        UnknownIdError, BrokenEntryError: for an unknown or broken id.
        OptionError: for a bad option.
        GridTooLargeError: for an unconfirmed large grid or sweep.
        ValueError: for an empty grid, duplicate cells, or an env that cannot be built.
    """
    cells = list(cells)
    if not cells:
        raise ValueError("the grid has no cells")
    seen: dict[str, Cell] = {}
    for cell in cells:
        if cell.run_id in seen:
            raise ValueError(f"cell {cell.run_id} appears twice in the grid")
        seen[cell.run_id] = cell
    resolved: list[tuple[Cell, AlgoEntry, dict[str, Any]]] = []
    env_checked: set[tuple[str, str]] = set()
    for cell in cells:
        env_registry.get(cell.env_id)
        if (cell.env_id, cell.env_config) not in env_checked:
            check_env_options(cell.env_id, cell.env_options)
            env_checked.add((cell.env_id, cell.env_config))
        entry = algo_registry.get(cell.algo)
        resolved.append((cell, entry, resolve_algo_config(entry, cell.algo_options, cell.env_id)))

    estimate = sum(_estimate_seconds(e, c) for _, e, c in resolved) / max(1, workers)
    if len(cells) > LARGE and not allow_large:
        raise GridTooLargeError(
            f"the grid has {len(cells):,} cells (about {_duration(estimate)} with {workers} worker(s)); "
            "rerun with --yes to run it"
        )
    for cell, entry, config in resolved:
        size = entry.sweep_size(config) if entry.sweep_size is not None else 0
        if size > LARGE and not allow_large:
            raise GridTooLargeError(
                f"{cell.algo} would sweep {size:,} candidates on validation traces (about "
                f"{_duration(0.05 * size)} per cell); use a larger step, or rerun with --yes"
            )

    inputs = _EnvInputs()
    checked = []
    for cell, entry, config in resolved:
        digests = {split: inputs.check(cell, split) for split in _cell_splits(entry)}
        available = inputs.num_traces(cell, "test")
        if available < cell.protocol.num_traces:
            raise ValueError(
                f"{cell.env_id} has {available} test traces; the protocol asks for {cell.protocol.num_traces}"
            )
        checked.append(CheckedCell(cell, cell_fingerprint(cell, entry, config, digests)))
    return checked


def validate_cells(cells: Iterable[Cell], **kwargs: Any) -> list[Cell]:
    """:func:`check_cells` without the fingerprints: the validated cells, in order."""
    return [c.cell for c in check_cells(cells, **kwargs)]


# ----------------------------------------------------------------------------- resume
_FINGERPRINT_PARTS = {
    "cell": "its config changed",
    "algo_config": "its resolved algorithm config changed (defaults or presets)",
    "algo_source": "the policy's code or version changed",
    "env_source": "the scenario's code or version changed",
    "inputs": "its traces changed",
    "libraries": "library versions changed",
}


def _why_stale(previous: dict[str, Any] | None, fingerprint: dict[str, Any], run_dir: Path, cell: Cell) -> str | None:
    """None if the finished result in ``run_dir`` can be reused, else the reason it cannot."""
    if previous is None:
        return "new" if not (run_dir / EPISODES_FILE).exists() else "its run.json is missing or unreadable"
    if previous.get("status") != "ok":
        return "it failed before"
    old = previous.get("fingerprint")
    if not isinstance(old, dict):
        return "it was made by an older offbench (no fingerprint)"
    for part, reason in _FINGERPRINT_PARTS.items():
        if canonical_json(old.get(part)) != canonical_json(fingerprint.get(part)):
            if part == "inputs":
                changed = sorted(
                    s for s in set(old.get("inputs", {})) | set(fingerprint["inputs"])
                    if old.get("inputs", {}).get(s) != fingerprint["inputs"].get(s)
                )
                return f"its {', '.join(changed)} traces changed"
            return reason
    problem = verify_episodes(run_dir, cell, previous)
    if problem:
        return f"its episodes table {problem}"
    return None


def verify_episodes(run_dir: Path, cell: Cell, run: dict[str, Any]) -> str | None:
    """None if ``run_dir``'s episodes table is the one its run.json describes, else the problem."""
    path = run_dir / EPISODES_FILE
    if not path.exists():
        return "is missing"
    expected = run.get("episodes_sha256")
    if expected and file_sha256(path) != expected:
        return "does not match the checksum in run.json (changed or swapped)"
    try:
        table = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for a truncated file
        return f"cannot be read ({type(exc).__name__})"
    missing = [c for c in (*ID_COLUMNS, *EPISODE_COLUMNS) if c not in table.columns]
    if missing:
        return f"lacks column(s) {', '.join(missing)}"
    if len(table) != cell.protocol.num_episodes:
        return f"has {len(table)} rows, the protocol plays {cell.protocol.num_episodes}"
    for column, value in (("run_id", cell.run_id), ("algo", cell.algo), ("env_id", cell.env_id)):
        if set(table[column].unique()) != {value}:
            return f"belongs to another run ({column} is not {value!r})"
    return None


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
    whose finished result is unchanged (see the module docstring) is skipped.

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


def _run_cell(cell: Cell, out_dir: Path, *, resume: bool, progress: bool, fingerprint: dict[str, Any] | None) -> CellOutcome:
    started = time.time()
    run_dir = out_dir / cell.run_id
    previous = read_run(run_dir)
    if fingerprint is None:
        try:
            fingerprint = check_cells([cell], allow_large=True)[0].fingerprint
        except Exception as exc:  # an invalid cell fails like any other, with its reason
            return _record_failure(cell, run_dir, previous, exc, started, None, {}, note=None)
    note = _why_stale(previous, fingerprint, run_dir, cell)
    if resume and note is None:
        return CellOutcome(cell, "skipped", run_dir)
    if note == "new":
        note = None
    elif not resume and note is None:
        note = "--no-resume"

    staging = out_dir / _STAGING / f"{cell.run_id}.{uuid.uuid4().hex[:8]}"
    staging.mkdir(parents=True)
    timings: dict[str, float] = {}
    record: dict[str, Any] = {
        "run_id": cell.run_id,
        "config": cell.config(),
        "config_hash": cell.config_hash(),
        "fingerprint": fingerprint,
        "versions": versions(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(started)),
    }
    try:
        entry = algo_registry.get(cell.algo)
        algo_config = resolve_algo_config(entry, cell.algo_options, cell.env_id)
        record["algo_config"] = algo_config
        tic = time.perf_counter()
        ctx = _context(cell, entry, algo_config, progress)
        torch.manual_seed(cell.seed)
        policy = entry.build(ctx)
        timings["build_s"] = time.perf_counter() - tic
        if entry.train is not None:
            record["train_budget"] = _train_budget(entry, cell, algo_config)
            tic = time.perf_counter()
            record["train"] = entry.train(ctx, policy, staging)
            timings["train_s"] = time.perf_counter() - tic
        tic = time.perf_counter()
        episodes = _evaluate(cell, entry, ctx, policy)
        timings["eval_s"] = time.perf_counter() - tic
        atomic_write_parquet(staging / EPISODES_FILE, episodes)
        record["episodes_sha256"] = file_sha256(staging / EPISODES_FILE)
        record["episodes"] = len(episodes)
        record["env"] = ctx.env.describe() if hasattr(ctx.env, "describe") else {}
        record["policy"] = _policy_notes(policy)
        record["status"] = "ok"
        record["timings"] = {**timings, "total_s": time.time() - started}
        atomic_write_json(staging / RUN_FILE, record)
        _publish(staging, run_dir)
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
    error = _one_line(exc)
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
            _publish(staging, run_dir)
    except OSError:
        pass  # the outcome still carries the error
    return CellOutcome(cell, "failed", run_dir, time.time() - started, error, note=note)


def _one_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__


def _publish(staging: Path, run_dir: Path) -> None:
    """Move a finished staging directory into place, replacing the old run directory."""
    for _ in range(10):
        try:
            os.rename(staging, run_dir)
            break
        except OSError:
            if not run_dir.exists():
                raise
            # Move the old directory aside first (another run of the same cell may race us).
            aside = run_dir.parent / _STAGING / f"{run_dir.name}.old.{uuid.uuid4().hex[:8]}"
            try:
                os.rename(run_dir, aside)
            except FileNotFoundError:
                continue
            shutil.rmtree(aside, ignore_errors=True)
    else:
        raise OSError(f"could not move {staging} into place as {run_dir}")
    (run_dir / FAILURE_FILE).unlink(missing_ok=True)


def _train_budget(entry: AlgoEntry, cell: Cell, config: dict[str, Any]) -> dict[str, Any]:
    """The training budget a learner uses and its name: the default, the quick one, or custom."""
    from offbench.grid import quick_train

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


def _context(cell: Cell, entry: AlgoEntry, algo_config: dict[str, Any], progress: bool) -> BuildContext:
    """The build context of a cell: its test env (privileged for the oracle) and an env maker
    for the splits the entry declared."""
    allowed = set(entry.used_splits)

    def env_maker(*, split: str = "train", num_envs: int = 1, seed: int | None = None, **extra: Any):
        if split == "test":
            raise ValueError(f"{entry.id} asked for the test split: tune on 'val' and train on 'train'")
        if split not in allowed:
            declared = ", ".join(sorted(allowed)) or "none"
            raise ValueError(
                f"{entry.id} asked for the {split!r} split but declares splits={declared}; "
                f"add {split!r} to its AlgoEntry.splits"
            )
        options = {**cell.env_options, **extra}
        return make_env(
            cell.env_id, num_envs=num_envs, seed=cell.seed if seed is None else seed, split=split, **options
        )

    env = make_env(
        cell.env_id,
        num_envs=cell.protocol.episodes_per_trial,
        seed=cell.seed,
        split="test",
        privileged=entry.privileged,
        **cell.env_options,
    )
    return BuildContext(
        env_id=cell.env_id,
        env=env,
        seed=cell.seed,
        config=algo_config,
        make_env=env_maker,
        protocol=cell.protocol,
        progress=progress,
        entry=entry,
    )


def _evaluate(cell: Cell, entry: AlgoEntry, ctx: BuildContext, policy: Any) -> pd.DataFrame:
    """The cell's episodes table: the protocol played by ``policy`` on the test env."""
    env = entry.wrap_env(ctx.env, policy) if entry.wrap_env is not None else ctx.env
    checked = ActionCheck(policy, entry.id, ctx.env.batch_size)
    reseed = (lambda _wrapper, seed: entry.reseed(policy, seed)) if entry.reseed is not None else None
    episodes = evaluate_policy(env, checked, cell.protocol, seed=cell.seed, reseed=reseed)
    for name, value in reversed(list(zip(ID_COLUMNS, (cell.run_id, cell.env_id, cell.env_config, cell.algo, cell.seed)))):
        episodes.insert(0, name, value)
    return episodes


# ----------------------------------------------------------------------------- re-evaluation
def cell_from_run(run: dict[str, Any]) -> Cell:
    """The cell a run.json describes.

    Raises:
        ValueError: if the run.json lacks the cell's config.
    """
    try:
        config = run["config"]
        return Cell(
            env_id=config["env_id"],
            algo=config["algo"],
            seed=int(config["seed"]),
            env_options=dict(config["env_options"]),
            algo_options=dict(config["algo_options"]),
            protocol=EvalProtocol.from_config(config["protocol"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"run.json does not describe a cell ({_one_line(exc)})") from None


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
        raise ValueError(f"{run_dir} has no readable run.json")
    if run.get("status") != "ok" or not (run_dir / EPISODES_FILE).exists():
        raise ValueError(f"{run_dir} is not a finished run (status {run.get('status')!r})")
    cell = cell_from_run(run)
    entry = algo_registry.get(cell.algo)
    if not isinstance(run.get("algo_config"), dict):
        raise ValueError(f"{run_dir}/run.json has no algo_config")
    ctx = _context(cell, entry, dict(run["algo_config"]), progress=False)
    with torch_threads():
        torch.manual_seed(cell.seed)
        policy = entry.build(ctx)
        if entry.learns:
            if entry.load is None:
                raise ValueError(f"{cell.algo} does not say how to load its weights (AlgoEntry.load)")
            try:
                entry.load(policy, run_dir)
            except ValueError:
                raise
            except Exception as exc:  # torch.load and load_state_dict raise many types
                raise ValueError(f"{run_dir}: the saved weights cannot be loaded ({_one_line(exc)})") from None
        new = _evaluate(cell, entry, ctx, policy)
    try:
        stored = pd.read_parquet(run_dir / EPISODES_FILE)
    except Exception as exc:
        raise ValueError(f"{run_dir}/{EPISODES_FILE} cannot be read ({_one_line(exc)})") from None
    return new, stored


# ----------------------------------------------------------------------------- grids
def _run_checked(item: CheckedCell, out_dir: str, resume: bool) -> CellOutcome:
    return run_cell(item.cell, out_dir, resume=resume, fingerprint=item.fingerprint)


#: Where cells run: this process or local worker processes ("local"), or Ray tasks ("ray").
EXECUTORS = ("local", "ray")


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
) -> list[CellOutcome]:
    """Run every cell: in this process, in local worker processes, or as Ray tasks.

    Results do not depend on ``workers`` or the executor: each cell seeds everything it uses from
    its own seed, and writes its run directory itself.

    Args:
        cells: the cells, ideally checked with :func:`check_cells` (unchecked cells are checked
            one by one as they run, and fail with their reason).
        out_dir: the results directory (with Ray on a cluster: a path every node can see).
        workers: local worker processes (``"local"``), or the CPUs of the Ray cluster started
            for the run (``"ray"`` without ``address``).
        resume: skip cells already finished and unchanged.
        on_done: called with each outcome as it completes (progress reporting).
        progress: let training show progress bars (in-process runs only).
        executor: ``"local"`` or ``"ray"`` (needs the ``ray`` extra).
        address: with ``"ray"``, an existing cluster's address (``"auto"`` finds the one
            ``ray start --head`` started); None starts a local Ray for the run.

    Returns:
        The outcomes, in the order of ``cells``.
    """
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor {executor!r}; choose one of {', '.join(EXECUTORS)}")
    items = list(cells)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    outcomes: dict[int, CellOutcome] = {}
    if executor == "ray":
        from offbench.ray_executor import run_on_ray

        outcomes = run_on_ray(items, out, resume=resume, on_done=on_done, workers=workers, address=address,
                              order=dispatch_order(items))
        _sweep_staging(out)
        return [outcomes[i] for i in range(len(items))]

    def one(item: Cell | CheckedCell) -> CellOutcome:
        if isinstance(item, CheckedCell):
            return run_cell(item.cell, out, resume=resume, progress=progress, fingerprint=item.fingerprint)
        return run_cell(item, out, resume=resume, progress=progress)

    if workers <= 1 or len(items) <= 1:
        for i, item in enumerate(items):
            outcomes[i] = one(item)
            if on_done:
                on_done(outcomes[i])
    else:
        pool = ProcessPoolExecutor(
            max_workers=workers, mp_context=get_context("spawn"), initializer=_worker_start, initargs=(os.getpid(),)
        )
        try:
            futures = {}
            for i in dispatch_order(items):
                item = items[i]
                checked = item if isinstance(item, CheckedCell) else None
                if checked is not None:
                    futures[pool.submit(_run_checked, checked, str(out), resume)] = i
                else:
                    futures[pool.submit(run_cell, item, str(out), resume=resume)] = i
            for future in as_completed(futures):
                i = futures[future]
                try:
                    outcomes[i] = future.result()
                except Exception as exc:  # a worker that died (e.g. killed) takes its cells with it
                    cell = items[i].cell if isinstance(items[i], CheckedCell) else items[i]
                    outcomes[i] = CellOutcome(
                        cell, "failed", out / cell.run_id,
                        error=f"not finished: a worker process died ({type(exc).__name__}); rerun to resume",
                    )
                if on_done:
                    on_done(outcomes[i])
        except BaseException:  # KeyboardInterrupt, SystemExit from SIGTERM, a failing callback
            _stop_pool(pool)
            raise
        pool.shutdown(wait=True)
    _sweep_staging(out)
    return [outcomes[i] for i in range(len(items))]


def quiet_torchrl() -> None:
    """Keep TorchRL's INFO lines (e.g. "Initialized LazyTensorStorage") out of a run's output,
    unless the user chose a level with TorchRL's own ``RL_LOGGING_LEVEL``."""
    if "RL_LOGGING_LEVEL" not in os.environ:
        import logging

        logging.getLogger("torchrl").setLevel(logging.WARNING)


def _worker_start(parent: int) -> None:
    """Initialiser of local worker processes: end the worker when the run that started it is gone.

    A run stopped by SIGKILL or SIGTERM cannot tell its pool to stop, and a worker would go on
    training (minutes of CPU) for nobody. A daemon thread checks every second that the worker's
    parent is still the run, and exits the worker otherwise. Finished cells are already published;
    the cell in progress stays in staging and is rerun by the next run.
    """
    import threading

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


def _sweep_staging(out: Path) -> None:
    """Remove staging leftovers of cells that are no longer running (killed runs)."""
    staging = out / _STAGING
    if not staging.is_dir():
        return
    for path in staging.iterdir():
        try:
            age = time.time() - path.stat().st_mtime
        except FileNotFoundError:
            continue
        # Only leftovers: a concurrent run's staging directory is younger than a day.
        if age > 86_400:
            shutil.rmtree(path, ignore_errors=True)
    try:
        staging.rmdir()
    except OSError:
        pass
