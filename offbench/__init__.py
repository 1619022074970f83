"""offbench: a benchmarking suite for robot offloading policies, built on TorchRL.

The Python entry points most users need::

    import offbench
    env = offbench.make_env("Faces-v0", num_envs=8, seed=0, split="test")
    offbench.list_envs(), offbench.list_algorithms()
"""

from __future__ import annotations

import inspect
from typing import Any

from .registry import (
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
    "__version__",
]

SPLITS = ("train", "val", "test")


def make_env(env_id: str, *, num_envs: int = 1, seed: int = 0, split: str = "test", **overrides: Any):
    """Build a registered env.

    Args:
        env_id: a registered id such as ``"Faces-v0"`` (see :func:`list_envs`).
        num_envs: batch size of the env.
        seed: seed of the env's own generator (resets).
        split: which traces to replay: ``"train"``, ``"val"`` (for tuning) or ``"test"``.
        **overrides: scenario parameters (``reward="paper-text"``, ``traces="my.parquet"``, ...).

    Returns:
        A TorchRL ``EnvBase`` with ``batch_size=[num_envs]``.

    Raises:
        UnknownIdError: for an id that is not registered (the message lists close matches).
        ValueError: for a bad split or an override the scenario does not take.
    """
    entry = env_registry.get(env_id)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    params = inspect.signature(entry.make).parameters
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        unknown = sorted(set(overrides) - set(params))
        if unknown:
            known = sorted(k for k in params if k not in ("num_envs", "seed", "split"))
            raise ValueError(
                f"{env_id} does not take the option(s) {', '.join(unknown)}; "
                f"it takes: {', '.join(known)}"
            )
    return entry.make(num_envs=num_envs, seed=seed, split=split, **overrides)


def list_envs() -> list[str]:
    """Ids of every registered env."""
    return env_registry.ids()


def list_algorithms() -> list[str]:
    """Ids of every registered algorithm (learned policies, heuristics and the oracle)."""
    return algo_registry.ids()
