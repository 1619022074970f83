"""The cell model: one (env, algorithm, seed, options) combination, and what happened to it.

A :class:`Cell` is what a grid is made of and what :func:`offbench.pipeline.run_cell` runs; its
:attr:`~Cell.run_id` names its run directory. :func:`offbench.checking.check_cells` turns cells
into :class:`CheckedCell` (a cell with its resume fingerprint), and every run of a cell ends in a
:class:`CellOutcome`.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from offbench.errors import one_line
from offbench.evaluation import EvalProtocol
from offbench.provenance import canonical_json, versions
from offbench.schema import RUN_FILE

__all__ = ["Cell", "CellOutcome", "CheckedCell", "cell_from_run", "cell_of", "run_header"]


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
        shared_from: for a seed-invariant policy's cell that copied another seed's table
            (:mod:`offbench.sharing`), that cell's run id.
    """

    cell: Cell
    status: str
    run_dir: Path
    seconds: float = 0.0
    error: str | None = None
    note: str | None = None
    kept_previous: bool = False
    shared_from: str | None = None


@dataclass(frozen=True)
class CheckedCell:
    """A validated cell with its resume fingerprint (from :func:`offbench.checking.check_cells`)."""

    cell: Cell
    fingerprint: dict[str, Any]


def cell_of(item: Cell | CheckedCell) -> Cell:
    """The cell of a cell or a checked cell."""
    return item.cell if isinstance(item, CheckedCell) else item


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
        raise ValueError(f"{RUN_FILE} does not describe a cell ({one_line(exc)})") from None


def run_header(cell: Cell, fingerprint: dict[str, Any], started: float) -> dict[str, Any]:
    """The first entries of a cell's ``run.json``: its id, config, fingerprint, versions and start."""
    return {
        "run_id": cell.run_id,
        "config": cell.config(),
        "config_hash": cell.config_hash(),
        "fingerprint": fingerprint,
        "versions": versions(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(started)),
    }
