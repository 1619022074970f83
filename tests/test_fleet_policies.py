"""Fleet policies: every single-robot heuristic on each robot, and the staggered keyframes."""

from __future__ import annotations

import pytest
import torch

from offbench.baselines.fleet import PerRobot, StaggeredPolicy
from offbench.baselines.heuristics import AllRobotPolicy, BudgetAwarePolicy, RandomPolicy, ThresholdPolicy
from offbench.baselines.link_policies import OnChangePolicy, PeriodicPolicy, StreamPolicy
from offbench.envs.fleet import FLEET_GROUP, FleetEnv, FleetLink
from offbench.envs.synthetic import synthetic_bank

LINK = {"name": "markov", "levels": [2.0, 8.0, 40.0], "stay": 0.8, "sigma": 0.3, "jump": "uniform",
        "overhead": 1.23, "compute_seconds": 0.02, "downlink_seconds": 0.05, "timeout_steps": 4,
        "loss": {"name": "gilbert-elliott", "p": 0.05, "r": 0.4, "loss_good": 0.0, "loss_bad": 0.8}}

POLICIES = {
    "random": lambda env: RandomPolicy(env, seed=1),
    "all-robot": AllRobotPolicy,
    "threshold": lambda env: ThresholdPolicy(env, 0.7),
    "budget-aware": BudgetAwarePolicy,
    "stream": StreamPolicy,
    "periodic": lambda env: PeriodicPolicy(env, 3),
    "on-change": lambda env: OnChangePolicy(env, 0.1),
    "staggered": StaggeredPolicy,
}


def _env(robots: int = 4, num_envs: int = 6) -> FleetEnv:
    bank = synthetic_bank(16, 30, seed=2)
    return FleetEnv(bank, robots=robots, num_envs=num_envs, link=FleetLink.from_spec(LINK), payload_bytes=60_000.0, seed=4)


@pytest.mark.parametrize("name", sorted(POLICIES))
def test_every_heuristic_runs_on_each_robot_without_masked_actions(name: str) -> None:
    env = _env()
    policy = PerRobot(POLICIES[name](env))
    rollout = env.rollout(env.horizon, policy, break_when_any_done=False)
    info = rollout["next", FLEET_GROUP, "info"]
    assert not bool(info["masked"].any())
    assert bool(rollout["next", "done"][:, -1].all())
    budget = rollout[FLEET_GROUP, "observation"][:, 0, :, env.obs_index("budget_frac")] * env.horizon
    assert bool((info["cloud_query"].sum(1) <= torch.round(budget)).all())  # each robot within its own budget
    if name == "all-robot":
        assert not bool(info["cloud_query"].any())
    if name == "stream":
        assert bool(info["cloud_query"].any()) and bool(info["cloud_answer"].any())


def test_staggered_robots_take_turns() -> None:
    env = _env(robots=3)
    rollout = env.rollout(env.horizon, PerRobot(StaggeredPolicy(env)), break_when_any_done=False)
    sent = rollout["next", FLEET_GROUP, "info", "cloud_query"]  # [E, T, N]
    t = torch.arange(env.horizon)[None, :, None]
    robot = torch.arange(3)[None, None, :]
    assert bool(sent.any())
    assert not bool((sent & (t % 3 != robot)).any())


def test_per_robot_refuses_what_is_not_a_heuristic() -> None:
    with pytest.raises(TypeError, match="HeuristicPolicy"):
        PerRobot(torch.nn.Linear(2, 2))


def test_calibrated_runs_on_each_robot_fitted_and_tuned_off_the_test_split() -> None:
    from offbench.baselines.fleet import calibrated_per_robot
    from offbench.envs.fleet import make_lidar_fleet

    tiny = {"drives": {"fit": 3, "train": 1, "val": 1, "test": 1}, "drive_steps": 60, "horizon": 20, "eval_stride": 20}
    env = make_lidar_fleet(3, num_envs=4, split="test", **tiny)
    policy = calibrated_per_robot(env, **tiny)
    tuning = policy.policy.tuning
    assert set(tuning["parameters"]) == {"cost_multiplier", "pace_slack"} and tuning["validation_returns"]
    env.set_schedule(torch.arange(12).reshape(4, 3) % env.bank.num_traces, torch.tensor([2, 5, 10, 20]),
                     link_keys=torch.arange(4, dtype=torch.int64))
    rollout = env.rollout(env.horizon, policy, break_when_any_done=False)  # PerRobot refuses a masked action
    info = rollout["next", FLEET_GROUP, "info"]
    assert not bool(info["masked"].any()) and bool(rollout["next", "done"][:, -1].all())
    assert bool((info["cloud_query"].sum(1) <= torch.tensor([2, 5, 10, 20])[:, None]).all())
