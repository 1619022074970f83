"""A leaderboard of fleet policies on the LIDAR fleet, scored between the robots alone and the bound.

    python benchmarks/fleet_leaderboard.py                     # 100 test fleet episodes of 4 robots
    python benchmarks/fleet_leaderboard.py --robots 8 --episodes 40 --budget-frac 0.2

Episodes: robot i of fleet episode j replays test trace (j + 7 i) mod 100, every robot with the
budget fraction given, link keys 0..F-1 (the episodes of benchmarks/fleet_scaling.py). The
heuristics' settings are chosen on the val traces (periodic's period in 1..12, on-change's
threshold in 0..0.5 by 0.05, by mean val return on the same kind of episodes), calibrated is fitted
and swept on the single-robot scenario's train and val splits; nothing is chosen on test.

Score of a policy: (mean R - mean R_all-robot) / (mean bound - mean R_all-robot) over the fleet
episodes, R the fleet's return (the sum over its robots): 0 is the robots alone, 1 the upper bound
on the fleet's hindsight optimum. The feasible plan (each robot's relaxed optimal actions replayed
through the real shared uplink) is a lower bound on that optimum, so its score shows how loose the
bound can be. Prints a markdown table and the bound's time; no test uses it.
"""

from __future__ import annotations

import argparse
import time

import torch

from timing import load_average

#: Fleet episodes whose feasible plans are made at once (their memory grows with it).
CHUNK = 10


def _episodes(env, count: int, frac: float):
    n = env.bank.num_traces
    rows = (torch.arange(count)[:, None] + 7 * torch.arange(env.robots)[None, :]) % n
    budgets = torch.full((count,), round(frac * env.horizon))
    return rows, budgets, torch.arange(count, dtype=torch.int64)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--budget-frac", type=float, default=0.5)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from offbench.baselines.fleet import PerRobot, StaggeredPolicy, calibrated_per_robot, fleet_returns
    from offbench.baselines.fleet_bound import feasible_fleet_returns, fleet_bound
    from offbench.baselines.fleet_tables import fleet_episodes, fleet_summary
    from offbench.baselines.heuristics import AllRobotPolicy, BudgetAwarePolicy
    from offbench.baselines.link_policies import OnChangePolicy, PeriodicPolicy, StreamPolicy
    from offbench.envs.fleet import make_lidar_fleet

    n, frac = args.robots, args.budget_frac
    val = make_lidar_fleet(n, num_envs=min(args.episodes, 100), split="val")
    test = make_lidar_fleet(n, num_envs=min(args.episodes, 100), split="test")
    v_eps, t_eps = _episodes(val, min(args.episodes, 100), frac), _episodes(test, args.episodes, frac)

    def on_val(make) -> float:
        return float(fleet_returns(val, PerRobot(make(val)), *v_eps).sum(1).mean())

    period = max(range(1, 13), key=lambda p: on_val(lambda e: PeriodicPolicy(e, p)))
    threshold = max([i * 0.05 for i in range(11)], key=lambda h: on_val(lambda e: OnChangePolicy(e, h)))
    policies = {
        "all-robot": PerRobot(AllRobotPolicy(test)),
        "stream": PerRobot(StreamPolicy(test)),
        "budget-aware": PerRobot(BudgetAwarePolicy(test)),
        f"periodic (period {period} on val)": PerRobot(PeriodicPolicy(test, period)),
        f"on-change (threshold {threshold:.2f} on val)": PerRobot(OnChangePolicy(test, threshold)),
        "staggered": PerRobot(StaggeredPolicy(test)),
    }
    calibrated = calibrated_per_robot(test)
    chosen = calibrated.policy.tuning["parameters"]
    policies[f"calibrated (multiplier {chosen['cost_multiplier']:g}, slack {chosen['pace_slack']:g} on val)"] = calibrated

    tic = time.perf_counter()
    bound = fleet_bound(test, *t_eps)
    bound_s = time.perf_counter() - tic
    tic = time.perf_counter()
    # In chunks: the plans keep every step's decisions for every budget, state and episode.
    rows_, budgets_, keys_ = t_eps
    feasible = torch.cat([feasible_fleet_returns(test, rows_[i:i + CHUNK], budgets_[i:i + CHUNK], keys_[i:i + CHUNK])
                          for i in range(0, args.episodes, CHUNK)])
    feasible_s = time.perf_counter() - tic

    rows = {}
    for name, policy in policies.items():
        table = fleet_episodes(test, policy, *t_eps)
        returns = torch.tensor(table.groupby("fleet_episode")["return"].sum().to_numpy())
        assert bool((returns <= bound.bound + 1e-6).all()), f"{name} is above the bound on a fleet episode"
        rows[name] = (returns, fleet_summary(table, test.horizon))
    robot = float(rows["all-robot"][0].mean())
    top = float(bound.bound.mean())

    def score(mean: float) -> str:
        return f"{(mean - robot) / (top - robot):.3f}" if top > robot else "n/a"

    print(f"{args.episodes} test fleet episodes of {n} robots, budget {round(frac * test.horizon)} each "
          f"({load_average()})\n")
    print("| policy | mean fleet return | score | goodput | fairness | mean delay (steps) |")
    print("| --- | --- | --- | --- | --- | --- |")
    print(f"| the bound | {top:.1f} | 1 | | | |")
    print(f"| feasible plan (a lower bound on the optimum) | {float(feasible.mean()):.1f} | "
          f"{score(float(feasible.mean()))} | | | |")
    for name, (returns, figures) in sorted(rows.items(), key=lambda kv: -float(kv[1][0].mean())):
        mean = float(returns.mean())
        print(f"| {name} | {mean:.1f} | {score(mean)} | {figures['goodput']:.3f} | {figures['fairness']:.3f} | "
              f"{figures['mean_delay']:.2f} |")
    print(f"\nthe bound: {bound_s:.1f} s for {args.episodes} fleet episodes ({bound_s / args.episodes:.2f} s each; "
          f"best price 0 on {int((bound.price == 0).sum())} of them); the feasible plans: {feasible_s:.1f} s")


if __name__ == "__main__":
    main()
