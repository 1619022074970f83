"""The Python API: run a grid exactly as ``offbench run`` does, and read its results.

::

    import offbench
    result = offbench.run(envs=["Faces-v0"], algos=["all-cloud", "threshold"], seeds=[0, 1],
                          out="runs/demo", num_traces=10, trials=1)
    print(offbench.summary(result.episodes))

:func:`run` takes a grid file, a :class:`~offbench.grid.Grid`, a list of
:class:`~offbench.cells.Cell` or keyword arguments like the CLI's flags; it adds the reference
policies (all-robot and the oracle) exactly as the CLI does, checks everything before any work
starts and returns the episodes table of the grid's cells with every cell's outcome.
"""

from __future__ import annotations

import difflib
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from offbench.cells import Cell, CellOutcome, CheckedCell
from offbench.checking import check_cells
from offbench.contract import REFERENCE_IDS
from offbench.evaluation import EvalProtocol
from offbench.executors import EXECUTORS, check_ray_address, require_ray
from offbench.grid import Grid, GridError, available_cpus, load_grid, parse_workers
from offbench.pipeline import run_grid
from offbench.results import ResultsError
from offbench.schema import EPISODES_FILE

__all__ = ["run", "plan", "Plan", "RunResult", "check_seed", "GRID_ARGUMENTS"]


@dataclass
class Plan:
    """A checked grid, ready to run (:func:`plan`).

    Attributes:
        cells: the cells with their resume fingerprints, references included.
        out: the results directory.
        workers: local worker processes.
        grid: the grid the cells came from (None when cells were given directly).
        requested: the algorithm ids the user asked for (the rest are references).
    """

    cells: list[CheckedCell]
    out: Path
    workers: int = 1
    grid: Grid | None = None
    requested: list[str] = field(default_factory=list)
    executor: str = "local"
    address: str | None = None


@dataclass
class RunResult:
    """What :func:`run` returns.

    Attributes:
        episodes: the episodes rows of every finished cell of the grid (this run's and the ones
            resumed), references included.
        outcomes: every cell's outcome, in the grid's order.
        out: the results directory.
        fleet_episodes: the rows of the finished cells of fleet scenarios (one row per
            robot-episode; scored by :func:`offbench.fleet_scores.fleet_leaderboard`).
    """

    episodes: pd.DataFrame
    outcomes: list[CellOutcome]
    out: Path
    fleet_episodes: pd.DataFrame = field(default_factory=pd.DataFrame)

    @property
    def failed(self) -> list[CellOutcome]:
        """The cells that failed."""
        return [o for o in self.outcomes if o.status == "failed"]

    @property
    def ok(self) -> bool:
        """Whether every cell finished."""
        return not self.failed


def _finite_positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise GridError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def _positive_int(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise GridError(f"{name} must be an integer >= 1, got {value!r}")
    return value


#: Seeds are unsigned 64-bit integers (the range torch's generators take), as on the command line.
SEED_LIMIT = 2**64


def _listed(name: str, value: Any, noun: str) -> list[Any]:
    """A list argument as a list; a string (which Python would split into its characters), a
    mapping or a lone value is refused, naming the argument."""
    if isinstance(value, (str, bytes)):
        hint = f"; write {name}=[{value!r}]" if noun.endswith("ids") else ""
        raise GridError(f"{name} must be a list of {noun}, got the string {value!r}{hint}")
    if isinstance(value, Mapping) or not isinstance(value, Iterable):
        hint = f"; write {name}=[{value!r}]" if isinstance(value, (int, float)) and not isinstance(value, bool) else ""
        raise GridError(f"{name} must be a list of {noun}, got {value!r}{hint}")
    return list(value)


def _id_list(name: str, value: Any, noun: str) -> list[str]:
    items = _listed(name, value, noun)
    for item in items:
        if not isinstance(item, str):
            raise GridError(f"{name} must be a list of {noun} (strings), got {item!r} in it")
    return items


def check_seed(value: Any, name: str = "seed") -> int:
    """A seed as an int: an integer in [0, 2**64), not a bool, a float or a string.

    Raises:
        GridError: naming ``name`` and the value (``seed=1.5`` is not seed 1, ``-1`` is not
            seed 2**64 - 1).
    """
    if isinstance(value, bool) or not hasattr(value, "__index__") or not 0 <= int(value) < SEED_LIMIT:
        raise GridError(f"{name} must be an integer in [0, 2**64), got {value!r}")
    return int(value)


def _flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise GridError(f"{name} must be True or False, got {value!r}")
    return value


def make_grid(
    grid: str | Path | Grid | None = None,
    *,
    envs: Sequence[str] | None = None,
    algos: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    out: str | Path | None = None,
    workers: int | str | None = None,
    num_traces: int | None = None,
    budget_fracs: Sequence[float] | None = None,
    trials: int | None = None,
    frames: int | None = None,
    time_limit: float | None = None,
    quick: bool | None = None,
    env_options: Mapping[str, Any] | None = None,
    algo_options: Mapping[str, Mapping[str, Any]] | None = None,
) -> Grid:
    """The grid a run means: a file or :class:`Grid`, then each given argument overrides its value.

    With no grid and neither ``envs`` nor ``algos``, it is the default benchmark: every policy on
    the five built-in scenarios, seeds 0, 1, 2, with the quick training budget (unless ``quick=False``), into
    ``results/default`` as ``benchmarks/grids/default.toml`` (other runs: ``results``).

    Raises:
        GridError: for a bad value (one line).
    """
    if isinstance(grid, Grid):
        base = grid
    elif grid is not None:
        base = load_grid(grid)
    else:
        default = envs is None and algos is None
        # The default benchmark uses every CPU the process may use; a run of chosen ids one process.
        base = Grid(seeds=[0, 1, 2], budget="quick" if default else "default",
                    workers=available_cpus() if default else 1, out="results/default" if default else "results")
    if envs is not None:
        base.envs = _id_list("envs", envs, "env ids")
    if algos is not None:
        base.algos = _id_list("algos", algos, "algorithm ids")
    if seeds is not None:
        base.seeds = [check_seed(s, "seeds") for s in _listed("seeds", seeds, "integer seeds")]
    if out is not None:
        if not isinstance(out, (str, os.PathLike)):
            raise GridError(f"out must be a path (a string or a pathlib.Path), got {out!r}")
        if not str(out).strip():
            raise GridError("the results directory (--out) is empty")
        base.out = str(out)
    if workers is not None:
        base.workers = parse_workers(workers)
    protocol = {}
    if num_traces is not None:
        protocol["num_traces"] = _positive_int("num_traces", num_traces)
    if trials is not None:
        protocol["trials"] = _positive_int("trials", trials)
    if budget_fracs is not None:
        protocol["budget_fracs"] = tuple(_listed("budget_fracs", budget_fracs, "budget fractions"))
    if protocol:
        try:
            base.protocol = EvalProtocol.from_config(base.protocol.to_dict(), **protocol)
        except (TypeError, ValueError) as exc:
            raise GridError(str(exc)) from None
    if quick is not None:
        base.budget = "quick" if _flag("quick", quick) else "default"
    if frames is not None:
        base.train["frames"] = _positive_int("frames", frames)
    if time_limit is not None:
        base.train["time_limit"] = _finite_positive("time_limit", time_limit)
    if env_options is not None and not isinstance(env_options, Mapping):
        raise GridError(f"env_options must be a dict of option names to values, got {env_options!r}")
    if env_options:
        base.env_options.update(env_options)
    if algo_options is not None and not isinstance(algo_options, Mapping):
        raise GridError(f"algo_options must be a dict {{algo: {{option: value}}}}, got {algo_options!r}")
    for algo, options in (algo_options or {}).items():
        if not isinstance(options, Mapping):
            raise GridError(f"algo_options must be a dict {{algo: {{option: value}}}}: the value of {algo!r} is "
                            f"{options!r}, not a dict")
        base.algo_options.setdefault(algo, {}).update(options)
    return base


#: The keyword arguments :func:`run` and :func:`plan` pass on to :func:`make_grid`.
GRID_ARGUMENTS = ("envs", "algos", "seeds", "out", "workers", "num_traces", "budget_fracs", "trials", "frames",
                  "time_limit", "quick", "env_options", "algo_options")


def _check_call(overrides: Mapping[str, Any], flags: Mapping[str, Any], executor: Any, address: Any) -> None:
    """The arguments of :func:`run` and :func:`plan` that are not the grid's: names and types."""
    for name in overrides:
        if name not in GRID_ARGUMENTS:
            close = difflib.get_close_matches(name, GRID_ARGUMENTS, n=2, cutoff=0.6)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise GridError(f"run() has no argument {name!r}{hint} (its grid arguments: {', '.join(GRID_ARGUMENTS)})")
    for name, value in flags.items():
        _flag(name, value)
    if not isinstance(executor, str):
        raise GridError(f"executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if address is not None and not isinstance(address, str):
        raise GridError(f"address must be a string (auto or HOST:PORT), got {address!r}")


def plan(
    grid: str | Path | Grid | Iterable[Cell] | None = None,
    *,
    yes: bool = False,
    references: bool = True,
    executor: str = "local",
    address: str | None = None,
    **overrides: Any,
) -> Plan:
    """Check a grid before running it (see :func:`run` for the arguments).

    Raises:
        GridError, OptionError, UnknownIdError, BrokenEntryError, GridTooLargeError, ValueError:
            for bad input, before any work starts (one line each); ``RayUnavailableError`` for
            ``executor="ray"`` without Ray installed.
    """
    _check_call(overrides, {"yes": yes, "references": references}, executor, address)
    _check_executor(executor, address)
    made = _plan(grid, yes=yes, references=references, **overrides)
    made.executor, made.address = executor, address
    if executor == "ray":
        try:
            check_ray_address(address)  # a bounded wait: Ray retries an address for minutes
        except ValueError as exc:
            raise GridError(str(exc)) from None
    return made


def _check_executor(executor: str, address: str | None) -> None:
    if executor not in EXECUTORS:
        raise GridError(f"unknown executor {executor!r}; choose one of {', '.join(EXECUTORS)}")
    if address is not None:
        if executor != "ray":
            raise GridError("--address is for --executor ray")
        if not str(address).strip():
            raise GridError("--address is empty")
    if executor == "ray":
        require_ray()


def _plan(
    grid: str | Path | Grid | Iterable[Cell] | None,
    *,
    yes: bool,
    references: bool,
    **overrides: Any,
) -> Plan:
    if grid is not None and not isinstance(grid, (str, Path, Grid)):
        if not isinstance(grid, Iterable) or isinstance(grid, Mapping):
            raise GridError(f"run() takes a grid file, a Grid or a list of Cells, got {grid!r}")
        cells = list(grid)
        if not all(isinstance(c, Cell) for c in cells):
            raise GridError("run() takes a grid file, a Grid or a list of Cells")
        out = Path(overrides.pop("out", None) or "results")
        workers = parse_workers(overrides.pop("workers", 1))
        if overrides:
            raise GridError(f"with a list of cells, run() takes no {', '.join(sorted(overrides))}")
        _check_out_dir(out)
        requested = list(dict.fromkeys(c.algo for c in cells))
        if references:
            present = {(c.env_id, c.env_config, c.protocol, c.algo) for c in cells}
            first: dict[tuple[str, str, EvalProtocol], Cell] = {}
            for c in cells:
                first.setdefault((c.env_id, c.env_config, c.protocol), c)
            for (env_id, env_config, protocol), model in first.items():
                seed = min(c.seed for c in cells if (c.env_id, c.env_config, c.protocol) == (env_id, env_config, protocol))
                for ref in REFERENCE_IDS:
                    if (env_id, env_config, protocol, ref) not in present:
                        cells.append(Cell(env_id, ref, seed=seed, env_options=dict(model.env_options), protocol=protocol))
        checked = check_cells(cells, allow_large=yes, workers=workers)
        return Plan(checked, out, workers, None, requested)
    made = make_grid(grid, **overrides)
    _check_out_dir(Path(made.out))
    cells = made.cells(with_references=references)
    checked = check_cells(cells, allow_large=yes, workers=made.workers)
    return Plan(checked, Path(made.out), made.workers, made, made.algo_ids())


def _check_out_dir(out: Path) -> None:
    """Refuse a results directory that cannot hold results, before any work starts (without
    creating it: bad input leaves nothing behind)."""
    try:
        if out.exists() and not out.is_dir():
            raise GridError(f"the results directory {out} exists and is not a directory")
        probe = out
        while not probe.exists():
            if probe.parent == probe:
                break
            probe = probe.parent
        if not probe.is_dir():
            raise GridError(f"cannot create the results directory {out}: {probe} is not a directory")
        if not os.access(probe, os.W_OK | os.X_OK):
            raise GridError(f"cannot write results into {out}: {probe} is not writable")
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise GridError(f"cannot use {str(out)[:80]} as the results directory: {reason}") from None


def execute(
    plan: Plan,
    *,
    resume: bool = True,
    progress: bool = False,
    on_done: Callable[[CellOutcome], None] | None = None,
    on_start: Callable[[Cell], None] | None = None,
    share_seeds: bool = True,
) -> RunResult:
    """Run a checked plan and collect its episodes (``on_start`` is called with each cell as it
    starts, ``on_done`` with each outcome as it completes; ``share_seeds`` as in :func:`run`)."""
    outcomes = run_grid(
        plan.cells, plan.out, workers=plan.workers, resume=resume, on_done=on_done, progress=progress,
        executor=plan.executor, address=plan.address, on_start=on_start, share_seeds=_flag("share_seeds", share_seeds),
    )
    frames, fleet_frames = [], []
    for outcome in outcomes:
        path = outcome.run_dir / EPISODES_FILE
        if outcome.status in ("ok", "skipped") or (outcome.kept_previous and path.exists()):
            try:
                table = pd.read_parquet(path)
            except Exception as exc:
                raise ResultsError(f"{path} cannot be read: {exc}") from exc
            (fleet_frames if "fleet_episode" in table.columns else frames).append(table)
    episodes = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    fleet = pd.concat(fleet_frames, ignore_index=True) if fleet_frames else pd.DataFrame()
    return RunResult(episodes, outcomes, plan.out, fleet)


def run(
    grid: str | Path | Grid | Iterable[Cell] | None = None,
    *,
    resume: bool = True,
    yes: bool = False,
    progress: bool = False,
    on_done: Callable[[CellOutcome], None] | None = None,
    references: bool = True,
    executor: str = "local",
    address: str | None = None,
    share_seeds: bool = True,
    **overrides: Any,
) -> RunResult:
    """Run a grid, exactly as ``offbench run`` does.

    Args:
        grid: a grid file (TOML), a :class:`~offbench.grid.Grid`, a list of
            :class:`~offbench.cells.Cell`, or None for keyword arguments only (no grid and
            neither ``envs`` nor ``algos``: the default benchmark, with the quick budget).
        resume: skip cells that finished before and are unchanged (see the README's "Resume").
        yes: confirm a grid of more than 1,000 cells or a tuning sweep of more than 1,000
            candidates.
        progress: show training progress bars.
        on_done: called with each cell's outcome as it completes.
        references: add all-robot and the oracle for every env (needed for the normalised
            score), once at the first seed, unless the grid has them.
        executor: ``"local"`` (this process, or ``workers`` local processes) or ``"ray"`` (each
            cell a Ray task; needs the ``ray`` extra).
        address: with ``"ray"``, an existing cluster (``"auto"``); None starts a local Ray.
        share_seeds: evaluate a seed-invariant policy (``AlgoEntry.seed_invariant``: every
            built-in heuristic but ``random``, and the oracle) once per env and options, and give
            its other seeds a copy of that table (:mod:`offbench.sharing`); False runs every cell.
        **overrides: the CLI's flags as keywords: ``envs``, ``algos``, ``seeds``, ``out``,
            ``workers``, ``num_traces``, ``budget_fracs``, ``trials``, ``frames``,
            ``time_limit``, ``quick``, ``env_options`` (a dict), ``algo_options``
            (``{algo: {key: value}}``). With a list of cells only ``out`` and ``workers``.

    Returns:
        The grid's episodes table and every cell's outcome. Failed cells do not raise: check
        ``result.failed``.

    Raises:
        For bad input, before any work starts: ``GridError``, ``OptionError``,
        ``UnknownIdError``, ``BrokenEntryError``, ``GridTooLargeError`` or ``ValueError``.
    """
    _check_call(overrides, {"resume": resume, "progress": progress, "share_seeds": share_seeds}, executor, address)
    if on_done is not None and not callable(on_done):
        raise GridError(f"on_done must be a function of one outcome, got {on_done!r}")
    checked = plan(grid, yes=yes, references=references, executor=executor, address=address, **overrides)
    return execute(checked, resume=resume, progress=progress, on_done=on_done, share_seeds=share_seeds)
