"""The on-disk cache of LIDAR scan tables and trace banks.

Simulating the scans of a scenario's drives is the one slow part of building it (about a minute
on two cores), so the scan table and the banks made from it are cached in
``$OFFBENCH_CACHE_DIR/lidar`` (default ``$XDG_CACHE_HOME/offbench/lidar``, else
``~/.cache/offbench/lidar``), under a key that hashes the generator version and every parameter
that changes the result. Files are written atomically (:mod:`offbench.atomic`), so concurrent
builders and crashes never leave a torn file: at worst two processes build the same entry and
the second rename wins with identical content. Delete the directory to rebuild.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

__all__ = ["CACHE_VARIABLE", "cache_dir", "cache_key"]

#: Environment variable that moves offbench's cache.
CACHE_VARIABLE = "OFFBENCH_CACHE_DIR"


def cache_dir() -> Path:
    """The LIDAR cache directory (not created here)."""
    root = os.environ.get(CACHE_VARIABLE, "").strip()
    if root:
        base = Path(root).expanduser()
    else:
        xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
        base = (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "offbench"
    return base / "lidar"


def cache_key(parts: dict[str, Any]) -> str:
    """A short stable hash of JSON-serialisable parameters (sorted keys; same in any process)."""
    text = json.dumps(parts, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:20]
