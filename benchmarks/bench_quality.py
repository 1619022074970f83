"""Quality benchmark of the learning algorithms: the score after the default training budget.

    python benchmarks/bench_quality.py                                   # everything (hours)
    python benchmarks/bench_quality.py --algos a2c-lstm --envs Faces-v0 --seeds 0
    python benchmarks/bench_quality.py --time-limit 120                   # shorter budget

Trains each algorithm with its default config (``algorithms/configs/<algo>.toml``: at most 10
minutes of training) on each env and seed, evaluates it on the paper's protocol, and prints per
(algorithm, env): the score (each seed's normalised mean return over its 2,000 paired episodes,
then the mean over seeds) with a 95% percentile bootstrap interval over seeds, the training frames per second, frames
and seconds, and how many runs the time limit stopped. The numbers come from
``offbench.scores.summary_table``, the aggregation every offbench leaderboard uses.
Targets: a2c-lstm >= 0.73 (the published policy), the best learned policy >= 0.90. Runs go to
``--out`` and finished ones are skipped, so an interrupted benchmark resumes.
"""

from __future__ import annotations

import argparse

from offbench.pipeline import Cell, run_grid
from offbench.results import load_results
from offbench.scores import summary_table

LEARNERS = ("a2c-lstm", "ppo", "ppo-lstm", "dqn")


def _time_limit(row) -> str:
    if row.time_limit_known == 0:
        return "unknown"
    return f"{row.time_limit_hit} of {row.runs}" + (f" ({row.runs - row.time_limit_known} unknown)" if row.time_limit_known < row.runs else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", default=",".join(LEARNERS))
    parser.add_argument("--envs", default="Faces-v0,Faces-Staged-v0")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--time-limit", type=float, help="override every algorithm's training seconds")
    parser.add_argument("--frames", type=int, help="override every algorithm's training frames")
    parser.add_argument("--out", default="results/quality")
    args = parser.parse_args()
    algos, envs = args.algos.split(","), args.envs.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    options = {k: v for k, v in (("time_limit", args.time_limit), ("frames", args.frames)) if v is not None}
    cells = [Cell(env, algo, seed=seed, algo_options=dict(options)) for env in envs for algo in algos for seed in seeds]
    cells += [Cell(env, ref, seed=0) for env in envs for ref in ("all-robot", "oracle")]
    for outcome in run_grid(cells, args.out, progress=True, on_done=lambda o: print(f"{o.cell.run_id}: {o.status} {o.error or ''}", flush=True)):
        if outcome.status == "failed":
            print(f"FAILED {outcome.cell.run_id}: {outcome.error}")
    results = load_results(args.out)
    for line in results.left_out():
        print(f"left out: {line}")
    # The one aggregation every leaderboard uses: per-run normalised mean returns, intervals over runs.
    table = summary_table(results.episodes, results.runs).set_index(["env_id", "algo"])
    print("\n| algorithm | env | score (mean over seeds) | 95% bootstrap CI | seeds | train frames/s | frames | train s | stopped by time limit |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for algo in algos:
        for env in envs:
            if (env, algo) not in table.index:
                continue
            rows = table.loc[[(env, algo)]]
            for row in rows.itertuples(index=False):
                print(f"| {algo} | {env} | {row.score:.3f} | [{row.score_low:.3f}, {row.score_high:.3f}] | {row.seeds} | "
                      f"{row.train_frames_per_s:,.0f} | {row.train_frames:,.0f} | {row.train_seconds:.0f} | {_time_limit(row)} |")


if __name__ == "__main__":
    main()
