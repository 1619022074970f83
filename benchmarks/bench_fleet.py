"""Speed of the fleet env: robot-steps per second on one core; prints the figure the notes report.

    python benchmarks/bench_fleet.py                    # 1,024 fleets of 4 (the target: >= 250,000)
    python benchmarks/bench_fleet.py --robots 2,4,8,16  # how it scales with the fleet's size

The fleets replay the test traces of ``Lidar-Shared-v0`` (its LIDAR scans, their per-step payloads)
over the ``cellular`` preset's uplink, shared by the fleet's own robots, with every robot running
``stream`` (send whenever its link is free: the busiest link, so every upload path is exercised)
through ``PerRobot``. One torch thread. Beside it, the single-robot ``Lidar-Shared-v0`` env at
the same number of robot slots, measured in the same run, as the reference.
"""

from __future__ import annotations

import argparse
from functools import partial

import torch

from timing import best_of, load_average


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fleets", type=int, default=1024)
    parser.add_argument("--robots", default="4", help="comma-separated fleet sizes")
    parser.add_argument("--steps", type=int, default=160, help="steps per timed rollout (two horizons)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)

    import offbench
    from offbench.baselines.fleet import PerRobot
    from offbench.baselines.link_policies import StreamPolicy
    from offbench.envs.fleet import FleetEnv, FleetLink

    single = offbench.make_env("Lidar-Shared-v0", split="test", num_envs=1)
    bank = single.bank
    link = FleetLink.from_spec("cellular", single.link.step_seconds)
    for robots in (int(r) for r in args.robots.split(",")):
        env = FleetEnv(bank, robots=robots, num_envs=args.fleets, link=link, seed=0)
        policy = PerRobot(StreamPolicy(env))
        env.rollout(env.horizon, policy, break_when_any_done=False)  # warm-up
        seconds = best_of(partial(env.rollout, args.steps, policy, break_when_any_done=False), args.repeats)
        rate = args.steps * args.fleets * robots / seconds
        reference = offbench.make_env("Lidar-Shared-v0", split="test", num_envs=args.fleets * robots, seed=0)
        ref_policy = StreamPolicy(reference)
        reference.rollout(reference.horizon, ref_policy, break_when_any_done=False)
        ref_seconds = best_of(partial(reference.rollout, args.steps, ref_policy, break_when_any_done=False), args.repeats)
        ref_rate = args.steps * args.fleets * robots / ref_seconds
        print(f"Lidar fleet, {args.fleets:,} fleets x {robots} robots, stream on every robot: "
              f"{rate:,.0f} robot-steps/s ({seconds:.2f} s per {args.steps} steps); "
              f"single-robot Lidar-Shared-v0 at {args.fleets * robots:,} envs, same policy: {ref_rate:,.0f} steps/s "
              f"({load_average()})")


if __name__ == "__main__":
    main()
