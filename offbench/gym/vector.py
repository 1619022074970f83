"""A batch of offbench envs as one ``gymnasium.vector.VectorEnv``, backed by the batched core.

``gymnasium.make_vec("offbench/Faces-v0", num_envs=N)`` builds :class:`OffloadVectorEnv`: one
TorchRL env with ``batch_size=[N]`` (pure torch, no Python loop over envs), not ``N`` copies.
Every call is one batched ``step`` (plus one batched partial ``reset`` when sub-envs start a new
episode), so the vector env runs at the batched core's speed.

Autoreset follows Gymnasium 1.x's modes (``metadata["autoreset_mode"]``):

* ``NextStep`` (the default, Gymnasium's default, and the only mode besides ``Disabled`` that
  Gymnasium's vector observation wrappers accept): the step that ends an episode returns its last
  observation; the next ``step`` resets that sub-env, ignores its action and returns the first
  observation of the new episode with reward 0 and ``terminated = truncated = False``.
* ``SameStep``: the step that ends an episode already returns the new episode's first
  observation; the last one is in ``info["final_obs"]`` and its accounting in
  ``info["final_info"]``.
* ``Disabled``: stepping a sub-env whose episode ended is an error; reset it with
  ``reset(options={"reset_mask": mask})``.

Seeding: the batch shares the env's one generator, so ``reset(seed=s)`` plays the episodes of
``offbench.make_env(env_id, num_envs=N, seed=s)``; with ``num_envs=1`` they are the episodes of
``gymnasium.make(...).reset(seed=s)``. (Gymnasium's ``SyncVectorEnv`` instead seeds sub-env ``i``
with ``s + i``; one generator for the batch is what keeps the core batched.)
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium.error import ResetNeeded
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from tensordict import TensorDictBase

from offbench.gym.convert import action_mask, action_space, batch_info, info_keys, observation_space, to_numpy
from offbench.gym.core import DEFAULT_SPLIT, CoreSeeding, check_render_mode, make_core

__all__ = ["OffloadVectorEnv", "parse_autoreset_mode"]


def parse_autoreset_mode(value: AutoresetMode | str) -> AutoresetMode:
    """An :class:`~gymnasium.vector.AutoresetMode` from itself, its value (``"SameStep"``) or name.

    Raises:
        ValueError: naming the modes, for anything else.
    """
    if isinstance(value, AutoresetMode):
        return value
    for mode in AutoresetMode:
        if value in (mode.value, mode.name):
            return mode
    choices = ", ".join(repr(m.value) for m in AutoresetMode)
    raise ValueError(f"autoreset_mode must be one of {choices} (or a gymnasium.vector.AutoresetMode), got {value!r}")


class OffloadVectorEnv(VectorEnv):
    """``num_envs`` offbench envs stepped as one batch.

    Args:
        env_id: the offbench registry id (``gymnasium.make_vec("offbench/<id>")`` passes it).
        num_envs: batch size.
        autoreset_mode: ``NextStep`` (default), ``SameStep`` or ``Disabled`` (see the module doc).
        split: ``"train"`` (default), ``"val"`` or ``"test"`` traces.
        render_mode: must be None.
        **options: the scenario's options, e.g. ``reward="paper-text"``.

    Attributes:
        core: the batched TorchRL env underneath (``batch_size=[num_envs]``).
        observation_names: the name of each observation entry.

    ``info`` follows Gymnasium's vector layout: each accounting entry (``loss``, ``cost``,
    executed ``action``, ...) is an array over the batch with a boolean ``_<name>`` array saying
    which sub-envs took a decision in this call (False on a ``NextStep`` reset step, and for the
    sub-envs a ``SameStep`` step restarted, whose accounting is in ``final_info``).
    ``info["action_mask"]`` (int8, ``[num_envs, n_actions]``) is always there for every sub-env.
    """

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        env_id: str,
        num_envs: int = 1,
        *,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        split: str = DEFAULT_SPLIT,
        render_mode: str | None = None,
        **options: Any,
    ) -> None:
        check_render_mode(render_mode)
        mode = parse_autoreset_mode(autoreset_mode)
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.autoreset_mode = mode
        self.env_id = env_id
        self.split = split
        self.core = make_core(env_id, num_envs=num_envs, split=split, options=options)
        self.num_envs = num_envs
        self.single_observation_space = observation_space(self.core)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.single_action_space = action_space(self.core)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.observation_names: tuple[str, ...] = tuple(getattr(self.core, "observation_names", ()))
        self._n_actions = int(self.single_action_space.n)
        self._info_keys = info_keys(self.core)
        self._reset_shape = self.core.full_done_spec["done"].shape
        self._root: TensorDictBase | None = None
        self._seeding = CoreSeeding(self.core)
        # Sub-envs whose episode ended in the last step and that were not reset yet.
        self._ended = np.zeros(num_envs, dtype=bool)
        self._mask = np.zeros((num_envs, self._n_actions), dtype=np.int8)
        self._everyone = np.ones(num_envs, dtype=bool)

    # ------------------------------------------------------------------ reset
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every sub-env, or those of ``options["reset_mask"]``.

        Args:
            seed: one integer: seeds the batch's generator; later resets without a seed continue
                its stream. The first reset without a seed draws one from entropy
                (``np_random_seed`` says which).
            options: ``{"reset_mask": bool array [num_envs]}`` resets only those sub-envs (the
                others keep their episode and observation).

        Returns:
            ``(observations, info)`` with ``info["action_mask"]`` for every sub-env.

        Raises:
            ValueError: for a list of seeds, a bad seed or a bad option.
            gymnasium.error.ResetNeeded: for a partial reset before the first full reset.
        """
        if isinstance(seed, (list, tuple, np.ndarray)):
            raise ValueError(
                f"{self.env_id}: the batch shares one generator, so reset takes one integer seed, "
                f"not a list of {len(seed)}"
            )
        reset_mask = self._reset_mask(options)
        if reset_mask is not None and self._root is None:
            raise ResetNeeded(f"{self.env_id}: the first reset must reset every sub-env (no reset_mask)")
        seed = self._seeding.before(seed, self._np_random)
        super().reset(seed=seed)
        self._seeding.after(seed, self.np_random)
        if reset_mask is None:
            self._root = self.core.reset()
            self._ended[:] = False
        else:
            assert self._root is not None
            self._root = self._partial_reset(self._root, reset_mask)
            self._ended &= ~reset_mask
        self._mask = action_mask(self._root)
        info = {"action_mask": self._mask.copy(), "_action_mask": self._everyone.copy()}
        return to_numpy(self._root.get("observation")), info

    def _reset_mask(self, options: dict[str, Any] | None) -> np.ndarray | None:
        if not options:
            return None
        unknown = sorted(set(options) - {"reset_mask"})
        if unknown:
            raise ValueError(f"{self.env_id}: unknown reset option(s) {unknown}; the only one is 'reset_mask'")
        mask = options["reset_mask"]
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
            raise ValueError(
                f"{self.env_id}: options['reset_mask'] must be a bool NumPy array of shape ({self.num_envs},)"
            )
        if not mask.any():
            raise ValueError(f"{self.env_id}: options['reset_mask'] selects no sub-env")
        return mask.copy()

    def _partial_reset(self, td: TensorDictBase, mask: np.ndarray) -> TensorDictBase:
        # TorchRL's partial reset: the sub-envs under "_reset" restart, the others keep the data
        # of the tensordict given (which it updates in place).
        td.set("_reset", torch.from_numpy(mask).reshape(self._reset_shape))
        return self.core.reset(td)

    # ------------------------------------------------------------------- step
    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Take one decision in every sub-env (autoresetting as ``autoreset_mode`` says).

        Args:
            actions: ``[num_envs]`` integers in ``0..n_actions-1``.

        Returns:
            ``(observations, rewards, terminations, truncations, info)``; rewards are float64.

        Raises:
            ValueError: for actions of the wrong shape, type or range.
            gymnasium.error.ResetNeeded: before the first reset, or (``Disabled``) when a sub-env
                whose episode ended is stepped.
        """
        if self._root is None:
            raise ResetNeeded(f"{self.env_id}: call reset() before step()")
        action = self._check_actions(actions)
        mode = self.autoreset_mode
        waiting = self._ended.copy()
        if mode is AutoresetMode.DISABLED and waiting.any():
            raise ResetNeeded(
                f"{self.env_id}: {int(waiting.sum())} sub-env(s) ended their episode and autoreset is "
                "disabled; reset them with reset(options={'reset_mask': mask}) first"
            )
        self._root.set("action", action)
        nxt = self.core.step(self._root).get("next")
        # Read everything the step produced before a partial reset writes into ``nxt``.
        rewards = nxt.get("reward").reshape(self.num_envs).numpy().astype(np.float64)
        terminated = to_numpy(nxt.get("terminated").reshape(self.num_envs))
        truncated = to_numpy(nxt.get("truncated").reshape(self.num_envs))
        restart = waiting if mode is AutoresetMode.NEXT_STEP else np.zeros_like(waiting)
        if restart.any():
            # The step of a sub-env that was waiting for its reset is no decision: drop it.
            rewards[restart] = 0.0
            terminated[restart] = False
            truncated[restart] = False
        ended = terminated | truncated
        same_step_restart = ended if mode is AutoresetMode.SAME_STEP else np.zeros_like(ended)
        info = batch_info(nxt, self._info_keys, ~(restart | same_step_restart))
        if same_step_restart.any():
            info["final_obs"], info["_final_obs"] = self._final_obs(nxt, ended), ended.copy()
            final_info = batch_info(nxt, self._info_keys, ended)
            final_mask = action_mask(nxt)
            final_mask[~ended] = 0
            final_info["action_mask"], final_info["_action_mask"] = final_mask, ended.copy()
            info["final_info"], info["_final_info"] = final_info, ended.copy()
        if restart.any() or same_step_restart.any():
            nxt = self._partial_reset(nxt, restart | same_step_restart)
        self._root = nxt
        self._ended = ended & (mode is not AutoresetMode.SAME_STEP)
        self._mask = action_mask(nxt)
        info["action_mask"], info["_action_mask"] = self._mask.copy(), self._everyone.copy()
        return to_numpy(nxt.get("observation")), rewards, terminated, truncated, info

    def _check_actions(self, actions: Any) -> torch.Tensor:
        array = np.asarray(actions)
        if array.shape != (self.num_envs,) or not np.issubdtype(array.dtype, np.integer):
            raise ValueError(
                f"{self.env_id}: actions must be {self.num_envs} integers, got dtype {array.dtype} "
                f"and shape {array.shape}"
            )
        if int(array.min()) < 0 or int(array.max()) >= self._n_actions:
            raise ValueError(
                f"{self.env_id}: actions must lie in 0..{self._n_actions - 1}, "
                f"got values from {int(array.min())} to {int(array.max())}"
            )
        return torch.tensor(array, dtype=torch.int64)

    def _final_obs(self, td: TensorDictBase, ended: np.ndarray) -> np.ndarray:
        # Gymnasium's layout: an object array holding the last observation of each ended sub-env.
        observations = to_numpy(td.get("observation"))
        final = np.full(self.num_envs, None, dtype=object)
        for i in np.flatnonzero(ended):
            final[i] = observations[i]
        return final

    def action_masks(self) -> np.ndarray:
        """The valid actions now, ``[num_envs, n_actions]`` booleans."""
        return self._mask.astype(bool)
