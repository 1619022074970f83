"""How a fleet cell meets its envs and its policy: the fleet protocol and the fleet episodes table.

The fleet counterpart of :mod:`offbench.context`, for the cells of a fleet scenario
(:mod:`offbench.fleets`). Its code is part of every fleet entry's code digest (the fleet entries'
modules import it), so an edit here makes fleet results stale, never single-robot ones.

**The fleet protocol** is the paper's protocol (:class:`~offbench.evaluation.EvalProtocol`) played
by fleets. Trial ``k``, fleet ``j`` (of ``num_traces``), budget fraction ``b``: robot ``i`` replays
test trace ``(j + i * max(1, num_traces // robots)) mod num_traces`` of the split, so every trace is
played by every robot position once per trial and budget and no two robots of a fleet share a
trace (while ``robots <= num_traces``); every robot has budget ``budget_from_fraction(b, T)``; the
fleet's link randomness has the key ``derive_seed("fleet-link", j, k)``, the same for every budget
fraction and every policy, so comparisons stay paired. ``num_traces x budget fractions x trials``
fleet episodes (2,000 in the default protocol), each a row per robot.

**The table** (:data:`FLEET_EPISODE_COLUMNS`, after the ids and the protocol label): one row per
robot-episode, keyed by ``fleet_episode`` (``trial * episodes_per_trial + index``) and ``robot``,
with the single-robot episode columns of :func:`~offbench.baselines.fleet_tables.fleet_episodes`,
and ``fleet_bound``: for the ``bound`` reference, the upper bound on that fleet episode's hindsight
optimum (the same on each of its robots' rows); NaN for every other policy.

A fleet policy is a tensordict module on the ``"agents"`` group. One that needs the episodes in
advance (the bound's hindsight plan) also has ``prepare(env, rows, budgets, link_keys) -> dict``,
called once per trial with that trial's schedule before it plays; it returns per-fleet-episode
columns (``{"fleet_bound": tensor[F]}``) for the table.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
import torch

from offbench.cells import Cell
from offbench.contract import AlgoEntry, BuildContext
from offbench.envs.offload import budget_from_fraction
from offbench.evaluation import EvalProtocol, derive_seed
from offbench.fleets import make_fleet_env
from offbench.schema import ID_COLUMNS, PROTOCOL_COLUMN

__all__ = [
    "FLEET_EPISODE_COLUMNS",
    "FLEET_TABLE_COLUMNS",
    "fleet_schedule",
    "fleet_link_keys",
    "evaluate_fleet_policy",
    "fleet_context",
    "build_fleet_policy",
    "fleet_episodes_table",
]

#: The columns of a fleet episodes table after the ids and the protocol label.
FLEET_EPISODE_COLUMNS = (
    "fleet_episode", "trial", "budget_frac", "robot", "trace_id", "budget",
    "return", "loss_term", "cost_term", "n_reuse_robot", "n_reuse_cloud", "robot_queries", "cloud_queries",
    "accuracy", "decisions", "bytes_sent", "masked_actions", "cloud_answers", "lost_requests",
    "mean_cloud_delay", "fleet_bound",
)
#: Every column of a fleet cell's episodes.parquet, in order.
FLEET_TABLE_COLUMNS = (*ID_COLUMNS, PROTOCOL_COLUMN, *FLEET_EPISODE_COLUMNS)


def fleet_schedule(protocol: EvalProtocol, robots: int, horizon: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(rows, fleets, fracs, budgets)`` of one trial: ``rows`` ``[F, robots]`` bank rows, ``fleets``
    ``[F]`` the fleet index ``j`` of each episode, ``fracs`` and ``budgets`` ``[F]``; fleet-major."""
    n, B = protocol.num_traces, len(protocol.budget_fracs)
    fleets = torch.arange(n).repeat_interleave(B)
    offset = max(1, n // robots)
    rows = (fleets[:, None] + offset * torch.arange(robots)[None, :]) % n
    fracs = torch.tensor(protocol.budget_fracs, dtype=torch.float64).repeat(n)
    return rows, fleets, fracs, budget_from_fraction(fracs, horizon)


def fleet_link_keys(fleets: torch.Tensor, trial: int) -> torch.Tensor:
    """The link keys of a trial's fleet episodes: a function of the fleet and the trial only."""
    return torch.tensor([derive_seed("fleet-link", int(j), int(trial)) for j in fleets.tolist()], dtype=torch.int64)


def evaluate_fleet_policy(env: Any, policy: Any, protocol: EvalProtocol, *, seed: int = 0,
                          reseed: Any = None) -> pd.DataFrame:
    """Play the fleet protocol with a fleet policy; one row per robot-episode.

    Args:
        env: a fleet env on the split to evaluate (its first ``num_traces`` traces are used).
        policy: a fleet policy (``prepare`` is called per trial if it has one).
        protocol: the episodes to play.
        seed: the cell's seed (trial seeds derive from it, as in the single-robot protocol).
        reseed: ``reseed(policy, seed)`` for a stochastic policy, before every trial.

    Returns:
        A frame with ``protocol`` and :data:`FLEET_EPISODE_COLUMNS`.

    Raises:
        ValueError: if the env has fewer traces than the protocol needs.
    """
    from offbench.baselines.fleet_tables import fleet_episodes

    if env.bank.num_traces < protocol.num_traces:
        raise ValueError(f"the protocol needs {protocol.num_traces} traces but {env.env_id} has "
                         f"{env.bank.num_traces} on this split")
    rows, fleets, fracs, budgets = fleet_schedule(protocol, env.robots, env.horizon)
    per_trial = rows.shape[0]
    parts = []
    for trial in range(protocol.trials):
        trial_seed = derive_seed(seed, "trial", trial)
        torch.manual_seed(trial_seed)
        if reseed is not None:
            reseed(policy, trial_seed)
        keys = fleet_link_keys(fleets, trial)
        extra = policy.prepare(env, rows, budgets, keys) if hasattr(policy, "prepare") else {}
        part = fleet_episodes(env, policy, rows, budgets, keys)
        index = part["fleet_episode"].to_numpy()
        part["trial"] = trial
        part["budget_frac"] = fracs.numpy()[index]
        part["trace_id"] = env.bank.trace_ids[rows].reshape(-1).numpy()
        bound = extra.get("fleet_bound")
        part["fleet_bound"] = (np.asarray(bound, dtype=np.float64)[index] if bound is not None
                               else np.full(len(part), np.nan))
        part["fleet_episode"] = trial * per_trial + index
        parts.append(part)
    table = pd.concat(parts, ignore_index=True)[list(FLEET_EPISODE_COLUMNS)]
    table.insert(0, PROTOCOL_COLUMN, protocol.label)
    return table


def fleet_context(cell: Cell, entry: AlgoEntry, algo_config: dict[str, Any], progress: bool) -> BuildContext:
    """The build context of a fleet cell: its test fleet env (one fleet per episode of a trial) and
    a maker of the fleet scenario on the splits the entry declared (never test)."""
    allowed = set(entry.used_splits)

    def env_maker(*, split: str = "train", num_envs: int = 1, seed: int | None = None, **extra: Any):
        if split == "test":
            raise ValueError(f"{entry.id} asked for the test split: tune on 'val' and train on 'train'")
        if split not in allowed:
            declared = ", ".join(sorted(allowed)) or "none"
            raise ValueError(f"{entry.id} asked for the {split!r} split but declares splits={declared}; "
                             f"add {split!r} to its AlgoEntry.splits")
        return make_fleet_env(cell.env_id, num_envs=num_envs, seed=cell.seed if seed is None else seed,
                              split=split, **{**cell.env_options, **extra})

    env = make_fleet_env(cell.env_id, num_envs=cell.protocol.episodes_per_trial, seed=cell.seed, split="test",
                         **cell.env_options)
    return BuildContext(env_id=cell.env_id, env=env, seed=cell.seed, config=algo_config, make_env=env_maker,
                        protocol=cell.protocol, progress=progress, entry=entry)


def build_fleet_policy(cell: Cell, entry: AlgoEntry, ctx: BuildContext) -> Any:
    """The cell's fleet policy, built with torch's global generator seeded by the cell's seed."""
    torch.manual_seed(cell.seed)
    return entry.build(ctx)


def fleet_episodes_table(cell: Cell, entry: AlgoEntry, ctx: BuildContext, policy: Any) -> pd.DataFrame:
    """The fleet cell's episodes table with the cell's :data:`~offbench.schema.ID_COLUMNS` in front."""
    reseed = (lambda _policy, seed: entry.reseed(policy, seed)) if entry.reseed is not None else None
    episodes = evaluate_fleet_policy(ctx.env, policy, cell.protocol, seed=cell.seed, reseed=reseed)
    for name, value in reversed(list(zip(ID_COLUMNS, (cell.run_id, cell.env_id, cell.env_config, cell.algo, cell.seed)))):
        episodes.insert(0, name, value)
    return episodes
