"""Profile one learner's training loop with cProfile and print the most expensive calls.

    python benchmarks/profile_train.py ppo-lstm --env Faces-Staged-v0 --frames 200000
    python benchmarks/profile_train.py dqn --sort tottime --top 40

Trains through the real pipeline (``run_cell``, one torch thread) on a one-episode evaluation
protocol, so nearly all of the profile is training: collection, advantages, updates and logging.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import tempfile
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("algo")
    parser.add_argument("--env", default="Faces-v0")
    parser.add_argument("--frames", type=int, default=200_000)
    parser.add_argument("--sort", default="cumulative", choices=["cumulative", "tottime"])
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--option", action="append", default=[], help="KEY=VALUE (TOML value) for the learner")
    args = parser.parse_args()

    import tomllib

    from offbench.evaluation import EvalProtocol
    from offbench.pipeline import Cell, run_cell

    options = {"frames": args.frames, "time_limit": None}
    for item in args.option:
        key, value = item.split("=", 1)
        options[key] = tomllib.loads(f"v = {value}")["v"]
    cell = Cell(args.env, args.algo, seed=0, algo_options=options,
                protocol=EvalProtocol(num_traces=1, budget_fracs=(1.0,), trials=1))
    print(f"load average before: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    with tempfile.TemporaryDirectory(prefix="profile-train-") as out:
        # CPU time, not wall time: the machine is shared, and waiting for a core is not our cost.
        profiler = cProfile.Profile(time.process_time)
        profiler.enable()
        outcome = run_cell(cell, out, resume=False)
        profiler.disable()
    if outcome.status != "ok":
        raise SystemExit(outcome.error)
    print(f"load average after: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    pstats.Stats(profiler).strip_dirs().sort_stats(args.sort).print_stats(args.top)


if __name__ == "__main__":
    main()
