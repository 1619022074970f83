"""The fixed evaluation protocol and the one function that evaluates a policy on it.

The protocol (the paper's by default) is ``num_traces`` test traces x ``budget_fracs`` x ``trials``:
the same episodes for every policy, so every comparison is paired episode by episode. A policy is
evaluated through a TorchRL :class:`~torchrl.collectors.Collector` under deterministic exploration;
the env's ``"info"`` accounting is summed per episode into one row each.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import pandas as pd
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from offbench.envs.offload import DEFAULT_BUDGET_FRACS, budget_from_fraction
from offbench.schema import EPISODE_COLUMNS, PROTOCOL_COLUMN

__all__ = [
    "EvalProtocol",
    "evaluate_policy",
    "play_schedule",
    "derive_seed",
    "EPISODE_COLUMNS",  # defined in offbench.schema, importable from here too
    "ActionCheck",
    "InvalidActionError",
    "link_keys",
]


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
        for name in ("num_traces", "trials"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                if isinstance(value, float) and value.is_integer():
                    value = int(value)
                    object.__setattr__(self, name, value)
                else:
                    raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if isinstance(self.budget_fracs, (str, bytes)) or not self.budget_fracs:
            raise ValueError("budget_fracs must be a non-empty list of fractions in (0, 1]")
        fracs = []
        for frac in self.budget_fracs:
            if isinstance(frac, bool) or not isinstance(frac, (int, float)):
                raise ValueError(f"budget fraction {frac!r} is not a number")
            if not 0.0 < float(frac) <= 1.0:  # NaN fails this too
                raise ValueError(f"budget fraction {frac} is outside (0, 1]")
            if float(frac) in fracs:
                raise ValueError(f"budget fraction {frac} is listed twice")
            fracs.append(float(frac))
        object.__setattr__(self, "budget_fracs", tuple(fracs))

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
    def num_episodes(self) -> int:
        """Episodes the protocol plays in all: traces x budget fractions x trials."""
        return self.episodes_per_trial * self.trials

    @property
    def label(self) -> str:
        """A short canonical name, e.g. ``100x[0.1,0.2,0.5,0.7,1]x4`` (the episodes' ``protocol``)."""
        fracs = ",".join(f"{f:g}" for f in self.budget_fracs)
        return f"{self.num_traces}x[{fracs}]x{self.trials}"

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


class InvalidActionError(RuntimeError):
    """A policy wrote something that is not a valid action tensor (the message says what)."""


class ActionCheck(TensorDictModuleBase):
    """Runs a policy and checks what it wrote before the env sees it.

    A valid output is an integer tensor of shape ``[num_envs]`` with values 0..3. Anything else
    (action 7, a one-hot ``[N, 4]`` tensor, floats, ``[N, 1]``) stops the evaluation with an
    :class:`InvalidActionError` that names the policy and what it returned. Masked actions are
    valid tensors: they are executed as docs/dynamics.md says and counted per episode
    (``masked_actions``), so the summary can flag the policy.

    Args:
        policy: the policy module.
        name: the policy's id, for the message.
        batch_shape: the env's batch shape.
    """

    def __init__(self, policy: Any, name: str, batch_shape: torch.Size) -> None:
        super().__init__()
        self.policy = policy
        self.name = name
        self.batch_shape = torch.Size(batch_shape)
        self.in_keys = list(getattr(policy, "in_keys", ["observation", "action_mask"]))
        self.out_keys = list(getattr(policy, "out_keys", ["action"]))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.policy(tensordict)
        if out is None:
            out = tensordict
        action = out.get("action", None)
        if not isinstance(action, torch.Tensor):
            raise InvalidActionError(f"policy {self.name!r} did not write an 'action' tensor (got {type(action).__name__})")
        if action.dtype.is_floating_point or action.dtype.is_complex or action.dtype == torch.bool:
            raise InvalidActionError(
                f"policy {self.name!r} returned actions of dtype {action.dtype}; expected an integer "
                f"tensor of shape {list(self.batch_shape)} with values 0..3"
            )
        if action.shape != self.batch_shape:
            raise InvalidActionError(
                f"policy {self.name!r} returned actions of shape {list(action.shape)}; expected "
                f"{list(self.batch_shape)} (one action index 0..3 per env, not one-hot)"
            )
        bad = (action < 0) | (action > 3)
        if bool(bad.any()):
            values = sorted({int(v) for v in action[bad].reshape(-1)[:20]})
            raise InvalidActionError(f"policy {self.name!r} returned action value(s) {values}; valid actions are 0..3")
        return out


def play_schedule(
    env: Any,
    policy: Any,
    rows: torch.Tensor,
    budgets: torch.Tensor,
    link_keys: torch.Tensor | None = None,
) -> pd.DataFrame:
    """Play given episodes with a policy through a TorchRL Collector; one row per episode.

    Episode ``i`` (bank row ``rows[i]``, ``budgets[i]`` cloud queries, link key
    ``link_keys[i]``) goes to env slot ``i % num_envs``. The collector gathers ``num_envs * T`` frames per batch, and batches are
    summed into the per-episode totals until every scheduled episode has finished, so memory stays
    bounded however long staged episodes get.

    Returns:
        A frame with ``episode`` (the index ``i``) and the per-episode totals of
        :data:`EPISODE_COLUMNS`.

    Raises:
        RuntimeError: if a scheduled episode did not finish in the most decisions it can take.
    """
    num_episodes = int(rows.numel())
    per_slot = -(-num_episodes // env.num_envs)
    decisions = 3 if env.protocol == "staged" else 1
    frames = env.num_envs * env.horizon
    max_batches = per_slot * decisions
    env.set_schedule(rows, budgets, link_keys=link_keys)
    collector = Collector(
        env,
        policy,
        frames_per_batch=frames,
        total_frames=frames * max_batches,
        exploration_type=ExplorationType.DETERMINISTIC,
        auto_register_policy_transforms=False,
        trust_policy=True,
        # Everything is on the CPU; saying so spares the collector a device cast per step.
        policy_device="cpu",
        env_device="cpu",
        storing_device="cpu",
        # Each batch is summed right away, so the collector need not hand out a copy.
        return_same_td=True,
    )
    totals: dict[str, torch.Tensor] = {}
    try:
        for batch in collector:
            for key, value in _episode_sums(batch, num_episodes).items():
                totals[key] = totals[key] + value if key in totals else value
            if int((totals["done"] > 0).sum()) == num_episodes:
                break
    finally:
        collector.shutdown()
        env.clear_schedule()
    if not bool((totals["done"] == 1).all()):
        missing = int((totals["done"] != 1).sum())
        raise RuntimeError(f"{missing} scheduled episode(s) did not finish exactly once")
    alpha = env.reward_model.alpha
    as_int = {k: totals[k].round().to(torch.int64).numpy() for k in _COUNTS}
    return pd.DataFrame(
        {
            "episode": np.arange(num_episodes),
            "return": totals["reward"].numpy(),
            "loss_term": -alpha * totals["loss"].numpy(),
            "cost_term": -totals["cost"].numpy(),
            **as_int,
            "accuracy": (totals["correct"] / totals["scored"].clamp(min=1)).numpy(),
            "bytes_sent": totals["bytes_sent"].numpy(),
            # Mean steps from request to answer over the answers that arrived (NaN: none did).
            "mean_cloud_delay": (totals["cloud_answer_delay"] / totals["cloud_answers"]).numpy(),
        }
    )


_COUNTS = (
    "n_reuse_robot", "n_reuse_cloud", "robot_queries", "cloud_queries", "decisions", "masked_actions",
    "cloud_answers", "lost_requests",
)


def _episode_sums(batch: Any, num_episodes: int) -> dict[str, torch.Tensor]:
    """Sum one collected batch's accounting per scheduled episode (float64 per episode)."""
    nxt = batch.get("next")
    info = nxt.get("info")
    # Frames outside the schedule have episode -1: shift by one and drop bin 0.
    bins = info.get("episode").reshape(-1) + 1

    def total(value: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        # Per-batch sums in float32 (a batch is at most T decisions per slot), then float64;
        # bytes in float64 throughout (float32 would round sums of 400-KB payloads).
        sums = torch.zeros(num_episodes + 1, dtype=dtype).index_add_(0, bins, value.reshape(-1).to(dtype))
        return sums[1:].to(torch.float64)

    action = info.get("action")
    scored = info.get("scored")
    # The action the policy chose (before conversion rules) against the mask it was given.
    chosen = batch.get("action").reshape(action.shape)
    masked = ~batch.get("action_mask").gather(-1, chosen.unsqueeze(-1)).squeeze(-1)
    return {
        "done": total(nxt.get("done")),
        "reward": total(nxt.get("reward")),
        "loss": total(info.get("loss")),
        "cost": total(info.get("cost")),
        "n_reuse_robot": total((action == 0) & scored),
        "n_reuse_cloud": total((action == 1) & scored),
        "robot_queries": total(info.get("robot_query")),
        "cloud_queries": total(info.get("cloud_query")),
        "decisions": total(torch.ones_like(action)),
        "correct": total(info.get("correct")),
        "scored": total(scored),
        "bytes_sent": total(info.get("bytes_sent"), torch.float64),
        "masked_actions": total(masked),
        "cloud_answers": total(info.get("cloud_answer")),
        "cloud_answer_delay": total(info.get("cloud_answer_delay")),
        "lost_requests": total(info.get("lost")),
    }


def link_keys(trace_ids: torch.Tensor, trial: int) -> torch.Tensor:
    """Per-episode link keys of an evaluation trial: a function of the trace and the trial only.

    So every policy, and every budget fraction of a trace, meets the same link realisation on the
    same (trace, trial) episode: comparisons stay paired, and the oracle reads the same plan.
    """
    return torch.tensor([derive_seed("link", int(t), int(trial)) for t in trace_ids.tolist()], dtype=torch.int64)


def evaluate_policy(
    env: Any,
    policy: Any,
    protocol: EvalProtocol,
    *,
    seed: int = 0,
    reseed: Callable[[Any, int], None] | None = None,
) -> pd.DataFrame:
    """Play the protocol's episodes with a policy and return one row per episode.

    Args:
        env: an offloading env on the split to evaluate (its first ``num_traces`` traces are used);
            ``num_envs = protocol.episodes_per_trial`` plays a trial in one batched pass.
        policy: a tensordict module writing ``"action"``.
        protocol: the episodes to play.
        seed: the cell's seed.
        reseed: ``reseed(policy, seed)`` for a stochastic policy: called before every trial with
            a seed derived from ``(seed, trial)``. torch's global generator is seeded the same
            way, so even a policy that draws from it is reproducible.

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
    trace_ids = env.bank.trace_ids[rows]
    parts = []
    for trial in range(protocol.trials):
        trial_seed = derive_seed(seed, "trial", trial)
        torch.manual_seed(trial_seed)
        if reseed is not None:
            reseed(policy, trial_seed)
        part = play_schedule(env, policy, rows, budgets, link_keys=link_keys(trace_ids, trial))
        part["trial"] = trial
        parts.append(part)
    table = pd.concat(parts, ignore_index=True)
    index = table["episode"].to_numpy()
    table["trace_id"] = env.bank.trace_ids[rows].numpy()[index]
    table["budget_frac"] = fracs.numpy()[index]
    table["budget"] = budgets.numpy()[index]
    table["episode"] = table["trial"] * per_trial + table["episode"]
    table = table[list(EPISODE_COLUMNS)]
    table.insert(0, PROTOCOL_COLUMN, protocol.label)
    return table
