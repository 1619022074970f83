"""offbench: a benchmarking suite for robot offloading policies, built on TorchRL.

The Python entry points most users need::

    import offbench
    env = offbench.make_env("Faces-v0", num_envs=8, seed=0, split="test")
    offbench.list_envs(), offbench.list_algorithms()
"""

from __future__ import annotations

from .building import make_env
from .registry import (
    SPLITS,
    AlgoEntry,
    BuildContext,
    EnvEntry,
    UnknownIdError,
    algo_registry,
    env_registry,
    register_algorithm,
    register_env,
)

__version__ = "0.1.0"

__all__ = [
    "make_env",
    "list_envs",
    "list_algorithms",
    "EnvEntry",
    "AlgoEntry",
    "BuildContext",
    "UnknownIdError",
    "register_env",
    "register_algorithm",
    "SPLITS",
    "__version__",
]

def list_envs() -> list[str]:
    """Ids of every registered env."""
    return env_registry.ids()


def list_algorithms() -> list[str]:
    """Ids of every registered algorithm (learned policies, heuristics and the oracle)."""
    return algo_registry.ids()
