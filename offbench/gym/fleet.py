"""A fleet env as a PettingZoo ``ParallelEnv``, for users of other multi-agent libraries.

::

    from offbench.gym.fleet import FleetParallelEnv
    env = FleetParallelEnv(fleet)        # fleet: an offbench.envs.fleet.FleetEnv with num_envs=1
    observations, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample(mask=infos[a]["action_mask"]) for a in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)

A thin layer over the TorchRL env: the same dynamics, rewards and generator. Agents are
``robot_0 .. robot_{N-1}``; each one's observation is a ``Box`` laid out as the fleet's
``observation_names`` (docs/dynamics.md, "A fleet on one uplink"), its action ``Discrete(4)``, its
action mask ``infos[agent]["action_mask"]`` (int8) as in offbench's Gymnasium envs, and
``state()`` is the fleet's root ``"state"``. The robots start and end together: after the
episode's last step every agent is terminated and ``agents`` is empty. Needs ``pettingzoo``
(``pip install 'offbench[fleet]'``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces

try:
    from pettingzoo import ParallelEnv
except ImportError as error:  # pragma: no cover - the message is the point
    raise ImportError("offbench.gym.fleet needs pettingzoo: pip install 'offbench[fleet]'") from error

from offbench.envs.fleet.env import FLEET_GROUP, FleetEnv
from offbench.gym.convert import to_numpy

__all__ = ["FleetParallelEnv"]


class FleetParallelEnv(ParallelEnv):
    """A :class:`~offbench.envs.fleet.env.FleetEnv` of one fleet as a PettingZoo parallel env.

    Args:
        fleet: the fleet env, built with ``num_envs=1``.

    Raises:
        ValueError: if ``fleet`` is not a FleetEnv of one fleet.
    """

    metadata: dict[str, Any] = {"name": "offbench_fleet_v0", "render_modes": []}
    render_mode = None

    def __init__(self, fleet: FleetEnv) -> None:
        if not isinstance(fleet, FleetEnv) or fleet.num_envs != 1:
            raise ValueError("FleetParallelEnv needs a FleetEnv with num_envs=1 (one fleet)")
        self.fleet = fleet
        self.possible_agents = [f"robot_{i}" for i in range(fleet.robots)]
        self.agents: list[str] = []
        spec = fleet.observation_spec[FLEET_GROUP, "observation"]
        width = len(fleet.observation_names)
        low = spec.space.low.reshape(-1, width)[0].numpy() if hasattr(spec.space, "low") else np.full(width, -np.inf)
        high = spec.space.high.reshape(-1, width)[0].numpy() if hasattr(spec.space, "high") else np.full(width, np.inf)
        self._observation_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self._action_space = spaces.Discrete(4)
        self.state_space = spaces.Box(
            np.tile(self._observation_space.low, fleet.robots), np.tile(self._observation_space.high, fleet.robots),
            dtype=np.float32,
        )
        self._td = None

    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_space

    def _split(self, td) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        obs = to_numpy(td.get((FLEET_GROUP, "observation"))[0])
        mask = td.get((FLEET_GROUP, "action_mask"))[0].numpy().astype(np.int8)
        observations = {a: obs[i] for i, a in enumerate(self.possible_agents)}
        infos = {a: {"action_mask": mask[i].copy()} for i, a in enumerate(self.possible_agents)}
        return observations, infos

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.fleet.set_seed(int(seed))
        self._td = self.fleet.reset()
        self.agents = list(self.possible_agents)
        return self._split(self._td)

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("the episode is over: call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"step needs an action for every agent; missing {missing}")
        unknown = sorted(set(actions) - set(self.agents))
        if unknown:
            raise ValueError(f"unknown agent(s) {unknown}; the agents are {self.agents}")
        chosen = torch.tensor([[int(actions[a]) for a in self.possible_agents]], dtype=torch.int64)
        if bool(((chosen < 0) | (chosen > 3)).any()):
            raise ValueError(f"actions must be 0-3, got {actions}")
        out = self.fleet.step(self._td.set((FLEET_GROUP, "action"), chosen))["next"]
        self._td = out
        observations, infos = self._split(out)
        reward = out.get((FLEET_GROUP, "reward"))[0, :, 0].tolist()
        info = out.get((FLEET_GROUP, "info"))
        for i, agent in enumerate(self.possible_agents):
            for key in ("loss", "cost", "cloud_query", "cloud_answer", "lost", "cloud_answer_delay", "masked", "action"):
                infos[agent][key] = info.get(key)[0, i].item()
        done = bool(out.get("done").all())
        rewards = {a: float(reward[i]) for i, a in enumerate(self.possible_agents)}
        terminations = {a: done for a in self.possible_agents}
        truncations = {a: False for a in self.possible_agents}
        if done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        if self._td is None:
            raise RuntimeError("call reset() first")
        return to_numpy(self._td.get("state")[0])

    def close(self) -> None:
        pass
