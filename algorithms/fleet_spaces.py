"""The search spaces ``offbench tune`` explores for the fleet learners (``mappo``, ``ippo``).

Their settings are :class:`~offbench.algorithms.fleet_ppo.FleetPPOConfig`'s fields (the entries'
options); the space holds the ones that decide whether a robot learns to pay for the cloud at all:
the step size, the entropy bonus that keeps it trying the cloud, the discount over the delay of an
answer, and the scale of the rewards the critic fits. Imported by :mod:`offbench.tuning` when a
study is on a fleet scenario.
"""

from __future__ import annotations

from offbench.algorithms.spaces import SearchSpace, declare_search_space, log_uniform, one_of

__all__ = ["FLEET_PPO_SPACE"]

FLEET_PPO_SPACE = SearchSpace(
    lr=log_uniform(1e-4, 3e-3),
    entropy_coeff=log_uniform(1e-3, 1e-1),
    gamma=one_of(0.95, 0.99),
    reward_scale=one_of(0.03, 0.1, 0.3),
)

for _learner in ("mappo", "ippo"):
    declare_search_space(_learner, FLEET_PPO_SPACE)
