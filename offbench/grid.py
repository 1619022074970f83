"""Grids: the cells of a benchmark, from a TOML file or from CLI flags.

A grid file looks like ``benchmarks/grids/default.toml``::

    envs = ["Faces-v0", "Faces-Staged-v0"]
    algos = "all"                 # or a list of ids
    seeds = [0, 1, 2]
    out = "results"               # optional
    workers = 1                   # optional

    [protocol]                    # optional; the paper's protocol by default
    num_traces = 100
    budget_fracs = [0.1, 0.2, 0.5, 0.7, 1.0]
    trials = 4

    [env_options]                 # optional; passed to every env
    reward = "paper-code"

    [algo_options.threshold]      # optional; per algorithm
    step = 0.05

    [train]                       # optional; training budget of every learning algorithm
    frames = 250_000              # (per-algorithm algo_options override it)
    time_limit = 600              # seconds, at most
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .evaluation import EvalProtocol
from .pipeline import Cell
from .registry import algo_registry, env_registry
from .scores import REFERENCE_ALGOS

__all__ = ["Grid", "load_grid", "DEFAULT_ENVS", "GridError", "QUICK_TRAIN"]

#: The default benchmark's scenarios.
DEFAULT_ENVS = ("Faces-v0", "Faces-Staged-v0")
_KEYS = {"envs", "algos", "seeds", "out", "workers", "protocol", "env_options", "algo_options", "train"}
_TRAIN_KEYS = {"frames", "time_limit"}
#: The quick training budget of the no-argument default benchmark (about 15 minutes in all). A
#: frame budget, not a time limit, so the results do not depend on how busy the machine is.
QUICK_TRAIN = {"frames": 250_000}


class GridError(ValueError):
    """A grid file or grid flags that cannot be used (the message says why)."""


@dataclass
class Grid:
    """What to run: envs x algorithms x seeds, with options.

    Attributes:
        envs: env ids.
        algos: algorithm ids (``["all"]`` expands to every registered one).
        seeds: seeds.
        protocol: the evaluation protocol.
        env_options: scenario overrides for every env.
        algo_options: per-algorithm config overrides.
        train: training budget (``frames``, ``time_limit``) for every learning algorithm.
        out: results directory.
        workers: local worker processes.
    """

    envs: list[str] = field(default_factory=lambda: list(DEFAULT_ENVS))
    algos: list[str] = field(default_factory=lambda: ["all"])
    seeds: list[int] = field(default_factory=lambda: [0])
    protocol: EvalProtocol = field(default_factory=EvalProtocol)
    env_options: dict[str, Any] = field(default_factory=dict)
    algo_options: dict[str, dict[str, Any]] = field(default_factory=dict)
    train: dict[str, Any] = field(default_factory=dict)
    out: str = "results"
    workers: int = 1

    def algo_ids(self) -> list[str]:
        """The algorithm ids with ``all`` expanded, in the given order, without duplicates."""
        ids: list[str] = []
        for algo in self.algos:
            for item in algo_registry.ids() if algo == "all" else [algo]:
                if item not in ids:
                    ids.append(item)
        return ids

    def cells(self, *, with_references: bool = True) -> list[Cell]:
        """Every cell of the grid.

        With ``with_references``, all-robot and the oracle are added for every env (once, at the
        first seed: both are deterministic) when the grid does not ask for them, so the normalised
        score can always be computed.

        Raises:
            UnknownIdError: for unknown env or algorithm ids.
            GridError: for an empty grid or options given for an algorithm not in it.
        """
        if not self.envs or not self.algos or not self.seeds:
            raise GridError("a grid needs at least one env, one algorithm and one seed")
        for env_id in self.envs:
            env_registry.get(env_id)
        algos = self.algo_ids()
        for algo in algos:
            algo_registry.get(algo)
        stray = sorted(set(self.algo_options) - set(algos))
        if stray:
            raise GridError(f"algo_options given for {', '.join(stray)}, which the grid does not run")
        cells = []
        for env_id in self.envs:
            for algo in algos:
                for seed in self.seeds:
                    cells.append(self._cell(env_id, algo, seed))
            if with_references:
                for ref in REFERENCE_ALGOS:
                    if ref not in algos:
                        cells.append(self._cell(env_id, ref, self.seeds[0]))
        return cells

    def _cell(self, env_id: str, algo: str, seed: int) -> Cell:
        options = dict(self.algo_options.get(algo, {}))
        if algo_registry.get(algo).learns:
            options = {**self.train, **options}
        return Cell(
            env_id=env_id,
            algo=algo,
            seed=int(seed),
            env_options=dict(self.env_options),
            algo_options=options,
            protocol=self.protocol,
        )


def load_grid(path: str | Path) -> Grid:
    """Read a grid file.

    Raises:
        GridError: if the file is missing, is not valid TOML, or has unknown or mistyped keys.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise GridError(f"grid file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise GridError(f"cannot read grid file {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise GridError(f"{path} is not valid TOML: {exc}") from None
    unknown = sorted(set(data) - _KEYS)
    if unknown:
        raise GridError(f"{path}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(_KEYS))})")
    grid = Grid()

    def as_list(key: str, kind: type) -> list:
        value = data[key]
        value = [value] if isinstance(value, (str, int)) and not isinstance(value, bool) else value
        if not isinstance(value, list) or not all(isinstance(v, kind) and not isinstance(v, bool) for v in value):
            raise GridError(f"{path}: {key} must be a list of {kind.__name__}s")
        return value

    if "envs" in data:
        grid.envs = as_list("envs", str)
    if "algos" in data:
        grid.algos = as_list("algos", str)
    if "seeds" in data:
        grid.seeds = as_list("seeds", int)
    if "out" in data:
        grid.out = str(data["out"])
    if "workers" in data:
        if not isinstance(data["workers"], int) or data["workers"] < 1:
            raise GridError(f"{path}: workers must be a positive integer")
        grid.workers = data["workers"]
    for key in ("protocol", "env_options", "algo_options", "train"):
        if key in data and not isinstance(data[key], dict):
            raise GridError(f"{path}: [{key}] must be a table")
    if "protocol" in data:
        try:
            grid.protocol = EvalProtocol.from_config(data["protocol"])
        except (TypeError, ValueError) as exc:
            raise GridError(f"{path}: [protocol]: {exc}") from None
        stray = sorted(set(data["protocol"]) - {"num_traces", "budget_fracs", "trials"})
        if stray:
            raise GridError(f"{path}: [protocol] has unknown key(s) {', '.join(stray)}")
    stray = sorted(set(data.get("train", {})) - _TRAIN_KEYS)
    if stray:
        raise GridError(f"{path}: [train] has unknown key(s) {', '.join(stray)} (known: frames, time_limit)")
    grid.train = dict(data.get("train", {}))
    grid.env_options = dict(data.get("env_options", {}))
    algo_options = data.get("algo_options", {})
    for algo, options in algo_options.items():
        if not isinstance(options, dict):
            raise GridError(f"{path}: [algo_options.{algo}] must be a table")
    grid.algo_options = {k: dict(v) for k, v in algo_options.items()}
    return grid
