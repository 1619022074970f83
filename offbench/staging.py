"""Staging and publishing: a cell runs in a directory of its own and replaces its run directory
only when it finished.

So a crash loses at most the cell in progress, a reader never sees a half-written run directory,
and a rerun never replaces an ``ok`` result with a failed one (the pipeline records such a failure
beside the kept result, in ``last_failure.json``). Staging directories live under the results
directory's hidden ``.staging`` (:data:`~offbench.schema.STAGING_DIR`), so they are on the same
file system and a rename publishes them.

A staging directory's name says who made it: ``RUN_ID.RANDOM.NODE-PID``, the process id and a tag
of the machine (and process namespace) it runs on. So a later run removes what a killed run left
behind as soon as it can tell that the process that made it is gone (:func:`sweep_staging`),
instead of a day later; a directory of another machine, or of a process still running, is kept.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import shutil
import socket
import time
import uuid
from pathlib import Path

from offbench.schema import FAILURE_FILE, STAGING_DIR

__all__ = ["staging_dir", "publish", "sweep_staging", "staging_owner", "STALE_SECONDS"]

#: Staging directories older than this are leftovers of killed runs (a running cell's is younger),
#: whoever made them.
STALE_SECONDS = 86_400

_OWNER = re.compile(r"^(?P<node>[0-9a-f]{8})-(?P<pid>[0-9]+)$")


@functools.lru_cache(maxsize=1)
def _node_tag() -> str:
    """8 hex digits naming this machine and process namespace: the same for every process that
    sees the same process ids, different on another node or in another container."""
    parts = [socket.gethostname()]
    for path in ("/proc/sys/kernel/random/boot_id", "/proc/self/ns/pid"):
        try:
            parts.append(os.readlink(path) if path.endswith("/pid") else Path(path).read_text().strip())
        except OSError:
            pass
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:8]


def staging_dir(out_dir: Path, run_id: str) -> Path:
    """A new, empty staging directory for one attempt at the cell ``run_id`` (named after this process)."""
    staging = out_dir / STAGING_DIR / f"{run_id}.{uuid.uuid4().hex[:8]}.{_node_tag()}-{os.getpid()}"
    staging.mkdir(parents=True)
    return staging


def staging_owner(path: Path) -> tuple[str, int] | None:
    """``(node tag, pid)`` of the process that made a staging directory, or None for a name that
    does not say (an older offbench's, or a directory moved aside by :func:`publish`)."""
    found = _OWNER.match(path.name.rsplit(".", 1)[-1])
    return (found["node"], int(found["pid"])) if found else None


def _process_alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        return state not in ("Z", "X")  # a zombie has finished: only its parent has not reaped it
    except (OSError, IndexError):
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # it exists (another user's process)
        return True
    return True


def _left_behind(path: Path, node: str) -> bool:
    """Whether a staging directory belongs to no running cell: its maker, on this node, is gone,
    or it is older than :data:`STALE_SECONDS`."""
    owner = staging_owner(path)
    if owner is not None and owner[0] == node and owner[1] != os.getpid() and not _process_alive(owner[1]):
        return True
    try:
        return time.time() - path.stat().st_mtime > STALE_SECONDS
    except FileNotFoundError:
        return False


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
    """Remove staging leftovers of cells that are no longer running (killed runs).

    A directory is a leftover when the process that made it (on this node) is gone, or when it is
    older than a day (a directory of another node, or of an older offbench whose names do not say
    who made them). ``.staging`` itself goes when it is empty.
    """
    staging = out / STAGING_DIR
    if not staging.is_dir():
        return
    node = _node_tag()
    for path in staging.iterdir():
        if _left_behind(path, node):
            shutil.rmtree(path, ignore_errors=True)
    try:
        staging.rmdir()
    except OSError:
        pass
