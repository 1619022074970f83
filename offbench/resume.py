"""Resume: whether a finished result can be reused, or why its cell must run again.

Resume is keyed on content. A finished cell is skipped only when its run.json says ``ok``, its
episodes table reads back whole (schema, row count, run id, the checksum run.json recorded) and
its fingerprint (see :mod:`offbench.checking`) is unchanged. Otherwise it is rerun and the outcome
says why (:func:`why_stale`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd

from offbench.cells import Cell
from offbench.fleets import is_fleet
from offbench.provenance import canonical_json
from offbench.results import file_sha256
from offbench.schema import EPISODE_COLUMNS, EPISODES_FILE, ID_COLUMNS, RUN_FILE

__all__ = ["why_stale", "verify_episodes", "FINGERPRINT_PARTS"]

#: The parts of a fingerprint, in the order they are compared, with the reason a change gives.
FINGERPRINT_PARTS = {
    "cell": "its config changed",
    "algo_config": "its resolved algorithm config changed (defaults or presets)",
    "algo_source": "the policy's code or version changed",
    "env_source": "the scenario's code or version changed",
    "inputs": "its traces changed",
    "libraries": "library versions changed",
}


def why_stale(previous: dict[str, Any] | None, fingerprint: dict[str, Any], run_dir: Path, cell: Cell) -> str | None:
    """None if the finished result in ``run_dir`` can be reused, else the reason it cannot."""
    if previous is None:
        return "new" if not (run_dir / EPISODES_FILE).exists() else f"its {RUN_FILE} is missing or unreadable"
    if previous.get("status") != "ok":
        return "it failed before"
    old = previous.get("fingerprint")
    if not isinstance(old, dict):
        return "it was made by an older offbench (no fingerprint)"
    for part, reason in FINGERPRINT_PARTS.items():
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
        return f"does not match the checksum in {RUN_FILE} (changed or swapped)"
    try:
        table = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for a truncated file
        return f"cannot be read ({type(exc).__name__})"
    if is_fleet(cell.env_id):
        from offbench.fleet_eval import FLEET_TABLE_COLUMNS

        missing = [c for c in FLEET_TABLE_COLUMNS if c not in table.columns]
        if missing:
            return f"lacks column(s) {', '.join(missing)}"
        fleets, robots = table["fleet_episode"].nunique(), table["robot"].nunique()
        if fleets != cell.protocol.num_episodes or len(table) != fleets * robots:
            return (f"has {len(table)} rows over {fleets} fleet episodes, the protocol plays "
                    f"{cell.protocol.num_episodes} fleet episodes of {robots} robots")
    else:
        missing = [c for c in (*ID_COLUMNS, *EPISODE_COLUMNS) if c not in table.columns]
        if missing:
            return f"lacks column(s) {', '.join(missing)}"
        if len(table) != cell.protocol.num_episodes:
            return f"has {len(table)} rows, the protocol plays {cell.protocol.num_episodes}"
    for column, value in (("run_id", cell.run_id), ("algo", cell.algo), ("env_id", cell.env_id)):
        if set(table[column].unique()) != {value}:
            return f"belongs to another run ({column} is not {value!r})"
    return None
