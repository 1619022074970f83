"""The hindsight oracle as a policy: it replays the exact optimum of each episode.

When an episode starts in a slot, the oracle reads which trace, budget and link key the episode
has from the env's ``"privileged"`` key, and the whole trace and the link plan from the env (no
other policy may), solves it exactly with :func:`~offbench.baselines.oracle_dp.solve_oracle` and
then plays the optimal plan. The env is deterministic given the trace and the link plan, so the
replayed plan earns exactly the optimal return: it is the upper bound of the benchmark.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from offbench.baselines.oracle_dp import solve_oracle
from offbench.contract import AlgoEntry
from offbench.envs.budget import FixedBudget

__all__ = ["OraclePolicy", "ORACLE"]

PRIVILEGED = "privileged"


class OraclePolicy(TensorDictModuleBase):
    """Plays the hindsight-optimal plan of every episode.

    Plans are cached per episode (bank row, link key, budget; with the instant link the key does
    not matter): an episode that replays one already solved (another trial, a later reset) costs a
    lookup, not a dynamic program. Each slot keeps the plan of the episode it plays and reloads it
    when the privileged key says the slot plays another episode.

    Args:
        env: an offloading env built with ``privileged=True`` on the fixed budget.

    Raises:
        ValueError: for an env without the privileged key or with another budget model.
    """

    in_keys = [
        (PRIVILEGED, "row"),
        (PRIVILEGED, "budget"),
        (PRIVILEGED, "decision"),
        (PRIVILEGED, "link_key"),
    ]
    out_keys = ["action"]

    def __init__(self, env: Any) -> None:
        super().__init__()
        if not getattr(env, "privileged", False):
            raise ValueError("the oracle needs an env built with privileged=True")
        if not isinstance(getattr(env, "budget_model", None), FixedBudget):
            raise ValueError("the oracle solves the fixed budget of N_budget cloud queries per episode only")
        self.reward = env.reward_model
        self.num_classes = env.bank.num_classes
        self.protocol = env.protocol
        self.initial_cloud_label = getattr(env, "initial_cloud_label", False)
        self.horizon = env.horizon
        self._episode_trace = env.episode_trace
        self._episode_link = None if env.instant_link else env.episode_link
        self._length = env.horizon * (3 if env.protocol == "staged" else 1)
        # Plans as int8 (actions -1..3), one row per solved episode, and where each one is.
        self._store = torch.full((1, self._length), -1, dtype=torch.int8)
        self._index: dict[tuple[int, int, int], int] = {}
        self._slot_episode = torch.empty((0, 3), dtype=torch.int64)
        self._slot_plan = torch.empty(0, dtype=torch.int64)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        priv = tensordict.get(PRIVILEGED)
        decision = priv.get("decision")
        batch = decision.shape
        row = priv.get("row").reshape(-1)
        budget = priv.get("budget").reshape(-1).clamp(max=self.horizon)
        key = priv.get("link_key").reshape(-1)
        if self._episode_link is None:
            key = torch.zeros_like(key)  # every key gives the instant link the same plan
        episode = torch.stack([row, key, budget], dim=1)
        if self._slot_episode.shape != episode.shape:
            self._slot_episode = torch.full_like(episode, -1)
            self._slot_plan = torch.zeros(episode.shape[0], dtype=torch.int64)
        changed = (episode != self._slot_episode).any(dim=1)
        if bool(changed.any()):
            self._load(changed.nonzero().squeeze(-1), episode)
        step = decision.reshape(-1).clamp(max=self._length - 1)
        action = self._store[self._slot_plan, step].to(torch.int64)
        # Past the end of a plan (never reached in a scheduled episode) any valid action will do.
        action = torch.where(action < 0, 2, action)
        tensordict.set("action", action.reshape(batch))
        return tensordict

    def _load(self, slots: torch.Tensor, episode: torch.Tensor) -> None:
        """Point ``slots`` at the plans of their episodes, solving the ones not solved yet."""
        wanted = [tuple(e) for e in episode[slots].tolist()]
        todo = sorted({e for e in wanted if e not in self._index})
        if todo:
            rows, keys, budgets = torch.tensor(todo, dtype=torch.int64).unbind(1)
            trace = self._episode_trace(rows)
            solution = solve_oracle(
                trace["label"],
                trace["robot_pred"],
                trace["robot_conf"],
                trace["cloud_pred"],
                trace["cloud_conf"],
                budgets,
                reward=self.reward,
                num_classes=self.num_classes,
                protocol=self.protocol,
                initial_cloud_label=self.initial_cloud_label,
                link=None if self._episode_link is None else self._episode_link(rows, keys),
            )
            first = self._store.shape[0]
            self._store = torch.cat([self._store, solution.actions.to(torch.int8)])
            self._index.update({e: first + i for i, e in enumerate(todo)})
        self._slot_plan[slots] = torch.tensor([self._index[e] for e in wanted], dtype=torch.int64)
        self._slot_episode[slots] = episode[slots]


ORACLE = AlgoEntry(
    id="oracle",
    description="hindsight optimum: exact dynamic program over each episode (the upper bound)",
    build=lambda ctx: OraclePolicy(ctx.env),
    privileged=True,
    splits=(),
    seed_invariant=True,
)
