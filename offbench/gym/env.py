"""One offbench env as a ``gymnasium.Env``: ``gymnasium.make("offbench/Faces-v0")``.

The env is a thin layer over the registry's TorchRL env built with ``num_envs=1``: the same
dynamics, rewards and generator, so ``reset(seed=s)`` plays the episodes that
``offbench.make_env(env_id, seed=s)`` plays. The observation is a ``Box`` laid out as
``observation_names`` (docs/dynamics.md); the action mask is ``info["action_mask"]``.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium.error import ResetNeeded
from tensordict import TensorDictBase

from offbench.gym.convert import action_mask, action_space, info_keys, observation_space, single_info, to_numpy
from offbench.gym.core import DEFAULT_SPLIT, CoreSeeding, check_render_mode, make_core

__all__ = ["OffloadGymEnv"]


class OffloadGymEnv(gymnasium.Env[np.ndarray, np.int64]):
    """A registered offbench env as a single Gymnasium env.

    Args:
        env_id: the offbench registry id (``"Faces-v0"``); ``gymnasium.make("offbench/<id>")``
            passes it.
        split: which traces to replay: ``"train"`` (the default: Gymnasium envs are for
            training), ``"val"`` for tuning, ``"test"`` for the evaluation traces.
        render_mode: must be None (nothing to draw).
        **options: the scenario's options, e.g. ``reward="paper-text"`` (``offbench list``).

    Attributes:
        core: the TorchRL env underneath (``num_envs=1``).
        observation_names: the name of each observation entry.

    Step results: ``reward`` is the env's reward, ``terminated`` is True after the episode's
    ``T``-th scored decision, ``truncated`` is always False, and ``info`` holds the decision's
    accounting (``loss``, ``cost``, executed ``action``, ``correct``, ``scored``,
    ``robot_query``, ``cloud_query``, ``cloud_delay``, ``bytes_sent``, ``t``) and
    ``action_mask`` (int8, the mask of the returned observation). ``reset`` returns only the mask.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        env_id: str,
        *,
        split: str = DEFAULT_SPLIT,
        render_mode: str | None = None,
        **options: Any,
    ) -> None:
        check_render_mode(render_mode)
        self.render_mode = render_mode
        self.env_id = env_id
        self.split = split
        self.core = make_core(env_id, num_envs=1, split=split, options=options)
        self.observation_space = observation_space(self.core)
        self.action_space = action_space(self.core)
        self.observation_names: tuple[str, ...] = tuple(getattr(self.core, "observation_names", ()))
        self._info_keys = info_keys(self.core)
        self._root: TensorDictBase | None = None
        self._seeding = CoreSeeding(self.core)
        self._ended = False
        self._mask = np.zeros(int(self.action_space.n), dtype=np.int8)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode.

        Args:
            seed: seeds the env's own generator; later resets without a seed continue its stream.
                The first reset without a seed draws one from entropy (``np_random_seed`` says
                which, so ``reset(seed=env.np_random_seed)`` replays it).
            options: none are taken (an empty dict is fine).

        Returns:
            The first observation and ``{"action_mask": ...}``.

        Raises:
            ValueError: for a seed outside ``[0, 2**64)`` or an unknown option.
        """
        if options:
            raise ValueError(f"{self.env_id}: reset takes no options, got {sorted(options)}")
        seed = self._seeding.before(seed, self._np_random)
        super().reset(seed=seed)
        self._seeding.after(seed, self.np_random)
        self._root = self.core.reset()
        self._ended = False
        self._mask = action_mask(self._root)[0]
        return to_numpy(self._root.get("observation")[0]), {"action_mask": self._mask.copy()}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Take one decision.

        Args:
            action: ``0`` reuse the robot cache, ``1`` reuse the cloud cache, ``2`` query the robot
                model, ``3`` query the cloud (docs/dynamics.md). Masked actions are executed as
                the dynamics define (a cloud query without budget becomes a robot query).

        Returns:
            ``(observation, reward, terminated, truncated, info)``.

        Raises:
            ValueError: for an action outside the action space.
            gymnasium.error.ResetNeeded: before the first reset or after the episode ended.
        """
        if self._root is None:
            raise ResetNeeded(f"{self.env_id}: call reset() before step()")
        if self._ended:
            raise ResetNeeded(f"{self.env_id}: the episode has ended; call reset() before step()")
        if isinstance(action, bool) or not self.action_space.contains(action):
            raise ValueError(
                f"{self.env_id}: action must be an integer in 0..{int(self.action_space.n) - 1}, got {action!r}"
            )
        self._root.set("action", torch.tensor([int(action)], dtype=torch.int64))
        nxt = self.core.step(self._root).get("next")
        self._root = nxt
        terminated = bool(nxt.get("terminated").any())
        truncated = bool(nxt.get("truncated").any())
        self._ended = terminated or truncated
        self._mask = action_mask(nxt)[0]
        info = single_info(nxt, self._info_keys)
        info["action_mask"] = self._mask.copy()
        reward = float(nxt.get("reward").reshape(()))
        return to_numpy(nxt.get("observation")[0]), reward, terminated, truncated, info

    def action_masks(self) -> np.ndarray:
        """The valid actions now, as booleans (the method sb3-contrib's ``MaskablePPO`` calls)."""
        return self._mask.astype(bool)
