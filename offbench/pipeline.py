"""The one pipeline: build env and policy from the registries, train if it learns, evaluate.

:func:`run_cell` runs one cell (env, algorithm, seed, options) into its own run directory;
:func:`run_grid` runs many, in this process or in local worker processes. A finished cell is
skipped on a rerun; a failed cell records its error in run.json and does not stop the others.
"""

from __future__ import annotations

import hashlib
import json
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable, Iterable

import torch

from . import make_env
from .evaluation import EvalProtocol, evaluate_policy
from .threads import torch_threads
from .registry import AlgoEntry, BuildContext, algo_registry, env_registry
from .results import (
    EPISODES_FILE,
    RUN_FILE,
    atomic_write_json,
    atomic_write_parquet,
    read_run,
    versions,
)

__all__ = [
    "Cell",
    "CellOutcome",
    "run_cell",
    "run_grid",
    "resolve_algo_config",
    "validate_cells",
    "reevaluate",
    "cell_from_run",
]


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))


@dataclass(frozen=True)
class Cell:
    """One (env, algorithm, seed, options) combination of a grid.

    Attributes:
        env_id: registered env id.
        algo: registered algorithm id.
        seed: the cell's seed (training, stochastic policies).
        env_options: scenario overrides passed to ``make_env``.
        algo_options: algorithm config overrides.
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
        return _canonical(self.env_options) if self.env_options else ""

    def config(self) -> dict[str, Any]:
        """Everything that decides this cell's results."""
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
        return hashlib.blake2b(_canonical(self.config()).encode(), digest_size=6).hexdigest()

    @property
    def run_id(self) -> str:
        """Directory name: env, algorithm, seed, plus a hash of the options when there are any."""
        base = f"{self.env_id}__{self.algo}__seed{self.seed}"
        if self.env_options or self.algo_options or self.protocol != EvalProtocol():
            extra = {k: v for k, v in self.config().items() if k not in ("env_id", "algo", "seed")}
            base += "__" + hashlib.blake2b(_canonical(extra).encode(), digest_size=4).hexdigest()
        return base


@dataclass
class CellOutcome:
    """What happened to a cell: status ``ok``, ``skipped`` (already finished) or ``failed``."""

    cell: Cell
    status: str
    run_dir: Path
    seconds: float = 0.0
    error: str | None = None


def resolve_algo_config(entry: AlgoEntry, options: dict[str, Any], env_id: str | None = None) -> dict[str, Any]:
    """The algorithm's config: defaults, then the env's defaults, the preset, the user's options.

    Raises:
        ValueError: for an option the algorithm does not have (naming the ones it has) or an
            unknown preset.
    """
    known = set(entry.defaults)
    unknown = sorted(set(options) - known)
    if unknown:
        names = ", ".join(sorted(known)) or "none"
        raise ValueError(f"{entry.id} has no option(s) {', '.join(unknown)} (its options: {names})")
    config = {**entry.defaults, **entry.env_defaults.get(env_id or "", {})}
    preset = options.get("preset", config.get("preset"))
    if preset is not None and entry.presets:
        if preset not in entry.presets:
            raise ValueError(f"{entry.id} has no preset {preset!r} (presets: {', '.join(sorted(entry.presets))})")
        config.update(entry.presets[preset])
    config.update(options)
    return config


def validate_cells(cells: Iterable[Cell]) -> list[Cell]:
    """Check every cell before any work starts (ids, options, buildable envs).

    Raises:
        UnknownIdError: for an unknown env or algorithm id.
        ValueError: for a bad option or an env that cannot be built with the given options.
    """
    cells = list(cells)
    if not cells:
        raise ValueError("the grid has no cells")
    checked_envs: set[str] = set()
    for cell in cells:
        env_registry.get(cell.env_id)
        resolve_algo_config(algo_registry.get(cell.algo), cell.algo_options, cell.env_id)
        key = cell.env_id + cell.env_config
        if key not in checked_envs:
            env = make_env(cell.env_id, num_envs=1, seed=cell.seed, split="test", **cell.env_options)
            if env.bank.num_traces < cell.protocol.num_traces:
                raise ValueError(
                    f"{cell.env_id} has {env.bank.num_traces} test traces; the protocol asks for "
                    f"{cell.protocol.num_traces}"
                )
            checked_envs.add(key)
    return cells


def _policy_notes(policy: Any) -> dict[str, Any]:
    notes = {"class": type(policy).__qualname__}
    tuning = getattr(policy, "tuning", None)
    if tuning is not None:
        notes["tuning"] = tuning
    return notes


def cell_threads():
    """Run a cell on ``OFFBENCH_NUM_THREADS`` torch threads (see :mod:`offbench.threads`)."""
    return torch_threads()


def run_cell(cell: Cell, out_dir: str | Path, *, resume: bool = True, progress: bool = False) -> CellOutcome:
    """Run one cell into ``out_dir/<run_id>``.

    Writes ``episodes.parquet`` then ``run.json`` (both atomically). With ``resume``, a cell whose
    run.json says ``ok`` for the same config is skipped. ``progress`` lets training show a bar.

    Returns:
        The outcome; errors are caught, recorded in run.json and returned, never raised.
    """
    with cell_threads():
        return _run_cell(cell, out_dir, resume=resume, progress=progress)


def _run_cell(cell: Cell, out_dir: str | Path, *, resume: bool, progress: bool) -> CellOutcome:
    run_dir = Path(out_dir) / cell.run_id
    config_hash = cell.config_hash()
    previous = read_run(run_dir)
    if (
        resume
        and previous is not None
        and previous.get("status") == "ok"
        and previous.get("config_hash") == config_hash
        and (run_dir / EPISODES_FILE).exists()
    ):
        return CellOutcome(cell, "skipped", run_dir)

    started = time.time()
    timings: dict[str, float] = {}
    record: dict[str, Any] = {
        "run_id": cell.run_id,
        "config": cell.config(),
        "config_hash": config_hash,
        "versions": versions(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(started)),
    }
    run_dir.mkdir(parents=True, exist_ok=True)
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
            tic = time.perf_counter()
            record["train"] = entry.train(ctx, policy, run_dir)
            timings["train_s"] = time.perf_counter() - tic
        tic = time.perf_counter()
        episodes = _evaluate(cell, entry, ctx, policy)
        timings["eval_s"] = time.perf_counter() - tic
        atomic_write_parquet(run_dir / EPISODES_FILE, episodes)
        record["env"] = ctx.env.describe()
        record["policy"] = _policy_notes(policy)
        record["status"] = "ok"
        status, error = "ok", None
    except Exception as exc:  # a failed cell must not stop the grid: record and move on
        record["status"] = "failed"
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc()
        status, error = "failed", record["error"]
    seconds = time.time() - started
    record["timings"] = {**timings, "total_s": seconds}
    atomic_write_json(run_dir / RUN_FILE, record)
    return CellOutcome(cell, status, run_dir, seconds, error)


def _context(cell: Cell, entry: AlgoEntry, algo_config: dict[str, Any], progress: bool) -> BuildContext:
    """The build context of a cell: its test env (privileged for the oracle) and an env maker."""

    def env_maker(*, split: str = "train", num_envs: int = 1, seed: int | None = None, **extra: Any):
        options = {**cell.env_options, **extra}
        return make_env(
            cell.env_id, num_envs=num_envs, seed=cell.seed if seed is None else seed, split=split, **options
        )

    env = env_maker(split="test", num_envs=cell.protocol.episodes_per_trial, privileged=entry.privileged)
    return BuildContext(
        env_id=cell.env_id,
        env=env,
        seed=cell.seed,
        config=algo_config,
        make_env=env_maker,
        protocol=cell.protocol,
        progress=progress,
    )


def _evaluate(cell: Cell, entry: AlgoEntry, ctx: BuildContext, policy: Any):
    """The cell's episodes table: the protocol played by ``policy`` on the test env."""
    env = entry.wrap_env(ctx.env, policy) if entry.wrap_env is not None else ctx.env
    episodes = evaluate_policy(env, policy, cell.protocol, seed=cell.seed)
    for name, value in (("seed", cell.seed), ("algo", cell.algo), ("env_config", cell.env_config),
                        ("env_id", cell.env_id), ("run_id", cell.run_id)):
        episodes.insert(0, name, value)
    return episodes


def cell_from_run(run: dict[str, Any]) -> Cell:
    """The cell a run.json describes."""
    config = run["config"]
    return Cell(
        env_id=config["env_id"],
        algo=config["algo"],
        seed=int(config["seed"]),
        env_options=dict(config["env_options"]),
        algo_options=dict(config["algo_options"]),
        protocol=EvalProtocol.from_config(config["protocol"]),
    )


def reevaluate(run_dir: str | Path):
    """Evaluate a finished run again from what it saved, without training.

    A learned policy is rebuilt from the run's resolved config and its saved weights
    (``policy.pt``); a fixed policy is rebuilt as the run built it.

    Returns:
        ``(new, stored)``: the episodes table just computed and the one the run stored.

    Raises:
        ValueError: if the directory holds no finished run or its weights are missing.
    """
    run_dir = Path(run_dir)
    run = read_run(run_dir)
    if run is None:
        raise ValueError(f"{run_dir} has no run.json")
    if run.get("status") != "ok" or not (run_dir / EPISODES_FILE).exists():
        raise ValueError(f"{run_dir} is not a finished run (status {run.get('status')!r})")
    cell = cell_from_run(run)
    entry = algo_registry.get(cell.algo)
    ctx = _context(cell, entry, dict(run["algo_config"]), progress=False)
    torch.manual_seed(cell.seed)
    with cell_threads():
        policy = entry.build(ctx)
    if entry.load is not None:
        entry.load(policy, run_dir)
    elif entry.learns:
        raise ValueError(f"{cell.algo} has no load hook: its trained weights cannot be loaded again")
    import pandas as pd

    with cell_threads():
        new = _evaluate(cell, entry, ctx, policy)
    return new, pd.read_parquet(run_dir / EPISODES_FILE)


def run_grid(
    cells: Iterable[Cell],
    out_dir: str | Path,
    *,
    workers: int = 1,
    resume: bool = True,
    on_done: Callable[[CellOutcome], None] | None = None,
    progress: bool = False,
) -> list[CellOutcome]:
    """Run every cell, in this process (``workers=1``) or in local worker processes.

    Results do not depend on ``workers``: each cell seeds everything it uses from its own seed.

    Args:
        cells: the cells (validate them first with :func:`validate_cells`).
        out_dir: the results directory.
        workers: worker processes.
        resume: skip cells already finished with the same config.
        on_done: called with each outcome as it completes (progress reporting).
        progress: let training show progress bars (in-process runs only).

    Returns:
        The outcomes, in the order of ``cells``.
    """
    cells = list(cells)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    outcomes: dict[int, CellOutcome] = {}
    if workers <= 1 or len(cells) <= 1:
        for i, cell in enumerate(cells):
            outcomes[i] = run_cell(cell, out_dir, resume=resume, progress=progress)
            if on_done:
                on_done(outcomes[i])
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(run_cell, cell, out_dir, resume=resume): i for i, cell in enumerate(cells)}
            for future in as_completed(futures):
                i = futures[future]
                try:
                    outcomes[i] = future.result()
                except Exception as exc:  # a worker that died (e.g. killed) still counts as failed
                    outcomes[i] = CellOutcome(
                        cells[i], "failed", Path(out_dir) / cells[i].run_id, error=f"worker died: {exc}"
                    )
                if on_done:
                    on_done(outcomes[i])
    return [outcomes[i] for i in range(len(cells))]
