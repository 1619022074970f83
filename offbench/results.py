"""Result files: one directory per cell, written atomically, concatenated by glob.

A run directory holds ``run.json`` (resolved config, status, timings, versions) and, for a
finished run, ``episodes.parquet`` (one row per evaluation episode). Every file is written to a
temporary name and renamed into place, and ``run.json`` is written last, so a crash loses at most
the cell in progress and a rerun can tell finished cells from the rest.
"""

from __future__ import annotations

import hashlib
import json
import platform
import subprocess
from pathlib import Path
from typing import Any

import pandas as pd

from .atomic import atomic_write, atomic_write_json, atomic_write_text

__all__ = [
    "atomic_write_text",
    "atomic_write_json",
    "atomic_write_parquet",
    "file_sha256",
    "run_files",
    "read_run",
    "load_episodes",
    "ResultsError",
    "versions",
    "git_commit",
]

RUN_FILE = "run.json"
EPISODES_FILE = "episodes.parquet"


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


def run_files(results_dir: str | Path) -> list[Path]:
    """Every run.json under a results directory, skipping hidden directories (staging areas)."""
    root = Path(results_dir)
    return sorted(
        p for p in root.rglob(RUN_FILE)
        if not any(part.startswith(".") for part in p.relative_to(root).parts[:-1])
    )


def read_run(run_dir: str | Path) -> dict[str, Any] | None:
    """The run.json of a run directory, or None if there is none (or it is unreadable)."""
    path = Path(run_dir) / RUN_FILE
    try:
        run = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return run if isinstance(run, dict) else None


def load_episodes(results_dir: str | Path) -> tuple[pd.DataFrame, list[dict[str, Any]]]:
    """Concatenate the episodes tables of every finished run under a directory.

    Returns:
        ``(episodes, failed)``: all rows of runs whose status is ``ok``, and the run.json of
        every run that failed (so callers can say which were left out).

    Raises:
        ResultsError: if the directory does not exist, holds no finished run, or a table is corrupt.
    """
    root = Path(results_dir)
    if not root.is_dir():
        raise ResultsError(f"results directory not found: {root}")
    frames, failed = [], []
    for run_file in run_files(root):
        run = read_run(run_file.parent)
        if run is None:
            raise ResultsError(f"{run_file} is not valid JSON")
        if run.get("status") != "ok":
            failed.append(run)
            continue
        table = run_file.parent / EPISODES_FILE
        try:
            frames.append(pd.read_parquet(table))
        except Exception as exc:
            raise ResultsError(f"{table} cannot be read: {exc}") from exc
    if not frames:
        raise ResultsError(f"no finished runs under {root} ({len(failed)} failed)")
    return pd.concat(frames, ignore_index=True), failed


def git_commit(path: str | Path | None = None) -> str | None:
    """The commit of the git checkout holding ``path`` (this package by default), if any.

    A ``-dirty`` suffix marks uncommitted changes.
    """
    where = Path(path) if path else Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(where), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("-dirty" if dirty else "") if commit else None


def versions() -> dict[str, Any]:
    """Versions of offbench and the libraries that decide its numbers."""
    import numpy
    import tensordict
    import torch
    import torchrl

    from . import __version__

    return {
        "offbench": __version__,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "numpy": numpy.__version__,
        "pandas": pd.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "git_commit": git_commit(),
    }
