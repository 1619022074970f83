"""Fleet tables: one row per robot-episode with the single-robot columns, and the fleet's figures."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch

from offbench.baselines.fleet import PerRobot, fleet_returns
from offbench.baselines.fleet_tables import FLEET_COLUMNS, FLEET_ID_COLUMNS, fleet_episodes, fleet_summary, jain_index
from offbench.baselines.link_policies import StreamPolicy
from offbench.envs.fleet import FleetEnv, FleetLink
from offbench.envs.links.link import CongestedLink
from offbench.envs.links.loss import GilbertElliott
from offbench.envs.links.spec import make_link
from offbench.envs.offload import OffloadEnv
from offbench.envs.synthetic import synthetic_bank
from offbench.evaluation import play_schedule
from offbench.schema import EPISODE_COLUMNS

LINK = {"name": "markov", "levels": [2.0, 8.0, 40.0], "stay": 0.8, "sigma": 0.3, "jump": "uniform",
        "overhead": 1.23, "compute_seconds": 0.02, "downlink_seconds": 0.05, "timeout_steps": 4,
        "loss": {"name": "gilbert-elliott", "p": 0.2, "r": 0.4, "loss_good": 0.0, "loss_bad": 0.9}}
PAYLOAD = 60_000.0


class _LossPattern(GilbertElliott):
    """Loses the requests sent at steps 1, 4, 7, ... whatever the key, so that a single-robot link
    and a fleet's (whose per-robot keys differ) lose the same requests."""

    def lost(self, keys: torch.Tensor, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
        bad = (torch.arange(steps) % 3 == 1).expand(len(keys), steps)
        return bad.clone(), bad.clone()


def test_a_fleet_of_one_gives_the_single_robot_episodes_table():
    bank = synthetic_bank(10, 24, seed=3)
    E = 10
    rows = torch.arange(E)
    budgets = torch.tensor([2, 5, 12, 24, 3] * 2)
    keys = torch.arange(E, dtype=torch.int64) * 7919 + 11
    base = make_link({**LINK, "loss": None}, 0.1)
    common = dict(loss=_LossPattern(), overhead=base.overhead, compute_seconds=base.compute_seconds,
                  downlink_seconds=base.downlink_seconds, timeout_steps=base.timeout_steps, step_seconds=0.1)
    single_link, fleet_link = CongestedLink(base.capacity, **common), FleetLink(base.capacity, **common)
    single = OffloadEnv(bank, num_envs=E, link=single_link, payload_bytes=PAYLOAD)
    fleet = FleetEnv(bank, robots=1, num_envs=4, link=fleet_link, payload_bytes=PAYLOAD)
    expected = play_schedule(single, StreamPolicy(single), rows, budgets, link_keys=keys)
    table = fleet_episodes(fleet, PerRobot(StreamPolicy(fleet)), rows[:, None], budgets, keys)
    assert list(table.columns) == list(FLEET_COLUMNS)
    assert FLEET_COLUMNS[:4] == FLEET_ID_COLUMNS and set(EPISODE_COLUMNS) - set(FLEET_COLUMNS) == {"episode", "trial",
                                                                                                 "budget_frac"}
    assert table["cloud_answers"].sum() > 0 and table["lost_requests"].sum() > 0  # not a trivial case
    for column in table.columns:
        if column in expected.columns and column not in ("trace_id", "budget"):
            np.testing.assert_allclose(table[column].to_numpy(dtype=float), expected[column].to_numpy(dtype=float),
                                       rtol=1e-6, atol=1e-9, err_msg=column)
    assert table["trace_id"].tolist() == rows.tolist() and table["budget"].tolist() == budgets.tolist()


def _fleet(robots: int = 3, num_envs: int = 4) -> tuple[FleetEnv, torch.Tensor, torch.Tensor, torch.Tensor]:
    bank = synthetic_bank(12, 20, seed=5)
    env = FleetEnv(bank, robots=robots, num_envs=num_envs, link=FleetLink.from_spec(LINK), payload_bytes=PAYLOAD)
    F = 7  # two waves, the second one short
    rows = (torch.arange(F * robots).reshape(F, robots) * 5) % bank.num_traces
    budgets = torch.tensor([2, 4, 8, 20, 1, 3, 10])
    keys = torch.arange(F, dtype=torch.int64) + 100
    return env, rows, budgets, keys


def test_its_returns_are_the_fleets_and_its_accounting_adds_up():
    env, rows, budgets, keys = _fleet()
    policy = PerRobot(StreamPolicy(env))
    table = fleet_episodes(env, policy, rows, budgets, keys)
    returns = fleet_returns(env, policy, rows, budgets, keys)
    np.testing.assert_allclose(table["return"].to_numpy(), returns.reshape(-1).numpy(), rtol=1e-6)
    assert len(table) == rows.numel() and table["fleet_episode"].tolist() == np.repeat(np.arange(7), 3).tolist()
    np.testing.assert_allclose(table["return"], table["loss_term"] + table["cost_term"], rtol=1e-5, atol=1e-4)
    assert (table["decisions"] == env.horizon).all()
    assert (table["cloud_answers"] + table["lost_requests"] <= table["cloud_queries"]).all()
    assert (table["cloud_queries"] <= table["budget"]).all() and (table["masked_actions"] == 0).all()
    assert table["cloud_answers"].sum() > 0


def test_jain_index():
    assert jain_index([3, 3, 3, 3]) == pytest.approx(1.0)
    assert jain_index([5, 0, 0, 0]) == pytest.approx(0.25)
    assert jain_index([1, 2]) == pytest.approx(9 / 10)
    assert math.isnan(jain_index([0, 0, 0]))
    for bad in ([], [1, -1], [1, float("nan")]):
        with pytest.raises(ValueError):
            jain_index(bad)


def test_the_summary_of_a_constructed_table():
    table = pd.DataFrame({
        "fleet_episode": [0, 0, 1, 1, 2, 2],
        "robot": [0, 1, 0, 1, 0, 1],
        "return": [-10.0, -20.0, -30.0, -40.0, -5.0, -5.0],
        "cloud_queries": [4, 4, 2, 0, 0, 0],
        "cloud_answers": [2, 2, 2, 0, 0, 0],
        "lost_requests": [1, 0, 0, 0, 0, 0],
        "mean_cloud_delay": [1.0, 3.0, 2.0, np.nan, np.nan, np.nan],
    })
    summary = fleet_summary(table, horizon=10)
    assert summary["mean_return"] == pytest.approx(-110 / 6)
    assert summary["fleet_return"] == pytest.approx((-30 - 70 - 10) / 3)
    assert summary["goodput"] == pytest.approx((4 + 2 + 0) / 3 / 10)
    # Fleet 0 is fair (1.0), fleet 1 one-sided (0.5), fleet 2 received nothing (left out).
    assert summary["fairness"] == pytest.approx(0.75) and summary["fairness_episodes"] == 2
    assert summary["lost_share"] == pytest.approx(1 / 10)
    assert summary["mean_delay"] == pytest.approx((2 * 1 + 2 * 3 + 2 * 2) / 6)
    assert summary["robot_delay"] == pytest.approx([(2 + 4) / 4, 3.0])
    with pytest.raises(ValueError, match="cloud_answers"):
        fleet_summary(table.drop(columns=["cloud_answers"]), horizon=10)
