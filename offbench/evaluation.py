"""The fixed evaluation protocol and the one function that evaluates a policy on it.

The protocol (the paper's by default) is ``num_traces`` test traces x ``budget_fracs`` x ``trials``:
the same episodes for every policy, so every comparison is paired episode by episode. A policy is
evaluated through a TorchRL :class:`~torchrl.collectors.Collector` under deterministic exploration;
the env's ``"info"`` accounting is summed per episode into one row each.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import pandas as pd
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from .envs.offload import DEFAULT_BUDGET_FRACS, budget_from_fraction

__all__ = ["EvalProtocol", "evaluate_policy", "derive_seed", "EPISODE_COLUMNS"]

#: Columns of the per-episode table :func:`evaluate_policy` returns (the pipeline adds run_id,
#: env_id, env_config, algo and seed in front).
EPISODE_COLUMNS = (
    "episode",
    "trial",
    "trace_id",
    "budget_frac",
    "budget",
    "return",
    "loss_term",
    "cost_term",
    "n_reuse_robot",
    "n_reuse_cloud",
    "robot_queries",
    "cloud_queries",
    "accuracy",
    "decisions",
    "bytes_sent",
)


def derive_seed(*parts: int | str) -> int:
    """A 63-bit seed derived from the given parts, the same in every process."""
    digest = hashlib.blake2b(repr(parts).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


@dataclass(frozen=True)
class EvalProtocol:
    """Which episodes an evaluation plays.

    Attributes:
        num_traces: the first ``num_traces`` traces of the split (100 in the paper).
        budget_fracs: budget fractions N_budget / T, each in (0, 1].
        trials: repetitions of every (trace, budget) pair (stochastic policies differ per trial).
    """

    num_traces: int = 100
    budget_fracs: tuple[float, ...] = DEFAULT_BUDGET_FRACS
    trials: int = 4

    def __post_init__(self) -> None:
        if self.num_traces < 1:
            raise ValueError(f"num_traces must be >= 1, got {self.num_traces}")
        if self.trials < 1:
            raise ValueError(f"trials must be >= 1, got {self.trials}")
        if not self.budget_fracs:
            raise ValueError("budget_fracs must not be empty")
        for frac in self.budget_fracs:
            if not 0.0 < float(frac) <= 1.0:
                raise ValueError(f"budget fraction {frac} is outside (0, 1]")
        object.__setattr__(self, "budget_fracs", tuple(float(f) for f in self.budget_fracs))

    @classmethod
    def from_config(cls, config: dict[str, Any] | None = None, **overrides: Any) -> EvalProtocol:
        """A protocol from a config dict's matching keys, then ``overrides``."""
        names = {f.name for f in fields(cls)}
        values = {k: v for k, v in (config or {}).items() if k in names and v is not None}
        values.update(overrides)
        if "budget_fracs" in values:
            values["budget_fracs"] = tuple(values["budget_fracs"])
        return cls(**values)

    @property
    def episodes_per_trial(self) -> int:
        """Episodes in one trial: traces x budget fractions."""
        return self.num_traces * len(self.budget_fracs)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form for run.json."""
        return {**asdict(self), "budget_fracs": list(self.budget_fracs)}

    def trial_schedule(self, horizon: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(rows, budget_fracs, budgets)`` of one trial's episodes, trace-major."""
        rows = torch.arange(self.num_traces).repeat_interleave(len(self.budget_fracs))
        fracs = torch.tensor(self.budget_fracs, dtype=torch.float64).repeat(self.num_traces)
        budgets = budget_from_fraction(fracs, horizon)
        return rows, fracs, budgets


def _max_decisions(env: Any) -> int:
    return env.horizon * (3 if env.protocol == "staged" else 1)


def evaluate_policy(env: Any, policy: Any, protocol: EvalProtocol, *, seed: int = 0) -> pd.DataFrame:
    """Play the protocol's episodes with a policy and return one row per episode.

    Args:
        env: an offloading env on the split to evaluate (its first ``num_traces`` traces are used).
        policy: a tensordict module writing ``"action"``. If it has ``reseed(seed)``, it is
            reseeded per trial with a seed derived from ``(seed, trial)``.
        protocol: the episodes to play.
        seed: the cell's seed.

    Returns:
        A frame with :data:`EPISODE_COLUMNS`, one row per (trial, trace, budget fraction).

    Raises:
        ValueError: if the env has fewer traces than the protocol needs.
        RuntimeError: if a scheduled episode did not finish (a bug in an env or the pipeline).
    """
    if env.bank.num_traces < protocol.num_traces:
        raise ValueError(
            f"the protocol needs {protocol.num_traces} traces but {env.env_id} has "
            f"{env.bank.num_traces} on this split"
        )
    rows, fracs, budgets = protocol.trial_schedule(env.horizon)
    per_trial = protocol.episodes_per_trial
    per_slot = -(-per_trial // env.num_envs)
    frames = env.num_envs * per_slot * _max_decisions(env)
    parts = []
    for trial in range(protocol.trials):
        if hasattr(policy, "reseed"):
            policy.reseed(derive_seed(seed, "trial", trial))
        env.set_schedule(rows, budgets)
        collector = Collector(
            env,
            policy,
            frames_per_batch=frames,
            total_frames=frames,
            exploration_type=ExplorationType.DETERMINISTIC,
            auto_register_policy_transforms=False,
            trust_policy=True,
            # Everything is on the CPU; saying so spares the collector a device cast per step.
            policy_device="cpu",
            env_device="cpu",
            storing_device="cpu",
        )
        try:
            batch = next(iter(collector))
        finally:
            collector.shutdown()
        parts.append(_episode_table(batch, per_trial, env.reward_model.alpha))
        parts[-1]["trial"] = trial
    env.clear_schedule()
    table = pd.concat(parts, ignore_index=True)
    table["trace_id"] = env.bank.trace_ids[rows].numpy()[table["episode"].to_numpy()]
    table["budget_frac"] = fracs.numpy()[table["episode"].to_numpy()]
    table["budget"] = budgets.numpy()[table["episode"].to_numpy()]
    table["episode"] = table["trial"] * per_trial + table["episode"]
    return table[list(EPISODE_COLUMNS)]


def _episode_table(batch: Any, num_episodes: int, alpha: float) -> pd.DataFrame:
    """Sum a collected batch's accounting per scheduled episode."""
    nxt = batch.get("next")
    info = nxt.get("info")
    episode = info.get("episode").reshape(-1)
    keep = episode >= 0
    ep = episode[keep]

    def total(value: torch.Tensor) -> np.ndarray:
        weights = value.reshape(-1)[keep].to(torch.float64)
        return torch.bincount(ep, weights=weights, minlength=num_episodes).numpy()

    finished = total(nxt.get("done"))
    if not np.all(finished == 1):
        missing = int((finished != 1).sum())
        raise RuntimeError(f"{missing} scheduled episode(s) did not finish exactly once")
    action = info.get("action")
    scored = info.get("scored")
    return pd.DataFrame(
        {
            "episode": np.arange(num_episodes),
            "return": total(nxt.get("reward")),
            "loss_term": -alpha * total(info.get("loss")),
            "cost_term": -total(info.get("cost")),
            "n_reuse_robot": total((action == 0) & scored).astype(np.int64),
            "n_reuse_cloud": total((action == 1) & scored).astype(np.int64),
            "robot_queries": total(info.get("robot_query")).astype(np.int64),
            "cloud_queries": total(info.get("cloud_query")).astype(np.int64),
            "accuracy": total(info.get("correct")) / np.maximum(total(scored), 1),
            "decisions": total(torch.ones_like(episode)).astype(np.int64),
            "bytes_sent": total(info.get("bytes_sent")),
        }
    )
