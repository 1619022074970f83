"""The hindsight oracle as a policy: it replays the exact optimum of each episode.

At the first decision of an episode the oracle reads which trace and budget the episode has from
the env's ``"privileged"`` key and the whole trace from the env (no other policy may), solves it
exactly with
:func:`~offbench.baselines.oracle_dp.solve_oracle` and then plays the optimal plan. The env is
deterministic given the trace, so the replayed plan earns exactly the optimal return: it is the
upper bound of the benchmark.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ..registry import AlgoEntry
from .oracle_dp import solve_oracle

__all__ = ["OraclePolicy", "ORACLE"]

PRIVILEGED = "privileged"


class OraclePolicy(TensorDictModuleBase):
    """Plays the hindsight-optimal plan of every episode.

    Plans are cached per (bank row, budget): an episode that replays a trace with a budget already
    solved (another trial, a later reset) costs a lookup, not a dynamic program.

    Args:
        env: an offloading env built with ``privileged=True``.
    """

    in_keys = [(PRIVILEGED, "row"), (PRIVILEGED, "budget"), (PRIVILEGED, "decision")]
    out_keys = ["action"]

    def __init__(self, env: Any) -> None:
        super().__init__()
        if not getattr(env, "privileged", False):
            raise ValueError("the oracle needs an env built with privileged=True")
        self.reward = env.reward_model
        self.num_classes = env.bank.num_classes
        self.protocol = env.protocol
        self.initial_cloud_label = getattr(env, "initial_cloud_label", False)
        self._episode_trace = env.episode_trace
        horizon = env.horizon
        length = horizon * (3 if env.protocol == "staged" else 1)
        shape = (env.bank.num_traces, horizon + 1)
        # Plans as int8 (actions -1..3) per (row, budget), filled as episodes arrive.
        self._plans = torch.full((*shape, length), -1, dtype=torch.int8)
        self._solved = torch.zeros(shape, dtype=torch.bool)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        priv = tensordict.get(PRIVILEGED)
        decision = priv.get("decision")
        batch = decision.shape
        row = priv.get("row").reshape(-1)
        budget = priv.get("budget").reshape(-1).clamp(max=self._solved.shape[1] - 1)
        todo = ~self._solved[row, budget]
        if bool(todo.any()):
            self._solve(todo.nonzero().squeeze(-1), row, budget)
        step = decision.reshape(-1).clamp(max=self._plans.shape[-1] - 1)
        action = self._plans[row, budget, step].to(torch.int64)
        # Past the end of a plan (never reached in a scheduled episode) any valid action will do.
        action = torch.where(action < 0, 2, action)
        tensordict.set("action", action.reshape(batch))
        return tensordict

    def _solve(self, idx: torch.Tensor, row: torch.Tensor, budget: torch.Tensor) -> None:
        # Several slots may start the same (row, budget) at once: solve each pair once.
        pairs = torch.unique(torch.stack([row[idx], budget[idx]], dim=1), dim=0)
        r, b = pairs[:, 0], pairs[:, 1]
        trace = self._episode_trace(r)
        solution = solve_oracle(
            trace["label"],
            trace["robot_pred"],
            trace["robot_conf"],
            trace["cloud_pred"],
            trace["cloud_conf"],
            b,
            reward=self.reward,
            num_classes=self.num_classes,
            protocol=self.protocol,
            initial_cloud_label=self.initial_cloud_label,
        )
        self._plans[r, b] = solution.actions.to(torch.int8)
        self._solved[r, b] = True


ORACLE = AlgoEntry(
    id="oracle",
    description="hindsight optimum: exact dynamic program over each episode (the upper bound)",
    build=lambda ctx: OraclePolicy(ctx.env),
    privileged=True,
    splits=(),
)
