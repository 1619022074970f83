"""How fleet policies scale with the fleet's size on the LIDAR fleet; prints markdown tables.

    python benchmarks/fleet_scaling.py                       # heuristics, 2/4/8/16 robots
    python benchmarks/fleet_scaling.py --learners 200000     # and MAPPO/IPPO, 200,000 fleet steps each

Protocol: 100 fleet episodes per size on the test traces (robot i of episode j replays test trace
(j + 7 i) mod 100), budget fraction 0.5 for every robot, link keys 0..99. Settings are chosen on
the val traces the same way (periodic's period in 1..12, on-change's threshold in 0..0.5 by 0.05,
with the best mean val return), never on test; calibrated on each robot is fitted on the
single-robot Lidar-Shared-v0's train split and swept on its val split (calibrated_per_robot). Returns are per robot and episode (the fleet's
return divided by its robots), so sizes compare; the all-robot row is the floor. A second table
gives each policy's goodput (cloud answers the fleet received per step) and Jain's fairness index
over the robots' answers (offbench.baselines.fleet_tables.fleet_summary) on the same test episodes.
"""

from __future__ import annotations

import argparse

import torch

from timing import load_average


def _episodes(env, count: int = 100):
    n = env.bank.num_traces
    rows = (torch.arange(count)[:, None] + 7 * torch.arange(env.robots)[None, :]) % n
    budgets = torch.full((count,), round(0.5 * env.horizon))
    return rows, budgets, torch.arange(count, dtype=torch.int64)


def _mean_return(env, policy, rows, budgets, keys) -> float:
    from offbench.algorithms.fleet_ppo import fleet_returns

    return float(fleet_returns(env, policy, rows, budgets, keys).mean())


def _test_figures(env, policy, rows, budgets, keys) -> dict:
    from offbench.baselines.fleet_tables import fleet_episodes, fleet_summary

    return fleet_summary(fleet_episodes(env, policy, rows, budgets, keys), env.horizon)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", default="2,4,8,16")
    parser.add_argument("--learners", type=int, default=0, help="fleet steps of MAPPO and IPPO (0: none)")
    args = parser.parse_args()
    torch.set_num_threads(1)

    from offbench.algorithms.fleet_ppo import FleetPPOConfig, train_fleet_ppo
    from offbench.baselines.fleet import PerRobot, StaggeredPolicy, calibrated_per_robot
    from offbench.baselines.heuristics import AllRobotPolicy, BudgetAwarePolicy
    from offbench.baselines.link_policies import OnChangePolicy, PeriodicPolicy, StreamPolicy
    from offbench.envs.fleet import make_lidar_fleet

    sizes = [int(r) for r in args.robots.split(",")]
    table: dict[str, dict[int, str]] = {}
    link_table: dict[str, dict[int, str]] = {}
    for robots in sizes:
        val, test = make_lidar_fleet(robots, num_envs=100, split="val"), make_lidar_fleet(robots, num_envs=100, split="test")
        v_eps, t_eps = _episodes(val), _episodes(test)

        def score(env, eps, make) -> float:
            return _mean_return(env, PerRobot(make(env)), *eps) / 1.0

        period = max(range(1, 13), key=lambda p: score(val, v_eps, lambda e: PeriodicPolicy(e, p)))
        threshold = max([i * 0.05 for i in range(11)], key=lambda h: score(val, v_eps, lambda e: OnChangePolicy(e, h)))
        makers = {
            "all-robot": AllRobotPolicy, "stream": StreamPolicy, "budget-aware": BudgetAwarePolicy,
            f"periodic (period {period} on val)": lambda e, p=period: PeriodicPolicy(e, p),
            f"on-change (threshold {threshold:.2f} on val)": lambda e, h=threshold: OnChangePolicy(e, h),
            "staggered": StaggeredPolicy,
        }

        def record(key: str, figures: dict, note: str = "", robots: int = robots) -> None:
            table.setdefault(key, {})[robots] = f"{figures['mean_return']:.1f}" + (f" ({note})" if note else "")
            link_table.setdefault(key, {})[robots] = f"{figures['goodput']:.3f} / {figures['fairness']:.3f}"

        for name, make in makers.items():
            key = name.split(" (")[0]
            record(key, _test_figures(test, PerRobot(make(test)), *t_eps), name.split(" (")[1][:-1] if "(" in name else "")
        # calibrated on each robot: fitted on the single-robot scenario's train split, swept on its val split.
        calibrated = calibrated_per_robot(test)
        chosen = calibrated.policy.tuning["parameters"]
        record("calibrated", _test_figures(test, calibrated, *t_eps),
               f"multiplier {chosen['cost_multiplier']:g}, slack {chosen['pace_slack']:g} on val")
        if args.learners:
            for centralized in (True, False):
                train = make_lidar_fleet(robots, num_envs=max(1, 1024 // robots), split="train")
                actor, _ = train_fleet_ppo(train, FleetPPOConfig(centralized=centralized, frames=args.learners))
                record("mappo" if centralized else "ippo", _test_figures(test, actor, *t_eps))
        print(f"done {robots} robots ({load_average()})", flush=True)
    print("| policy | " + " | ".join(f"{n} robots" for n in sizes) + " |")
    print("| --- |" + " --- |" * len(sizes))
    for name, row in table.items():
        print(f"| {name} | " + " | ".join(row.get(n, "") for n in sizes) + " |")
    print("\ngoodput (cloud answers received per fleet step) / Jain's fairness over the robots' answers:\n")
    print("| policy | " + " | ".join(f"{n} robots" for n in sizes) + " |")
    print("| --- |" + " --- |" * len(sizes))
    for name, row in link_table.items():
        print(f"| {name} | " + " | ".join(row.get(n, "") for n in sizes) + " |")


if __name__ == "__main__":
    main()
