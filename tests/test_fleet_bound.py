"""The fleet's upper bound: why it must let answers enter late (a pinned case), and that it is at least
the exact joint optimum of tiny fleets, the exact single-robot oracle and every fleet heuristic.

The obvious relaxation, "each robot alone on the whole uplink (never slower than its fair share),
solved by the exact single-robot DP", is not an upper bound under the cache rule: an answer that
arrives later can be worth more, because it leaves the older answer in the cloud cache for the
steps where the older one is right. The first test pins a concrete case.
"""

from __future__ import annotations

import itertools

import pytest
import torch

from offbench.baselines.fleet import PerRobot, StaggeredPolicy
from offbench.baselines.fleet_bound import (
    PRICE_GRID,
    RobotEpisodes,
    alone_plans,
    feasible_fleet_returns,
    fleet_bound,
    relaxed_values,
)
from offbench.baselines.heuristics import AllRobotPolicy, BudgetAwarePolicy, RandomPolicy
from offbench.baselines.link_policies import OnChangePolicy, PeriodicPolicy, StreamPolicy
from offbench.baselines.oracle_dp import solve_oracle
from offbench.envs.fleet import FLEET_GROUP, FleetEnv, FleetLink, make_lidar_fleet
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


# ----------------------------------------------------------------------------- the bound

_T, _N = 4, 2
_SEQUENCES = torch.tensor(list(itertools.product(range(4), repeat=_N * _T)))


def _tiny(instance: int) -> tuple[FleetEnv, torch.Tensor, torch.Tensor, torch.Tensor, FleetLink]:
    bank = synthetic_bank(6, _T, num_classes=3, seed=instance, robot_accuracy=[0.0, 0.2, 0.4][instance % 3],
                          segment_mean=3.0)
    loss = {"name": "gilbert-elliott", "p": 0.2, "r": 0.5, "loss_good": 0.0, "loss_bad": 0.9} if instance % 2 else None
    link = FleetLink.from_spec({
        "name": "markov", "levels": [[0.5, 1.0, 2.0], [1.0, 3.0, 6.0], [2.0, 4.0, 8.0]][instance % 3], "stay": 0.7,
        "sigma": 0.3, "jump": "uniform", "overhead": 1.23, "compute_seconds": 0.02, "downlink_seconds": 0.02,
        "timeout_steps": 2, "loss": loss,
    })
    rows = torch.tensor([[instance % 6, (instance + 1) % 6]])
    return FleetEnv(bank, robots=_N, num_envs=1, link=link, payload_bytes=30_000.0), rows, torch.tensor([[4, 4]]), \
        torch.tensor([7 + instance]), link


def _joint_optimum(env: FleetEnv, rows, budgets, key, link) -> float:
    """Every joint action sequence of the fleet through the real env; the best with no masked action."""
    M = _SEQUENCES.shape[0]
    every = FleetEnv(env.bank, robots=_N, num_envs=M, link=link, payload_bytes=30_000.0)
    every.set_schedule(rows.expand(M, _N), budgets.expand(M, _N), link_keys=key.expand(M))
    td = every.reset()
    total = torch.zeros(M, dtype=torch.float64)
    masked = torch.zeros(M, dtype=torch.bool)
    for t in range(_T):
        td = every.step(td.set((FLEET_GROUP, "action"), _SEQUENCES.reshape(M, _T, _N)[:, t]))["next"]
        total += td[FLEET_GROUP, "reward"].squeeze(-1).sum(-1).double()
        masked |= td[FLEET_GROUP, "info", "masked"].any(-1)
    return float(total[~masked].max())


def test_bound_optimum_and_feasible_plan_are_ordered_on_tiny_fleets() -> None:
    """bound >= exact joint optimum (every joint action sequence through the real env) >= the
    relaxed plans replayed through the real fleet, on every instance."""
    gaps, priced, feasibles = [], 0, []
    for instance in (0, 2, 5, 6, 9, 16, 21, 22):
        env, rows, budgets, key, link = _tiny(instance)
        optimum = _joint_optimum(env, rows, budgets, key, link)
        bound = fleet_bound(env, rows, budgets, key)
        feasible = float(feasible_fleet_returns(env, rows, budgets, key)[0])
        assert float(bound.bound[0]) >= optimum - 1e-9 >= feasible - 2e-9, instance
        feasibles.append(optimum - feasible)
        assert float(bound.bound[0]) <= float(bound.decoupled[0]) + 1e-9
        gaps.append(float(bound.bound[0]) - optimum)
        priced += float(bound.bound[0]) < float(bound.decoupled[0]) - 1e-9
    # Not vacuous: tight on some fleets, strictly above on others, and the price tightened one.
    assert min(gaps) == pytest.approx(0.0, abs=1e-9) and max(gaps) > 1.0 and priced >= 1
    # The replayed relaxed plans reach the optimum on some fleets (so the lower bound is not trivial).
    assert min(feasibles) == pytest.approx(0.0, abs=1e-9)


def test_the_relaxed_robot_is_at_least_the_exact_single_robot_oracle() -> None:
    bank = synthetic_bank(40, 12, num_classes=3, seed=11, robot_accuracy=0.3, segment_mean=2.5)
    spec = {"name": "markov", "levels": [1.0, 3.0, 9.0], "stay": 0.8, "sigma": 0.3, "jump": "uniform",
            "overhead": 1.23, "compute_seconds": 0.02, "downlink_seconds": 0.05, "timeout_steps": 3, "loss": None}
    keys = torch.arange(40, dtype=torch.int64) + 5
    payload = torch.full((40, 12), 60_000.0, dtype=torch.float64)
    plan = make_link(spec, 0.1).plan(keys, payload)
    alone = alone_plans(FleetLink.from_spec(spec), keys, payload[:, None, :])
    assert torch.equal(alone.arrival[:, 0], plan.arrival.clamp(max=12)) and torch.equal(alone.free_at[:, 0].clamp(max=12), plan.free_at.clamp(max=12))
    episodes = RobotEpisodes(bank.label, bank.robot_pred, bank.cloud_pred, alone.arrival[:, 0], alone.free_at[:, 0],
                             alone.lost[:, 0], alone.wire[:, 0])
    relaxed = relaxed_values(episodes, bank.num_classes, reward_preset("paper-code"))
    for budget in (0, 2, 5, 12):
        exact = solve_oracle(bank.label, bank.robot_pred, bank.robot_conf, bank.cloud_pred, bank.cloud_conf,
                             torch.full((40,), budget), reward_preset("paper-code"), bank.num_classes, link=plan).value
        assert bool((relaxed[:, budget] >= exact - 1e-9).all()), budget
    # With no cloud query, nothing differs: the relaxation is the robot alone, exactly.
    zero = solve_oracle(bank.label, bank.robot_pred, bank.robot_conf, bank.cloud_pred, bank.cloud_conf,
                        torch.zeros(40, dtype=torch.int64), reward_preset("paper-code"), bank.num_classes, link=plan).value
    torch.testing.assert_close(relaxed[:, 0], zero.to(torch.float64))


def test_late_entry_recovers_what_the_faster_link_lost() -> None:
    # The pinned case: alone on the faster link, an answer may wait in the pending slot, so the
    # relaxed value is at least the slower link's optimum (-82), above the faster link's (-88).
    bank = synthetic_bank(200, 16, seed=26, robot_accuracy=0.5, segment_mean=2.0)
    row = slice(20, 21)
    spec = {"name": "constant", "mbps": 3.0, "overhead": 1.23, "compute_seconds": 0.02, "downlink_seconds": 0.05,
            "timeout_steps": 4, "loss": None}
    plan = make_link(spec, 0.1).plan(torch.tensor([20]), torch.full((1, 16), 60_000.0, dtype=torch.float64))
    episodes = RobotEpisodes(bank.label[row], bank.robot_pred[row], bank.cloud_pred[row], plan.arrival, plan.free_at,
                             torch.zeros(1, 16, dtype=torch.bool), torch.full((1, 16), 73_800.0))
    relaxed = relaxed_values(episodes, bank.num_classes, reward_preset("paper-code"))
    assert float(relaxed[0, 4]) >= _oracle_return(1.5)[0]


TINY_LIDAR = {"drives": {"fit": 3, "train": 1, "val": 1, "test": 1}, "drive_steps": 60, "horizon": 20, "eval_stride": 20}


def test_no_fleet_policy_beats_the_bound_on_any_episode() -> None:
    env = make_lidar_fleet(3, num_envs=12, split="test", **TINY_LIDAR)
    traces = env.bank.num_traces
    rows = torch.arange(12 * 3).reshape(12, 3) % traces
    budgets = torch.tensor([2, 4, 10, 20] * 3)
    keys = torch.arange(12, dtype=torch.int64) * 31 + 1
    bound = fleet_bound(env, rows, budgets, keys).bound
    policies = {
        "all-robot": AllRobotPolicy(env), "random": RandomPolicy(env, seed=2), "budget-aware": BudgetAwarePolicy(env),
        "stream": StreamPolicy(env), "periodic": PeriodicPolicy(env, 3), "on-change": OnChangePolicy(env, 0.05),
        "staggered": StaggeredPolicy(env),
    }
    for name, heuristic in policies.items():
        env.set_schedule(rows, budgets, link_keys=keys)
        td = env.reset()
        total = torch.zeros(12, dtype=torch.float64)
        for _ in range(env.horizon):
            td = env.step(PerRobot(heuristic)(td))["next"]
            total += td[FLEET_GROUP, "reward"].squeeze(-1).sum(-1).double()
        assert bool((total <= bound + 1e-9).all()), name


def test_an_episode_bound_depends_on_its_inputs_only() -> None:
    env, rows, _, key, _ = _tiny(6)
    other, other_rows, _, other_key, _ = _tiny(9)
    both_rows = torch.cat([rows, rows, other_rows % env.bank.num_traces])
    both = fleet_bound(env, both_rows, torch.tensor([4, 2, 4]), torch.cat([key, key, other_key]))
    alone4 = fleet_bound(env, rows, torch.tensor([4]), key)
    alone2 = fleet_bound(env, rows, torch.tensor([2]), key)
    assert float(both.bound[0]) == float(alone4.bound[0]) and float(both.bound[1]) == float(alone2.bound[0])
    assert float(both.price[0]) == float(alone4.price[0])


def test_the_price_search_stops_early_and_finds_the_grids_minimum(monkeypatch) -> None:
    """The bound is convex in the price, so stopping a fleet's search at the first price that improves
    none of its episodes gives the minimum over the whole grid, with fewer solves."""
    import offbench.baselines.fleet_bound as module

    env = make_lidar_fleet(3, num_envs=12, split="test", **TINY_LIDAR)
    rows = torch.arange(12 * 3).reshape(12, 3) % env.bank.num_traces
    budgets = torch.tensor([2, 4, 10, 20] * 3)
    keys = torch.arange(12, dtype=torch.int64) * 31 + 1
    solved = []
    real = module.relaxed_values
    monkeypatch.setattr(module, "relaxed_values", lambda episodes, *a, **k: solved.append(len(episodes.label)) or
                        real(episodes, *a, **k))
    bound = fleet_bound(env, rows, budgets, keys)
    searched = sum(solved)
    each = torch.stack([fleet_bound(env, rows, budgets, keys, prices=(p,)).bound for p in PRICE_GRID])
    assert torch.equal(bound.bound, each.min(0).values)
    assert searched < len(PRICE_GRID) * len(torch.unique(torch.cat([rows, keys[:, None]], 1), dim=0)) * 3
    # The tiny fleets too, where a price tightens the bound below the decoupled one.
    for instance in (0, 2, 5, 6, 9, 16, 21, 22):
        env, rows, budgets, key, _ = _tiny(instance)
        every = min(float(fleet_bound(env, rows, budgets, key, prices=(p,)).bound[0]) for p in PRICE_GRID)
        assert float(fleet_bound(env, rows, budgets, key).bound[0]) == every, instance


def test_the_bounds_plans_are_each_episodes_own_relaxed_plan() -> None:
    """fleet_bound(plans=True) solves fleets that share traces and link key once for every budget,
    in chunks, and settles most episodes at price 0 from the plans' bytes: the plans must be those
    of each episode solved alone, and their bytes what replaying them takes."""
    from offbench.baselines.fleet_bound import relaxed_plans, robot_episodes

    env = make_lidar_fleet(3, num_envs=12, split="test", **TINY_LIDAR)
    rows = torch.arange(12 * 3).reshape(12, 3) % env.bank.num_traces
    rows[6:] = rows[:6]  # the same fleets again, with other budgets
    budgets = torch.tensor([2, 4, 10, 20, 1, 0, 20, 10, 4, 2, 0, 1])
    keys = torch.cat([torch.arange(6), torch.arange(6)]).to(torch.int64) * 31 + 1
    out = fleet_bound(env, rows, budgets, keys, plans=True)
    for f in range(12):
        alone = relaxed_plans(robot_episodes(env, rows[f:f + 1], keys[f:f + 1]), env.bank.num_classes,
                              env.reward_model, budgets[f].repeat(3))
        assert torch.equal(out.plans[f], alone), f
        assert int((alone == 3).sum(1).max()) <= int(budgets[f])
    assert bool((out.taken >= 0).all()) and bool((out.taken[budgets == 0] == 0).all())
    # Where the plans fit in the uplink's bytes, the bound is the price-0 (decoupled) value.
    capacity = env.link.bytes_per_step(keys, env.horizon).sum(1)
    fits = out.taken.sum(1) <= capacity
    assert bool(fits.any()) and torch.equal(out.bound[fits], out.decoupled[fits])
