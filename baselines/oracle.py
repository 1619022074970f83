"""The hindsight oracle as a policy: it replays the exact optimum of each episode.

At the first decision of an episode the oracle reads the whole episode from the env's
``"privileged"`` key (no other policy may), solves it exactly with
:func:`~offbench.baselines.oracle_dp.solve_oracle` and then plays the optimal plan. The env is
deterministic given the trace, so the replayed plan earns exactly the optimal return: it is the
upper bound of the benchmark.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ..registry import AlgoEntry, BuildContext
from .oracle_dp import solve_oracle

__all__ = ["OraclePolicy", "ORACLE"]

PRIVILEGED = "privileged"


class OraclePolicy(TensorDictModuleBase):
    """Plays the hindsight-optimal plan of every episode.

    Args:
        env: an offloading env built with ``privileged=True``.
    """

    in_keys = [
        (PRIVILEGED, "label"),
        (PRIVILEGED, "robot_pred"),
        (PRIVILEGED, "robot_conf"),
        (PRIVILEGED, "cloud_pred"),
        (PRIVILEGED, "cloud_conf"),
        (PRIVILEGED, "budget"),
        (PRIVILEGED, "decision"),
    ]
    out_keys = ["action"]

    def __init__(self, env: Any) -> None:
        super().__init__()
        if not getattr(env, "privileged", False):
            raise ValueError("the oracle needs an env built with privileged=True")
        self.reward = env.reward_model
        self.num_classes = env.bank.num_classes
        self.protocol = env.protocol
        self.initial_cloud_label = getattr(env, "initial_cloud_label", False)
        self.plan: torch.Tensor | None = None
        #: Optimal return of the episode each slot is playing (for checks).
        self.value: torch.Tensor | None = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        priv = tensordict.get(PRIVILEGED)
        decision = priv.get("decision")
        batch = decision.shape
        flat_decision = decision.reshape(-1)
        if self.plan is None or self.plan.shape[0] != flat_decision.numel():
            self.plan = None
        new = flat_decision == 0 if self.plan is not None else torch.ones_like(flat_decision, dtype=torch.bool)
        if bool(new.any()):
            rows = new.nonzero().squeeze(-1)

            def get(key: str) -> torch.Tensor:
                value = priv.get(key)
                return value.reshape(flat_decision.numel(), *value.shape[len(batch) :])[rows]

            solution = solve_oracle(
                get("label"),
                get("robot_pred"),
                get("robot_conf"),
                get("cloud_pred"),
                get("cloud_conf"),
                get("budget"),
                reward=self.reward,
                num_classes=self.num_classes,
                protocol=self.protocol,
                initial_cloud_label=self.initial_cloud_label,
            )
            if self.plan is None:
                self.plan = torch.zeros(flat_decision.numel(), solution.actions.shape[1], dtype=torch.int64)
                self.value = torch.zeros(flat_decision.numel(), dtype=torch.float64)
            self.plan[rows] = solution.actions
            self.value[rows] = solution.value
        step = flat_decision.clamp(max=self.plan.shape[1] - 1)
        action = self.plan.gather(1, step.unsqueeze(1)).squeeze(1)
        # Past the end of a plan (never reached in a scheduled episode) any valid action will do.
        action = torch.where(action < 0, 2, action)
        tensordict.set("action", action.reshape(batch))
        return tensordict


ORACLE = AlgoEntry(
    id="oracle",
    description="hindsight optimum: exact dynamic program over each episode (the upper bound)",
    build=lambda ctx: OraclePolicy(ctx.env),
    privileged=True,
)
