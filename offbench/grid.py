"""Grids: the cells of a benchmark, from a TOML file or from CLI flags.

A grid file looks like ``benchmarks/grids/default.toml``::

    envs = ["Faces-v0", "Faces-Staged-v0"]     # required
    algos = "all"                 # required: a list of ids, or "all"
    seeds = [0, 1, 2]             # optional (default [0])
    out = "results"               # optional
    workers = "auto"              # optional: a number, or "auto" (the CPUs this process may use)

    [protocol]                    # optional; the paper's protocol by default
    num_traces = 100
    budget_fracs = [0.1, 0.2, 0.5, 0.7, 1.0]
    trials = 4

    [env_options]                 # optional; passed to every env
    reward = "paper-code"

    [algo_options.threshold]      # optional; per algorithm
    step = 0.05

    [train]                       # optional; training budget of every learning algorithm
    budget = "quick"              # "default" (each algorithm's own, the default) or "quick"
    frames = 250_000              # overrides the budget's frames
    time_limit = 600              # seconds at most (a safety cap)

Every value is checked for its type and range when the file is read (``true`` is not a number,
``10.7`` is not an integer, lists must not be empty or hold duplicates); per-algorithm and
per-env options are checked against their declarations before any work starts.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from offbench.cells import Cell
from offbench.contract import REFERENCE_IDS
from offbench.evaluation import EvalProtocol
from offbench.fleets import FLEET_REFERENCE_IDS, algos_for, get_algo_entry, get_env_entry, is_fleet
from offbench.options import Option, OptionError
from offbench.registry import algo_registry
from offbench.threads import cell_thread_count

__all__ = [
    "Grid",
    "load_grid",
    "DEFAULT_ENVS",
    "GridError",
    "QUICK_TRAIN",
    "TRAIN_BUDGETS",
    "quick_train",
    "available_cpus",
    "parse_workers",
]

#: The default benchmark's scenarios: every built-in one.
DEFAULT_ENVS = ("Faces-v0", "Faces-Staged-v0", "Video-v0", "Lidar-v0", "Lidar-Shared-v0")
_KEYS = {"envs", "algos", "seeds", "out", "workers", "protocol", "env_options", "algo_options", "train"}
#: The quick training budget (``--quick``, the default benchmark) of a learner that does not set
#: its own (``AlgoEntry.quick_frames``). A frame budget, not a time limit, so that the results do
#: not depend on how busy the machine is.
QUICK_TRAIN = {"frames": 250_000}


def available_cpus() -> int:
    """The worker processes ``workers = "auto"`` means: the CPUs this process may run on (its
    affinity mask where the OS has one, capped by a cgroup CPU quota) divided by the threads each
    cell runs on (``OFFBENCH_NUM_THREADS``), at least 1."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity masks (macOS, Windows)
        cpus = os.cpu_count() or 1
    quota = _cgroup_cpu_quota()
    if quota is not None:
        cpus = min(cpus, max(1, int(quota)))
    return max(1, cpus // cell_thread_count())


def _cgroup_cpu_quota(path: str = "/sys/fs/cgroup/cpu.max") -> float | None:
    """CPUs allowed by a cgroup v2 quota (``cpu.max``: "<quota> <period>", or "max" for none)."""
    try:
        with open(path) as handle:
            quota, period = handle.read().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        return None


def parse_workers(value: Any, what: str = "workers") -> int:
    """A worker count: an integer >= 1, or ``"auto"`` for :func:`available_cpus`.

    Raises:
        GridError: naming ``what`` and the value.
    """
    if isinstance(value, str) and value.strip().lower() == "auto":
        return available_cpus()
    if isinstance(value, str):
        try:
            value = int(value.strip())
        except ValueError:
            raise GridError(f"{what} must be an integer >= 1 or auto, got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise GridError(f"{what} must be an integer >= 1 or auto, got {value!r}")
    return value


def quick_train(entry: Any) -> dict[str, Any]:
    """The training options of ``entry``'s quick budget: its ``quick_frames``, else :data:`QUICK_TRAIN`."""
    if getattr(entry, "quick_frames", None) is not None:
        return {"frames": int(entry.quick_frames)}
    return dict(QUICK_TRAIN)
#: Named training budgets: each algorithm's own default, or the quick one.
TRAIN_BUDGETS = ("default", "quick")

_ID_LIST = Option("list[str]", unique=True)
_SEEDS = Option("list[int]", low=0, unique=True)
_TRAIN = {
    "budget": Option("str", choices=TRAIN_BUDGETS, doc="named training budget"),
    "frames": Option("int", low=1, doc="training frames of every learner"),
    "time_limit": Option("float", low=0.0, low_open=True, doc="training seconds at most"),
}


class GridError(ValueError):
    """A grid file or grid flags that cannot be used (the message says why)."""


@dataclass
class Grid:
    """What to run: envs x algorithms x seeds, with options.

    Attributes:
        envs: env ids.
        algos: algorithm ids (``["all"]`` expands to every registered, working one).
        seeds: seeds.
        protocol: the evaluation protocol.
        env_options: scenario options for every env.
        algo_options: per-algorithm config overrides.
        train: training budget overrides (``frames``, ``time_limit``) for every learner.
        budget: ``"default"`` (each learner's own) or ``"quick"`` (each learner's quick budget,
            :func:`quick_train`).
        out: results directory.
        workers: local worker processes (a grid file's ``"auto"`` is :func:`available_cpus`).
    """

    envs: list[str] = field(default_factory=lambda: list(DEFAULT_ENVS))
    algos: list[str] = field(default_factory=lambda: ["all"])
    seeds: list[int] = field(default_factory=lambda: [0])
    protocol: EvalProtocol = field(default_factory=EvalProtocol)
    env_options: dict[str, Any] = field(default_factory=dict)
    algo_options: dict[str, dict[str, Any]] = field(default_factory=dict)
    train: dict[str, Any] = field(default_factory=dict)
    budget: str = "default"
    out: str = "results"
    workers: int = 1

    def algo_ids(self, env_id: str | None = None) -> list[str]:
        """The algorithm ids with ``all`` expanded, in the given order, without duplicates: for
        ``env_id``, ``all`` means every policy of its kind (single-robot or fleet,
        :mod:`offbench.fleets`); without one, every id of any env of the grid."""
        targets = [env_id] if env_id is not None else list(self.envs)
        ids: list[str] = []
        for algo in self.algos:
            expanded = []
            if algo == "all":
                for target in targets:
                    expanded += algos_for(target).ids()
            else:
                expanded = [algo]
            for item in expanded:
                if item not in ids:
                    ids.append(item)
        return ids

    def train_options(self, algo: str, env_id: str | None = None) -> dict[str, Any]:
        """The training-budget options the learner ``algo`` gets in this grid: its quick budget
        (with ``budget = "quick"``), then the grid's ``[train]`` keys."""
        base = quick_train(self._entry(algo, env_id)) if self.budget == "quick" else {}
        return {**base, **self.train}

    def _entry(self, algo: str, env_id: str | None) -> Any:
        """``algo``'s entry for ``env_id``'s kind (without one: for the first env of the grid that
        has it, else the single-robot registry's, which fails with suggestions)."""
        if env_id is not None:
            return get_algo_entry(env_id, algo)
        for target in self.envs:
            if algo in algos_for(target).ids():
                return algos_for(target).get(algo)
        return algo_registry.get(algo)

    def cells(self, *, with_references: bool = True) -> list[Cell]:
        """Every cell of the grid.

        With ``with_references``, all-robot and the oracle are added for every env (once, at the
        first seed: both are deterministic) when the grid does not ask for them, so that the
        normalised score can always be computed.

        Raises:
            UnknownIdError, BrokenEntryError: for unknown or broken env or algorithm ids.
            GridError: for an empty grid, duplicates, or options given for an algorithm not in it.
        """
        for name, values in (("envs", self.envs), ("algos", self.algos), ("seeds", self.seeds)):
            if not values:
                raise GridError(f"the grid has no {name}")
            duplicates = sorted({str(v) for v in values if list(values).count(v) > 1})
            if duplicates:
                raise GridError(f"{name} lists {', '.join(duplicates)} more than once")
        for env_id in self.envs:
            get_env_entry(env_id)
        per_env = {env_id: self.algo_ids(env_id) for env_id in self.envs}
        for env_id, algos in per_env.items():
            for algo in algos:
                get_algo_entry(env_id, algo)
        stray = sorted(set(self.algo_options) - {a for algos in per_env.values() for a in algos})
        if stray:
            raise GridError(f"algo_options given for {', '.join(stray)}, which the grid does not run")
        cells = []
        for env_id, algos in per_env.items():
            for algo in algos:
                for seed in self.seeds:
                    cells.append(self._cell(env_id, algo, seed))
            if with_references:
                for ref in FLEET_REFERENCE_IDS if is_fleet(env_id) else REFERENCE_IDS:
                    if ref not in algos:
                        cells.append(self._cell(env_id, ref, self.seeds[0]))
        return cells

    def cell_algo_options(self, algo: str, env_id: str | None = None) -> dict[str, Any]:
        """The algorithm options of ``algo``'s cells (on ``env_id``): a learner's training-budget
        options (:meth:`train_options`), then the grid's options for ``algo``, which win."""
        options = dict(self.algo_options.get(algo, {}))
        if self._entry(algo, env_id).learns:
            options = {**self.train_options(algo, env_id), **options}
        return options

    def _cell(self, env_id: str, algo: str, seed: int) -> Cell:
        return Cell(
            env_id=env_id,
            algo=algo,
            seed=int(seed),
            env_options=dict(self.env_options),
            algo_options=self.cell_algo_options(algo, env_id),
            protocol=self.protocol,
        )


def _check(path: Path, where: str, option: Option, value: Any) -> Any:
    try:
        return option.check(where, value)
    except OptionError as exc:
        raise GridError(f"{path}: {str(exc).replace('option ', 'key ', 1)}") from None


def load_grid(path: str | Path) -> Grid:
    """Read a grid file.

    Raises:
        GridError: if the file is missing, is not valid TOML, or has unknown, missing or mistyped
            keys.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise GridError(f"grid file not found: {path}") from None
    except IsADirectoryError:
        raise GridError(f"{path} is a directory, not a grid file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise GridError(f"cannot read grid file {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise GridError(f"{path} is not valid TOML: {exc}") from None
    unknown = sorted(set(data) - _KEYS)
    if unknown:
        raise GridError(f"{path}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(_KEYS))})")
    missing = [k for k in ("envs", "algos") if k not in data]
    if missing:
        raise GridError(f"{path}: missing key(s) {', '.join(missing)}: a grid file says which envs and algos it runs")
    grid = Grid()

    def id_list(key: str) -> list[str]:
        value = data[key]
        return list(_check(path, key, _ID_LIST, [value] if isinstance(value, str) else value))

    grid.envs = id_list("envs")
    grid.algos = id_list("algos")
    if "seeds" in data:
        value = data["seeds"]
        grid.seeds = list(_check(path, "seeds", _SEEDS, [value] if isinstance(value, int) and not isinstance(value, bool) else value))
    if "out" in data:
        grid.out = _check(path, "out", Option("path"), data["out"])
    if "workers" in data:
        grid.workers = parse_workers(data["workers"], f"{path}: workers")
    for key in ("protocol", "env_options", "algo_options", "train"):
        if key in data and not isinstance(data[key], dict):
            raise GridError(f"{path}: [{key}] must be a table")
    if "protocol" in data:
        table = data["protocol"]
        stray = sorted(set(table) - {"num_traces", "budget_fracs", "trials"})
        if stray:
            raise GridError(f"{path}: [protocol] has unknown key(s) {', '.join(stray)}")
        values: dict[str, Any] = {}
        if "num_traces" in table:
            values["num_traces"] = _check(path, "protocol.num_traces", Option("int", low=1), table["num_traces"])
        if "trials" in table:
            values["trials"] = _check(path, "protocol.trials", Option("int", low=1), table["trials"])
        if "budget_fracs" in table:
            values["budget_fracs"] = _check(
                path, "protocol.budget_fracs",
                Option("list[float]", low=0.0, low_open=True, high=1.0, unique=True), table["budget_fracs"],
            )
        grid.protocol = EvalProtocol(**values)
    train = dict(data.get("train", {}))
    stray = sorted(set(train) - set(_TRAIN))
    if stray:
        raise GridError(f"{path}: [train] has unknown key(s) {', '.join(stray)} (known: {', '.join(_TRAIN)})")
    for key, option in _TRAIN.items():
        if key in train:
            train[key] = _check(path, f"train.{key}", option, train[key])
    grid.budget = train.pop("budget", "default")
    grid.train = train
    grid.env_options = dict(data.get("env_options", {}))
    algo_options = data.get("algo_options", {})
    for algo, options in algo_options.items():
        if not isinstance(options, dict):
            raise GridError(f"{path}: [algo_options.{algo}] must be a table")
    grid.algo_options = {k: dict(v) for k, v in algo_options.items()}
    return grid
