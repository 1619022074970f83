"""The batched TorchRL env behind every offbench Gymnasium env: built from the registry, checked once.

Both :class:`~offbench.gym.env.OffloadGymEnv` (one env) and
:class:`~offbench.gym.vector.OffloadVectorEnv` (a batch) hold one env of the registry, built with
:func:`offbench.make_env`, and talk to it through TorchRL's public ``reset`` / ``step``. This module
builds that env from the options a Gymnasium user gives, and checks that its specs are ones the
adapter can expose.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torchrl.envs import EnvBase

from offbench import make_env
from offbench.options import OptionError, validate_options
from offbench.registry import env_registry

__all__ = [
    "DEFAULT_SPLIT",
    "RESERVED_OPTIONS",
    "IncompatibleEnvError",
    "make_core",
    "check_seed",
    "check_render_mode",
    "CoreSeeding",
]

#: The split a Gymnasium env replays unless told otherwise. Gymnasium envs are mostly used to
#: train agents of other libraries, and training must never see the test traces; evaluate with
#: ``split="test"``.
DEFAULT_SPLIT = "train"

#: Keyword arguments of :func:`offbench.make_env` that ``gymnasium.make`` does not pass on, and why.
RESERVED_OPTIONS: dict[str, str] = {
    "seed": "seed a Gymnasium env with reset(seed=...)",
    "num_envs": "use gymnasium.make_vec(..., num_envs=N) for a batch of envs",
    "privileged": "a Gymnasium env never exposes the privileged key (only the hindsight oracle reads it)",
}

#: Largest seed + 1 that the env's ``torch.Generator`` accepts.
_SEED_LIMIT = 2**64


class IncompatibleEnvError(ValueError):
    """A registered env whose specs the Gymnasium adapter cannot expose (the message names why)."""


def make_core(env_id: str, *, num_envs: int, split: str, options: Mapping[str, Any]) -> EnvBase:
    """Build a registered env for the Gymnasium adapter.

    Args:
        env_id: an offbench registry id, e.g. ``"Faces-v0"``.
        num_envs: batch size of the TorchRL env.
        split: ``"train"``, ``"val"`` or ``"test"`` traces.
        options: scenario options (``reward="paper-text"``, ...), checked against the entry's
            declared options when it declares them, else against its ``make`` signature.

    Returns:
        The TorchRL env, ``batch_size == [num_envs]``; its generator is reseeded at the first reset.

    Raises:
        OptionError: for an option Gymnasium users cannot set here, or one the entry refuses.
        ValueError: for a bad split or an option the scenario does not take.
        IncompatibleEnvError: for an env without the keys or spaces the adapter needs.
    """
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
    for name, reason in RESERVED_OPTIONS.items():
        if name in options:
            raise OptionError(f"{env_id}: {name!r} cannot be set here: {reason}")
    entry = env_registry.get(env_id)
    if entry.options is not None:
        options = validate_options(entry.options, options, env_id)
    core = make_env(env_id, num_envs=num_envs, seed=0, split=split, **options)
    _check_core(core, env_id, num_envs)
    return core


def _check_core(core: Any, env_id: str, num_envs: int) -> None:
    if not isinstance(core, EnvBase):
        raise IncompatibleEnvError(f"{env_id}: make returned a {type(core).__name__}, not a TorchRL EnvBase")
    if tuple(core.batch_size) != (num_envs,):
        raise IncompatibleEnvError(
            f"{env_id}: expected batch_size [{num_envs}], got {list(core.batch_size)}"
        )
    keys = set(core.observation_spec.keys())
    missing = [k for k in ("observation", "action_mask") if k not in keys]
    if missing:
        raise IncompatibleEnvError(f"{env_id}: its observation spec has no {' or '.join(missing)} entry")
    n_actions = getattr(getattr(core.action_spec, "space", None), "n", None)
    if n_actions is None:
        raise IncompatibleEnvError(
            f"{env_id}: the action spec must be categorical, got {type(core.action_spec).__name__}"
        )
    mask_shape = tuple(core.observation_spec["action_mask"].shape)
    if mask_shape != (num_envs, n_actions):
        raise IncompatibleEnvError(
            f"{env_id}: action_mask must have shape [{num_envs}, {n_actions}], got {list(mask_shape)}"
        )
    if core.observation_spec["observation"].dtype != torch.float32:
        raise IncompatibleEnvError(
            f"{env_id}: the observation must be float32, got {core.observation_spec['observation'].dtype}"
        )


def check_seed(seed: Any) -> int:
    """A Gymnasium reset seed as an int the env's ``torch.Generator`` takes.

    Raises:
        ValueError: for anything but an integer in ``[0, 2**64)``.
    """
    if isinstance(seed, bool) or not hasattr(seed, "__index__"):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    value = int(seed)
    if not 0 <= value < _SEED_LIMIT:
        raise ValueError(f"seed must lie in [0, 2**64), got {value}")
    return value


def check_render_mode(render_mode: str | None) -> None:
    """offbench envs have nothing to draw: only ``render_mode=None`` is accepted.

    Raises:
        ValueError: for any other render mode.
    """
    if render_mode is not None:
        raise ValueError(f"offbench envs do not render; render_mode must be None, got {render_mode!r}")


class CoreSeeding:
    """Gymnasium's ``reset(seed=...)`` rule, applied to the TorchRL env's own generator.

    * ``reset(seed=s)`` seeds the env's generator with ``s`` (and ``np_random`` with ``s``), so
      it plays the episodes of ``offbench.make_env(env_id, seed=s)``;
    * ``reset()`` continues the generator's stream;
    * the first reset without a seed picks one from the OS's entropy and behaves as
      ``reset(seed=that)``: ``np_random_seed`` tells which, so the run can be replayed.

    Usage inside ``reset``: ``seed = seeding.before(seed, self._np_random)``, then
    ``super().reset(seed=seed)``, then ``seeding.after(seed, self.np_random)``.
    """

    def __init__(self, core: EnvBase) -> None:
        self.core = core
        self.started = False

    def before(self, seed: Any, np_random: np.random.Generator | None) -> int | None:
        """The seed to reset with (checked; drawn from entropy for an unseeded first reset).

        Raises:
            ValueError: for a seed outside ``[0, 2**64)``.
        """
        if seed is not None:
            return check_seed(seed)
        if not self.started and np_random is None:
            return int(np.random.SeedSequence().entropy % 2**63)
        return None

    def after(self, seed: int | None, np_random: np.random.Generator) -> None:
        """Seed the env's generator for this reset (or leave its stream running)."""
        if seed is not None:
            self.core.set_seed(seed, static_seed=True)
        elif not self.started:
            # np_random was set by the user before the first reset: derive the stream from it.
            self.core.set_seed(int(np_random.integers(2**63)), static_seed=True)
        self.started = True
