"""Result files: one directory per cell, written atomically, concatenated by glob.

A run directory holds ``run.json`` (resolved config, status, timings, versions) and, for a
finished run, ``episodes.parquet`` (one row per evaluation episode). Every file is written to a
temporary name and renamed into place, and ``run.json`` is written last, so a crash loses at most
the cell in progress and a rerun can tell finished cells from the rest.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from offbench.atomic import atomic_write, atomic_write_json, atomic_write_text
from offbench.contract import REFERENCE_IDS
from offbench.errors import first_line, one_line

# canonical_json, versions and git_commit live in offbench.provenance, the file names in
# offbench.schema; all stay importable from here.
from offbench.provenance import canonical_json, git_commit, versions
from offbench.schema import EPISODES_FILE, RUN_FILE

__all__ = [
    "atomic_write_text",
    "atomic_write_json",
    "atomic_write_parquet",
    "file_sha256",
    "run_files",
    "read_run",
    "Results",
    "load_results",
    "load_episodes",
    "ResultsError",
    "versions",
    "git_commit",
]


class ResultsError(ValueError):
    """A results directory that cannot be read (the message says why)."""


def atomic_write_parquet(path: str | Path, frame: pd.DataFrame) -> Path:
    """Write a frame as Parquet, atomically."""
    return atomic_write(path, lambda tmp: frame.to_parquet(tmp, index=False))


def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _hidden(path: Path, root: Path) -> bool:
    return any(part.startswith(".") for part in path.relative_to(root).parts[:-1])


def run_files(results_dir: str | Path) -> list[Path]:
    """Every run.json under a results directory, skipping hidden directories (staging areas)."""
    root = Path(results_dir)
    return sorted(p for p in root.rglob(RUN_FILE) if not _hidden(p, root))


def read_run(run_dir: str | Path) -> dict[str, Any] | None:
    """The run.json of a run directory, or None if there is none (or it is unreadable)."""
    path = Path(run_dir) / RUN_FILE
    try:
        run = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return run if isinstance(run, dict) else None


@dataclass
class Results:
    """Everything a results directory holds, and what was left out of it and why.

    Attributes:
        root: the results directory.
        episodes: the rows of every finished (``ok``) run whose table is sound, concatenated.
        runs: ``run_id -> run.json`` of those runs.
        run_dirs: ``run_id -> run directory`` of those runs.
        failed: the run.json of every failed run.
        ignored: ``(path, reason)`` of everything else left out: an episodes table with no
            run.json beside it, an unreadable run.json, an unreadable or truncated table, a table
            whose row count or run_id disagrees with its run.json, a run not finished, a run id
            seen twice.
        variants: ``run_id -> label`` of runs whose ``algo`` in ``episodes`` was renamed because
            the directory holds the same policy on the same env and protocol under more than one
            configuration (``"ppo [epochs=2, frames=1500000]"``): pooled, they would be scored as
            one policy (see :func:`load_results`).
        fleet_episodes: the rows of the sound finished runs of fleet scenarios (one row per
            robot-episode, :data:`offbench.fleet_eval.FLEET_TABLE_COLUMNS`), kept apart from
            ``episodes``: a fleet is scored against its own references (:mod:`offbench.fleet_scores`).
    """

    root: Path
    episodes: pd.DataFrame
    runs: dict[str, dict[str, Any]] = field(default_factory=dict)
    run_dirs: dict[str, Path] = field(default_factory=dict)
    failed: list[dict[str, Any]] = field(default_factory=list)
    ignored: list[tuple[Path, str]] = field(default_factory=list)
    variants: dict[str, str] = field(default_factory=dict)
    fleet_episodes: pd.DataFrame = field(default_factory=pd.DataFrame)

    def left_out(self) -> list[str]:
        """One line per failed run and per ignored item: what a summary must say it left out."""
        lines = []
        for run in self.failed:
            error = first_line(run.get("error"), "no error recorded")
            lines.append(f"failed run {run.get('run_id', '?')}: {error}")
        lines.extend(f"ignored {path}: {reason}" for path, reason in self.ignored)
        return lines


def _expected_rows(run: dict[str, Any]) -> int | None:
    """Rows the run's episodes table should have, from its run.json (None if it cannot say)."""
    recorded = run.get("episodes")
    if isinstance(recorded, int) and not isinstance(recorded, bool):
        return recorded
    protocol = (run.get("config") or {}).get("protocol")
    if not isinstance(protocol, dict):
        return None
    try:
        return int(protocol["num_traces"]) * len(protocol["budget_fracs"]) * int(protocol["trials"])
    except (KeyError, TypeError, ValueError):
        return None


def _table_problem(table: pd.DataFrame, run_id: str, run: dict[str, Any]) -> str | None:
    """Why an episodes table disagrees with its run.json, or None when it agrees."""
    if "run_id" not in table:
        return "the episodes table has no run_id column"
    ids = sorted(set(table["run_id"].astype(str)))
    if ids != [run_id]:
        shown = ", ".join(ids[:3]) + (", ..." if len(ids) > 3 else "") if ids else "none"
        return f"the episodes table's run_id ({shown}) is not its {RUN_FILE}'s ({run_id})"
    expected = _expected_rows(run)
    if expected is not None and len(table) != expected:
        return f"the episodes table has {len(table)} rows; its {RUN_FILE}'s protocol makes {expected}"
    return None


def load_results(results_dir: str | Path) -> Results:
    """Read every run under a directory, keeping the sound finished runs and saying what was not.

    Run directories are found by their ``run.json`` (at any depth); episodes tables without one
    are found too, and listed as ignored. A finished run's table is kept only if it reads in full
    and agrees with its run.json (its run_id, and as many rows as its protocol makes).

    Args:
        results_dir: a directory of run directories (``offbench run --out``), gathered from anywhere.

    Returns:
        The :class:`Results`; ``ignored`` is sorted by path.

    Raises:
        ResultsError: if the directory does not exist or holds no finished run (the message
            counts the failed and ignored ones and gives the first reason).
    """
    root = Path(results_dir)
    if not root.is_dir():
        raise ResultsError(f"results directory not found: {root}")
    frames: list[pd.DataFrame] = []
    fleet_frames: list[pd.DataFrame] = []
    results = Results(root=root, episodes=pd.DataFrame())
    found = run_files(root)
    with_run = {path.parent for path in found}
    for table in sorted(root.rglob(EPISODES_FILE)):
        if _hidden(table, root):
            continue  # staging areas of runs in progress
        if table.parent not in with_run:
            results.ignored.append((table, f"an episodes table with no {RUN_FILE} beside it (an unfinished or partly copied run)"))
    for run_file in found:
        run_dir = run_file.parent
        try:
            run = json.loads(run_file.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            results.ignored.append((run_file, f"cannot be read as JSON: {one_line(exc, kind=False)}"))
            continue
        if not isinstance(run, dict):
            results.ignored.append((run_file, "not a JSON object"))
            continue
        status = run.get("status")
        if status == "failed":
            results.failed.append(run)
            continue
        if status != "ok":
            results.ignored.append((run_file, f"status {status!r}, not a finished run"))
            continue
        run_id = str(run.get("run_id") or run_dir.name)
        table_path = run_dir / EPISODES_FILE
        if not table_path.exists():
            results.ignored.append((run_dir, f"{RUN_FILE} says ok but there is no {EPISODES_FILE}"))
            continue
        if run_id in results.runs:
            results.ignored.append((run_dir, f"run {run_id} is already read from {results.run_dirs[run_id]}"))
            continue
        try:
            table = pd.read_parquet(table_path)
        except Exception as exc:  # pyarrow raises several types for torn or foreign files
            results.ignored.append((table_path, f"cannot be read (truncated or not Parquet): {one_line(exc, kind=False)}"))
            continue
        problem = _table_problem(table, run_id, run)
        if problem is not None:
            results.ignored.append((table_path, problem))
            continue
        (fleet_frames if "fleet_episode" in table.columns else frames).append(table)
        results.runs[run_id] = run
        results.run_dirs[run_id] = run_dir
    results.ignored.sort(key=lambda item: str(item[0]))
    if not frames and not fleet_frames:
        why = f"; first ignored: {results.ignored[0][0]}: {results.ignored[0][1]}" if results.ignored else ""
        raise ResultsError(
            f"no finished runs under {root} ({len(results.failed)} failed, {len(results.ignored)} ignored{why})"
        )
    if fleet_frames:
        results.fleet_episodes = pd.concat(fleet_frames, ignore_index=True)
    if frames:
        results.episodes = pd.concat(frames, ignore_index=True)
        _label_variants(results)
    return results


#: Columns that make one policy's runs comparable: the block (env, its options, the protocol) and the policy.
_POLICY_KEYS = ("env_id", "env_config", "protocol", "algo")


def _label_variants(results: Results) -> None:
    """Give each configuration of a policy its own name where a directory holds several.

    A results directory can hold the same policy on the same env twice: runs of an earlier
    configuration (another training budget, a changed default, an ``--algo-opt`` sweep written to
    the same ``--out``) beside the current ones. Pooled under one name they would be averaged as
    seeds of one policy. Instead every run of such a policy is renamed ``"<algo> [key=value, ...]"``
    with the hyperparameters in which its configuration differs from the others (its run id when
    two runs share a configuration and a seed). The reference policies are never renamed: they
    have no configuration and are paired by name.
    """
    episodes = results.episodes
    keys = [key for key in _POLICY_KEYS if key in episodes.columns]  # older tables lack "protocol"
    if "algo" not in keys or "seed" not in episodes:
        return
    per_run = episodes.drop_duplicates("run_id")[[*keys, "seed", "run_id"]]
    for group_key, group in per_run.groupby(keys, dropna=False, sort=False):
        algo = group_key[-1]
        if algo in REFERENCE_IDS or len(group) < 2:
            continue
        configs = {rid: dict(results.runs[rid].get("algo_config") or {}) for rid in group.run_id}
        if len({canonical_json(config) for config in configs.values()}) > 1:
            differing = sorted({key for config in configs.values() for key in config
                                if len({canonical_json(c.get(key)) for c in configs.values()}) > 1})
            for rid, config in configs.items():
                shown = ", ".join(f"{key}={json.dumps(config[key], default=str) if key in config else '-'}"
                                  for key in differing)
                results.variants[rid] = f"{algo} [{shown}]"
        elif group.seed.duplicated().any():  # one configuration, a seed twice: keep both apart
            for rid in group.run_id:
                results.variants[rid] = f"{algo} [{rid}]"
    if results.variants:
        renamed = episodes.run_id.map(results.variants)
        episodes["algo"] = renamed.fillna(episodes["algo"])


def load_episodes(results_dir: str | Path) -> tuple[pd.DataFrame, list[dict[str, Any]]]:
    """Concatenate the episodes tables of every finished run under a directory.

    A thin wrapper of :func:`load_results` for callers that need only the rows and the failures.

    Returns:
        ``(episodes, failed)``: all rows of sound finished runs, and the run.json of every run
        that failed.

    Raises:
        ResultsError: if the directory does not exist or holds no finished run.
    """
    results = load_results(results_dir)
    return results.episodes, results.failed
