"""offbench's version, in a module of its own so that anything may read it without importing the
package's entry points (provenance records it in every run.json).

It is written once, in pyproject.toml; this reads it from the installed distribution's metadata.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

__all__ = ["__version__"]

try:
    __version__ = version("offbench")
except PackageNotFoundError:  # the source tree on sys.path without an install
    __version__ = "0+unknown"
