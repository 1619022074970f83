"""From the TorchRL env's specs to Gymnasium spaces, and from its tensordicts to NumPy.

Everything is read off the env's specs (never a fixed list of ids or a fixed observation size), so
a new scenario gets its Gymnasium env for free. What is returned to a user is always a fresh copy:
TorchRL's partial resets write into the tensors of the tensordict they are given, and a user keeps
what a step returned.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDictBase
from torchrl.data import Bounded
from torchrl.envs import EnvBase

__all__ = [
    "HIDDEN_INFO",
    "observation_space",
    "action_space",
    "info_keys",
    "to_numpy",
    "action_mask",
    "single_info",
    "batch_info",
]

#: Entries of the env's ``"info"`` that the Gymnasium envs leave out: ``episode`` indexes
#: offbench's fixed evaluation schedule, which Gymnasium users never play (it would always be
#: -1), and the key would clash with Gymnasium's ``RecordEpisodeStatistics`` wrapper.
HIDDEN_INFO = ("episode",)

InfoKey = tuple[str, ...]


def observation_space(core: EnvBase) -> spaces.Box:
    """The ``Box`` of one env's ``"observation"`` (bounds from a ``Bounded`` spec, else infinite)."""
    spec = core.observation_spec["observation"]
    batch = len(core.batch_size)
    shape = tuple(spec.shape[batch:])
    if isinstance(spec, Bounded):
        low = spec.space.low.reshape(-1, *shape)[0].numpy().astype(np.float32)
        high = spec.space.high.reshape(-1, *shape)[0].numpy().astype(np.float32)
    else:
        low = np.full(shape, -np.inf, dtype=np.float32)
        high = np.full(shape, np.inf, dtype=np.float32)
    return spaces.Box(low=low, high=high, shape=shape, dtype=np.float32)


def action_space(core: EnvBase) -> spaces.Discrete:
    """``Discrete(n)`` of one env's categorical action (``Discrete(4)`` for the offloading MDP)."""
    return spaces.Discrete(int(core.action_spec.space.n))


def info_keys(core: EnvBase) -> tuple[InfoKey, ...]:
    """The leaves of the env's per-step accounting (``"info"``), minus :data:`HIDDEN_INFO`."""
    if "info" not in core.observation_spec.keys():
        return ()
    keys = core.observation_spec["info"].keys(include_nested=True, leaves_only=True)
    out = [(k,) if isinstance(k, str) else tuple(k) for k in keys]
    return tuple(k for k in out if k[0] not in HIDDEN_INFO)


def to_numpy(tensor: torch.Tensor) -> np.ndarray:
    """A NumPy copy of a CPU tensor (never a view the env could write into later)."""
    return tensor.detach().numpy().copy()


def action_mask(td: TensorDictBase) -> np.ndarray:
    """``info["action_mask"]``: int8, 1 = valid, as ``Discrete.sample(mask=...)`` expects."""
    return td.get("action_mask").numpy().astype(np.int8)


def _nest(out: dict[str, Any], key: InfoKey, value: Any) -> None:
    node = out
    for part in key[:-1]:
        node = node.setdefault(part, {})
    node[key[-1]] = value


def single_info(td: TensorDictBase, keys: tuple[InfoKey, ...]) -> dict[str, Any]:
    """The accounting of one env's decision as Python scalars (nested entries as nested dicts)."""
    info: dict[str, Any] = {}
    source = td.get("info")
    for key in keys:
        _nest(info, key, source.get(key).reshape(()).item())
    return info


def batch_info(td: TensorDictBase, keys: tuple[InfoKey, ...], present: np.ndarray) -> dict[str, Any]:
    """The accounting of a batch of decisions, in Gymnasium's vector ``info`` layout.

    Every entry is an array over the batch with a boolean ``_name`` array beside it saying which
    sub-envs have it; sub-envs without (``present`` False: no decision was taken there in this
    call) hold 0, as Gymnasium's own vector envs fill them.

    Args:
        td: the tensordict of the step, with an ``"info"`` entry.
        keys: the accounting leaves to copy (:func:`info_keys`).
        present: ``[num_envs]`` bool, the sub-envs whose decision the step's info describes.
    """
    info: dict[str, Any] = {}
    source = td.get("info")
    everyone = bool(present.all())
    for key in keys:
        values = to_numpy(source.get(key))
        if not everyone:
            values[~present] = 0
        _nest(info, key, values)
        _nest(info, (*key[:-1], f"_{key[-1]}"), present.copy())
    return info
