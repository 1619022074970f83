"""The fleet as a PettingZoo ParallelEnv: PettingZoo's own API and seed tests, and the same returns
as the TorchRL env."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pettingzoo = pytest.importorskip("pettingzoo")
from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402

from offbench.envs.fleet import FLEET_GROUP, FleetEnv, FleetLink  # noqa: E402
from offbench.envs.synthetic import synthetic_bank  # noqa: E402
from offbench.gym.fleet import FleetParallelEnv  # noqa: E402

LINK = {"name": "markov", "levels": [2.0, 8.0, 40.0], "stay": 0.8, "sigma": 0.3, "jump": "uniform",
        "overhead": 1.23, "compute_seconds": 0.02, "downlink_seconds": 0.05, "timeout_steps": 4,
        "loss": {"name": "gilbert-elliott", "p": 0.05, "r": 0.4, "loss_good": 0.0, "loss_bad": 0.8}}


def _fleet(robots: int = 3, seed: int = 0) -> FleetEnv:
    return FleetEnv(synthetic_bank(10, 20, seed=1), robots=robots, num_envs=1, link=FleetLink.from_spec(LINK),
                    payload_bytes=60_000.0, seed=seed)


def test_pettingzoo_parallel_api() -> None:
    parallel_api_test(FleetParallelEnv(_fleet()), num_cycles=100)


def test_pettingzoo_seeding() -> None:
    parallel_seed_test(lambda: FleetParallelEnv(_fleet()))


def test_same_returns_as_the_torchrl_env() -> None:
    view = FleetParallelEnv(_fleet(seed=5))
    core = _fleet(seed=5)
    observations, infos = view.reset()
    td = core.reset()
    total_view, total_core = np.zeros(3), np.zeros(3)
    while view.agents:
        actions = {a: int(view.action_space(a).sample(mask=infos[a]["action_mask"])) for a in view.agents}
        observations, rewards, terminations, truncations, infos = view.step(actions)
        chosen = torch.tensor([[actions[f"robot_{i}"] for i in range(3)]])
        td = core.step(td.set((FLEET_GROUP, "action"), chosen))["next"]
        total_view += [rewards[f"robot_{i}"] for i in range(3)]
        total_core += td[FLEET_GROUP, "reward"][0, :, 0].numpy()
        np.testing.assert_array_equal(observations["robot_1"], td[FLEET_GROUP, "observation"][0, 1].numpy())
    np.testing.assert_allclose(total_view, total_core)
    assert all(terminations.values()) and view.state().shape == (3 * len(core.observation_names),)


def test_bad_use_is_refused() -> None:
    with pytest.raises(ValueError, match="num_envs=1"):
        FleetParallelEnv(FleetEnv(synthetic_bank(4, 5), robots=2, num_envs=2, payload_bytes=1.0))
    view = FleetParallelEnv(_fleet())
    view.reset(seed=1)
    with pytest.raises(ValueError, match="missing"):
        view.step({"robot_0": 2})
    with pytest.raises(ValueError, match="unknown agent"):
        view.step({"robot_0": 2, "robot_1": 2, "robot_2": 2, "robot_9": 2})
