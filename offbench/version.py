"""offbench's version, in a module of its own so that anything may read it without importing the
package's entry points (provenance records it in every run.json)."""

from __future__ import annotations

__all__ = ["__version__"]

__version__ = "0.1.0"
