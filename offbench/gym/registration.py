"""Registering offbench's envs with Gymnasium as ``offbench/<id>``.

Gymnasium 1.x has no plugin loader (the ``gymnasium.envs`` entry-point group of Gymnasium
0.26-0.29 was removed in 1.0): a package registers its envs when it is imported. Importing
:mod:`offbench.gym` registers every env of offbench's registry, and Gymnasium's module-prefixed
ids import it for you, so a fresh interpreter needs no import of offbench::

    gymnasium.make("offbench.gym:offbench/Faces-v0")
"""

from __future__ import annotations

import gymnasium

from offbench.registry import env_registry

__all__ = ["NAMESPACE", "ENTRY_POINT", "VECTOR_ENTRY_POINT", "gym_id", "register_envs"]

#: Gymnasium namespace of offbench's envs.
NAMESPACE = "offbench"
ENTRY_POINT = "offbench.gym.env:OffloadGymEnv"
VECTOR_ENTRY_POINT = "offbench.gym.vector:OffloadVectorEnv"


def gym_id(env_id: str) -> str:
    """The Gymnasium id of an offbench registry id: ``"Faces-v0"`` -> ``"offbench/Faces-v0"``."""
    return f"{NAMESPACE}/{env_id}"


def register_envs() -> list[str]:
    """Register every env of offbench's registry with Gymnasium (idempotent).

    Broken entries are registered too, so that ``gymnasium.make`` of one fails with the
    registry's one-line reason rather than "doesn't exist". Call it again after
    :func:`offbench.register_env` to expose an env registered in-process.

    Returns:
        The Gymnasium ids newly registered.
    """
    added = []
    for env_id in sorted({*env_registry.ids(), *env_registry.broken()}):
        name = gym_id(env_id)
        if name in gymnasium.registry:
            continue
        gymnasium.register(
            id=name,
            entry_point=ENTRY_POINT,
            vector_entry_point=VECTOR_ENTRY_POINT,
            kwargs={"env_id": env_id},
        )
        added.append(name)
    return added
