"""offbench's envs as Gymnasium envs, for users of other RL libraries.

Importing this package registers every env of offbench's registry with Gymnasium as
``offbench/<id>``; a module-prefixed id does the import for you::

    import gymnasium
    env = gymnasium.make("offbench.gym:offbench/Faces-v0")            # one env
    envs = gymnasium.make_vec("offbench.gym:offbench/Faces-v0", num_envs=4096)  # one batched env

Observation: a ``Box`` laid out as ``env.unwrapped.observation_names`` (docs/dynamics.md); the
action mask: ``info["action_mask"]`` (int8, for ``action_space.sample(mask=...)``); actions:
``Discrete(4)``. See docs/gymnasium.md.
"""

from __future__ import annotations

from offbench.gym.core import DEFAULT_SPLIT, IncompatibleEnvError
from offbench.gym.env import OffloadGymEnv
from offbench.gym.registration import NAMESPACE, gym_id, register_envs
from offbench.gym.vector import OffloadVectorEnv

__all__ = [
    "OffloadGymEnv",
    "OffloadVectorEnv",
    "IncompatibleEnvError",
    "DEFAULT_SPLIT",
    "NAMESPACE",
    "gym_id",
    "register_envs",
]

register_envs()
