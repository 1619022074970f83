"""Seed sharing: a policy whose results do not depend on the seed is evaluated once per grid.

An entry registered with ``seed_invariant=True`` (every built-in heuristic and the oracle) gives
the same episodes on every cell seed: it learns nothing, draws nothing at random, and its fits
and sweeps use fixed seeds of their own. Running it on seeds 1 and 2 would only repeat seed 0's
work, and for ``calibrated`` that is most of a Faces grid's non-learning time.

So :func:`plan_sharing` groups a grid's cells of such entries by everything but the seed; the
lowest seed of each group is its *source* and runs as usual, and every other cell of the group
(a *copy*) gets the source's table with its own ``run_id`` and ``seed``
(:func:`write_copy`). A copy is a run directory like any other: its own ``run.json`` (its config,
its own fingerprint, ``"shared_from"`` naming the source run and its table's checksum), so resume,
``offbench report`` and ``offbench evaluate`` treat it as they treat a run. ``offbench evaluate``
on a copy rebuilds the policy with the copy's own seed and plays it again, which is how to check
the claim for any one cell; tests/test_sharing.py checks it for every built-in entry on every
scenario.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from offbench.atomic import atomic_write_json
from offbench.cells import Cell, CheckedCell, cell_of, run_header
from offbench.fleets import get_algo_entry
from offbench.provenance import canonical_json
from offbench.results import atomic_write_parquet, file_sha256, read_run
from offbench.resume import verify_episodes
from offbench.schema import EPISODES_FILE, RUN_FILE
from offbench.staging import publish, staging_dir

__all__ = ["plan_sharing", "write_copy", "share_key"]


def share_key(cell: Cell) -> str:
    """What a cell shares with the other seeds of its group: its config without the seed."""
    config = cell.config()
    config.pop("seed")
    return canonical_json(config)


def _invariant(cell: Cell) -> bool:
    try:
        return bool(get_algo_entry(cell.env_id, cell.algo).seed_invariant)
    except Exception:  # an unknown id fails in its own cell, with its reason
        return False


def plan_sharing(items: Sequence[Cell | CheckedCell]) -> dict[int, int]:
    """``{copy index: source index}`` over ``items``: for each group of seed-invariant cells that
    differ only in their seed, every cell but the lowest seed's copies that one."""
    groups: dict[str, list[int]] = {}
    for i, item in enumerate(items):
        cell = cell_of(item)
        if _invariant(cell):
            groups.setdefault(share_key(cell), []).append(i)
    plan: dict[int, int] = {}
    for members in groups.values():
        source = min(members, key=lambda i: cell_of(items[i]).seed)
        plan.update({i: source for i in members if cell_of(items[i]).seed != cell_of(items[source]).seed})
    return plan


def write_copy(source_dir: Path, cell: Cell, fingerprint: dict[str, Any], out_dir: Path) -> Path:
    """Write ``cell``'s run directory as a copy of the finished run in ``source_dir``.

    The copy's table is the source's with ``run_id`` and ``seed`` set to the cell's; its
    ``run.json`` is the source's with the cell's own config, fingerprint and provenance, and
    ``shared_from`` naming the source.

    Raises:
        ValueError: if the source is not a finished, intact run of the same policy, env, options
            and protocol.
    """
    source = read_run(source_dir)
    if source is None or source.get("status") != "ok":
        raise ValueError(f"its source {source_dir.name} has no finished result")
    source_cell = Cell(**{**cell.__dict__, "seed": int(source["config"]["seed"])})
    if canonical_json(source.get("config")) != canonical_json(source_cell.config()):
        raise ValueError(f"its source {source_dir.name} is a run of another config")
    problem = verify_episodes(source_dir, source_cell, source)
    if problem:
        raise ValueError(f"its source {source_dir.name}'s episodes table {problem}")
    for part in ("algo_config", "algo_source", "env_source", "inputs", "libraries"):
        if canonical_json(source.get("fingerprint", {}).get(part)) != canonical_json(fingerprint.get(part)):
            raise ValueError(f"its source {source_dir.name} was made by other code, inputs or settings ({part})")
    started = time.time()
    table = pd.read_parquet(source_dir / EPISODES_FILE)
    table["run_id"] = cell.run_id
    table["seed"] = np.full(len(table), cell.seed, dtype=table["seed"].dtype)
    staging = staging_dir(out_dir, cell.run_id)
    atomic_write_parquet(staging / EPISODES_FILE, table)
    record = {
        **{k: v for k, v in source.items() if k not in ("timings", "shared_from")},
        **run_header(cell, fingerprint, started),
        "episodes_sha256": file_sha256(staging / EPISODES_FILE),
        "episodes": len(table),
        "shared_from": {"run_id": source["run_id"], "episodes_sha256": source["episodes_sha256"]},
        "timings": {"total_s": time.time() - started},
    }
    atomic_write_json(staging / RUN_FILE, record)
    publish(staging, out_dir / cell.run_id)
    return out_dir / cell.run_id
