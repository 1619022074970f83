"""What an upper bound on a fleet's hindsight optimum must allow (issue 21's bound is still to come).

The obvious relaxation, "each robot alone on the whole uplink (never slower than its fair share),
solved by the exact single-robot DP", is not an upper bound under the cache rule: an answer that
arrives later can be worth more, because it leaves the older answer in the cloud cache for the
steps where the older one is right. This pins a concrete case, so that a bound built later lets
each robot delay an answer's entry into its cache (or proves its bound another way).
"""

from __future__ import annotations

import torch

from offbench.baselines.oracle_dp import solve_oracle
from offbench.envs.links.spec import make_link
from offbench.envs.rewards import reward_preset
from offbench.envs.synthetic import synthetic_bank


def _oracle_return(mbps: float) -> tuple[float, list[int]]:
    bank = synthetic_bank(200, 16, seed=26, robot_accuracy=0.5, segment_mean=2.0)
    row = slice(20, 21)
    link = make_link({"name": "constant", "mbps": mbps, "overhead": 1.23, "compute_seconds": 0.02,
                      "downlink_seconds": 0.05, "timeout_steps": 4, "loss": None}, 0.1)
    plan = link.plan(torch.tensor([20]), torch.full((1, 16), 60_000.0, dtype=torch.float64))
    solution = solve_oracle(
        bank.label[row], bank.robot_pred[row], bank.robot_conf[row], bank.cloud_pred[row], bank.cloud_conf[row],
        torch.tensor([4]), reward_preset("paper-code"), bank.num_classes, link=plan,
    )
    delay = (plan.arrival[0] - torch.arange(16)).unique().tolist()
    return float(solution.value[0]), delay


def test_a_faster_link_can_lower_the_hindsight_optimum() -> None:
    slow, slow_delay = _oracle_return(1.5)
    fast, fast_delay = _oracle_return(3.0)
    assert slow_delay == [5] and fast_delay == [3]  # every answer 5 steps after its request, or 3
    # Twice the capacity, and the optimum is worse: -88 against -82.
    assert fast < slow - 5.0
