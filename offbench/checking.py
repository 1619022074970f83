"""Checking a grid before any work starts, and the fingerprint each cell is resumed by.

:func:`check_cells` is the one door every grid passes (the CLI, :func:`offbench.api.run`, and a
cell run on its own): ids, options, duplicates, the size of the grid and of tuning sweeps, and
that every split a cell reads builds, with enough test traces for the protocol. It returns each
cell with its *fingerprint*: the cell's config, the algorithm's resolved config, the source of
the env and policy entries (distribution, version and code digest, see
:mod:`offbench.provenance`), the digests of the trace banks of every split it uses, and the
versions of the libraries that decide the numbers. :func:`dispatch_order` and
:func:`estimate_seconds` use the same resolved configs to start long cells first.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from offbench.building import check_env_options, make_env, resolve_algo_config
from offbench.cells import Cell, CheckedCell, cell_of
from offbench.contract import AlgoEntry
from offbench.fleets import (
    algos_for,
    check_fleet_env_options,
    envs_for,
    get_algo_entry,
    get_env_entry,
    is_fleet,
    make_fleet_env,
)
from offbench.options import OptionError
from offbench.provenance import library_versions

__all__ = [
    "check_cells",
    "cell_fingerprint",
    "dispatch_order",
    "estimate_seconds",
    "GridTooLargeError",
    "LARGE",
]

#: Grids and tuning sweeps above this size need the user's confirmation (``--yes``).
LARGE = 1000


class GridTooLargeError(ValueError):
    """A grid or a tuning sweep above :data:`LARGE` that the user did not confirm."""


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
                build = make_fleet_env if is_fleet(cell.env_id) else make_env
                env = build(cell.env_id, num_envs=1, seed=cell.seed, split=split, **cell.env_options)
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


def cell_fingerprint(cell: Cell, entry: AlgoEntry, algo_config: dict[str, Any], inputs: dict[str, str]) -> dict[str, Any]:
    """What decides a cell's results: config, code, inputs and library versions.

    Args:
        cell: the cell.
        entry: its algorithm's entry.
        algo_config: the resolved algorithm config.
        inputs: ``{split: digest}`` of every trace bank the cell uses.
    """
    algo_source = algos_for(cell.env_id).source(cell.algo)
    env_source = envs_for(cell.env_id).source(cell.env_id)
    return {
        "cell": cell.config(),
        "algo_config": algo_config,
        "algo_source": {**algo_source.to_dict(), "code": algo_source.code_digest()},
        "env_source": {**env_source.to_dict(), "code": env_source.code_digest()},
        "inputs": dict(sorted(inputs.items())),
        "libraries": library_versions(),
    }


def _cell_splits(entry: AlgoEntry) -> list[str]:
    return ["test", *entry.used_splits]


#: The training speed assumed for a learner that declares none (``AlgoEntry.frames_per_second``).
DEFAULT_FRAMES_PER_SECOND = 10_000.0


def estimate_seconds(entry: AlgoEntry, config: dict[str, Any]) -> float:
    """A rough wall-time estimate of one cell, for the size warning (not a promise)."""
    seconds = 5.0
    if entry.learns:
        frames = float(config.get("frames", 1_000_000))
        seconds += frames / float(entry.frames_per_second or DEFAULT_FRAMES_PER_SECOND)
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
        cell = cell_of(item)
        try:
            entry = get_algo_entry(cell.env_id, cell.algo)
        except Exception:  # an unknown or broken id fails in its cell, with its reason
            return 0.0
        try:
            if isinstance(item, CheckedCell):
                config = dict(item.fingerprint.get("algo_config") or {})
            else:
                config = resolve_algo_config(entry, cell.algo_options, cell.env_id)
            return estimate_seconds(entry, config)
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
        fleet = is_fleet(cell.env_id)
        get_env_entry(cell.env_id)
        if (cell.env_id, cell.env_config) not in env_checked:
            (check_fleet_env_options if fleet else check_env_options)(cell.env_id, cell.env_options)
            env_checked.add((cell.env_id, cell.env_config))
        entry = get_algo_entry(cell.env_id, cell.algo)
        resolved.append((cell, entry, resolve_algo_config(entry, cell.algo_options, cell.env_id)))

    estimate = sum(estimate_seconds(e, c) for _, e, c in resolved) / max(1, workers)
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
