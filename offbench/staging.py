"""Staging and publishing: a cell runs in a directory of its own and replaces its run directory
only when it finished.

So a crash loses at most the cell in progress, a reader never sees a half-written run directory,
and a rerun never replaces an ``ok`` result with a failed one (the pipeline records such a failure
beside the kept result, in ``last_failure.json``). Staging directories live under the results
directory's hidden ``.staging`` (:data:`~offbench.schema.STAGING_DIR`), so they are on the same
file system and a rename publishes them.
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
from pathlib import Path

from offbench.schema import FAILURE_FILE, STAGING_DIR

__all__ = ["staging_dir", "publish", "sweep_staging", "STALE_SECONDS"]

#: Staging directories older than this are leftovers of killed runs (a running cell's is younger).
STALE_SECONDS = 86_400


def staging_dir(out_dir: Path, run_id: str) -> Path:
    """A new, empty staging directory for one attempt at the cell ``run_id``."""
    staging = out_dir / STAGING_DIR / f"{run_id}.{uuid.uuid4().hex[:8]}"
    staging.mkdir(parents=True)
    return staging


def publish(staging: Path, run_dir: Path) -> None:
    """Move a finished staging directory into place, replacing the old run directory.

    Raises:
        OSError: if it cannot be moved into place.
    """
    for _ in range(10):
        try:
            os.rename(staging, run_dir)
            break
        except OSError:
            if not run_dir.exists():
                raise
            # Move the old directory aside first (another run of the same cell may race us).
            aside = run_dir.parent / STAGING_DIR / f"{run_dir.name}.old.{uuid.uuid4().hex[:8]}"
            try:
                os.rename(run_dir, aside)
            except FileNotFoundError:
                continue
            shutil.rmtree(aside, ignore_errors=True)
    else:
        raise OSError(f"could not move {staging} into place as {run_dir}")
    (run_dir / FAILURE_FILE).unlink(missing_ok=True)


def sweep_staging(out: Path) -> None:
    """Remove staging leftovers of cells that are no longer running (killed runs)."""
    staging = out / STAGING_DIR
    if not staging.is_dir():
        return
    for path in staging.iterdir():
        try:
            age = time.time() - path.stat().st_mtime
        except FileNotFoundError:
            continue
        # Only leftovers: a concurrent run's staging directory is younger than a day.
        if age > STALE_SECONDS:
            shutil.rmtree(path, ignore_errors=True)
    try:
        staging.rmdir()
    except OSError:
        pass
