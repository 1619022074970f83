"""Time of the fleet bound (and its feasible plan) on the fleet protocol's episodes.

    python benchmarks/bench_fleet_bound.py                  # 100 fleets x 5 budgets x 4 trials = 2,000
    python benchmarks/bench_fleet_bound.py --robots 8 --trials 1

The episodes are those `offbench run --env Lidar-Fleet-v0` plays on the test split (the fleet
protocol of offbench.fleet_eval: fleet j of trial k, robot i on trace (j + i * 100 // N) mod 100,
link key derive_seed("fleet-link", j, k)). Per trial it prints the bound's wall and CPU time (one
torch thread), how many fleet episodes were settled at price 0 (their price-0 plans fit in the
uplink's bytes, so 0 is the exact minimum over every price) and the mean bound and all-robot
return; then the total against the target (2,000 fleet episodes of 4 robots in at most 60 s on one
core). CPU seconds move less than wall seconds with the machine's load, which is printed too.
"""

from __future__ import annotations

import argparse

import torch

from timing import load_average, timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--traces", type=int, default=100)
    parser.add_argument("--trials", type=int, default=4)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from offbench.baselines.fleet import PerRobot, fleet_returns
    from offbench.baselines.fleet_bound import fleet_bound
    from offbench.baselines.heuristics import AllRobotPolicy
    from offbench.envs.fleet import make_lidar_fleet
    from offbench.evaluation import EvalProtocol
    from offbench.fleet_eval import fleet_link_keys, fleet_schedule

    env = make_lidar_fleet(args.robots, split="test", num_envs=args.traces)
    protocol = EvalProtocol(num_traces=args.traces, trials=args.trials)
    total_wall = total_cpu = 0.0
    episodes = settled = 0
    print(f"fleets of {args.robots} robots, {args.traces} traces x {len(protocol.budget_fracs)} budgets per trial; "
          f"{load_average()}")
    for trial in range(args.trials):
        rows, fleets, _, budgets = fleet_schedule(protocol, args.robots, env.horizon)
        keys = fleet_link_keys(fleets, trial)
        bound, wall, cpu = timed(lambda r=rows, b=budgets, k=keys: fleet_bound(env, r, b, k, plans=True))
        capacity = env.link.bytes_per_step(keys, env.horizon).sum(1)
        fits = int((bound.taken.sum(1) <= capacity).sum())
        alone = fleet_returns(env, PerRobot(AllRobotPolicy(env)), rows, budgets, keys).sum(1)
        total_wall, total_cpu = total_wall + wall, total_cpu + cpu
        episodes, settled = episodes + rows.shape[0], settled + fits
        print(f"trial {trial}: {rows.shape[0]} fleet episodes in {wall:.1f} s ({cpu:.1f} s CPU); settled at price 0: "
              f"{fits}; mean bound {float(bound.bound.mean()):.1f}, all-robot {float(alone.mean()):.1f}")
    print(f"bound and feasible plans of {episodes} fleet episodes: {total_wall:.1f} s wall, {total_cpu:.1f} s CPU "
          f"({1000 * total_cpu / episodes:.1f} ms a fleet episode; target 60 s for 2,000 of 4 robots); "
          f"settled at price 0: {settled}/{episodes}; {load_average()}")


if __name__ == "__main__":
    main()
