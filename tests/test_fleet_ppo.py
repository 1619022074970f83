"""MAPPO and IPPO on the fleet env: they train through TorchRL's multi-agent modules and loss, learn
to beat the robot alone on an easy fleet, respect the masks, and repeat themselves from a seed."""

from __future__ import annotations

import math

import pytest
import torch

from offbench.algorithms.fleet_ppo import FleetPPOConfig, fleet_returns, train_fleet_ppo
from offbench.baselines.fleet import PerRobot
from offbench.baselines.heuristics import AllRobotPolicy
from offbench.envs.fleet import FLEET_GROUP, FleetEnv, FleetLink
from offbench.envs.synthetic import synthetic_bank

#: A fast link and a poor robot: asking the cloud pays, so a learner has something to find.
LINK = {"name": "markov", "levels": [8.0, 20.0, 40.0], "stay": 0.8, "sigma": 0.3, "jump": "uniform",
        "overhead": 1.23, "compute_seconds": 0.02, "downlink_seconds": 0.05, "timeout_steps": 4, "loss": None}
BANK = synthetic_bank(64, 20, seed=1, robot_accuracy=0.4)


def _env(num_envs: int, seed: int = 0) -> FleetEnv:
    return FleetEnv(BANK, robots=3, num_envs=num_envs, link=FleetLink.from_spec(LINK), payload_bytes=60_000.0, seed=seed)


def _episodes() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    rows = torch.arange(48 * 3).reshape(48, 3) % BANK.num_traces
    return rows, torch.full((48,), 10), torch.arange(48, dtype=torch.int64)


@pytest.mark.parametrize("centralized", [True, False], ids=["mappo", "ippo"])
def test_fleet_ppo_learns_to_beat_the_robot_alone(centralized: bool) -> None:
    config = FleetPPOConfig(centralized=centralized, frames=64 * 20 * 30, rollout=20)
    actor, history = train_fleet_ppo(_env(64), config)
    assert history[-1]["frames"] == config.frames and history[-1]["robot_steps"] == 3 * config.frames
    assert all(math.isfinite(row[k]) for row in history for k in ("loss_objective", "loss_critic", "loss_entropy"))
    assert history[-1]["mean_reward"] > history[0]["mean_reward"] + 1.0
    rows, budgets, keys = _episodes()
    learned = fleet_returns(_env(16), actor, rows, budgets, keys)
    alone = fleet_returns(_env(16), PerRobot(AllRobotPolicy(_env(16))), rows, budgets, keys)
    assert float(learned.mean()) > float(alone.mean()) + 20.0


def test_the_learned_policy_never_takes_a_masked_action_and_repeats_from_a_seed() -> None:
    config = FleetPPOConfig(centralized=True, frames=64 * 20 * 4, rollout=20, seed=3)
    first, log_a = train_fleet_ppo(_env(64), config)
    _, log_b = train_fleet_ppo(_env(64), config)
    assert [r["mean_reward"] for r in log_a] == [r["mean_reward"] for r in log_b]
    env = _env(8)
    rollout = env.rollout(env.horizon, first, break_when_any_done=False)
    assert not bool(rollout["next", FLEET_GROUP, "info", "masked"].any())


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="frames must be an integer >= 1"):
        FleetPPOConfig(frames=0)
    with pytest.raises(ValueError, match="gamma must lie in"):
        FleetPPOConfig(gamma=1.5)
