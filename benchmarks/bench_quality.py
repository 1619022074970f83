"""Quality benchmark of the learning algorithms: normalised score after the default training budget.

    python benchmarks/bench_quality.py                                   # everything (hours)
    python benchmarks/bench_quality.py --algos a2c-lstm --envs Faces-v0 --seeds 0
    python benchmarks/bench_quality.py --time-limit 120                   # shorter budget

Trains each algorithm with its default config (``algorithms/configs/<algo>.toml``: at most 10
minutes of training) on each env and seed, evaluates it on the paper's protocol, and prints per
(algorithm, env): the normalised score (mean over the 2,000 paired episodes of each seed, then over
seeds) with a 95% percentile bootstrap interval over seeds, and the training frames per second.
Targets: a2c-lstm >= 0.73 (the published policy), the best learned policy >= 0.90. Runs go to
``--out`` and finished ones are skipped, so an interrupted benchmark resumes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from offbench.pipeline import Cell, run_grid
from offbench.results import load_episodes, read_run
from offbench.scores import add_normalized_score

LEARNERS = ("a2c-lstm", "ppo", "ppo-lstm", "dqn")


def bootstrap_interval(values: np.ndarray, *, seed: int = 0, samples: int = 10_000) -> tuple[float, float]:
    """95% percentile bootstrap interval of the mean of ``values`` (degenerate for one value)."""
    rng = np.random.default_rng(seed)
    draws = rng.choice(values, size=(samples, len(values)), replace=True).mean(axis=1)
    return float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5))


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
    episodes = add_normalized_score(load_episodes(args.out)[0])
    print("\n| algorithm | env | score (mean over seeds) | 95% bootstrap CI | seeds | train frames/s | frames | train s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for algo in algos:
        for env in envs:
            part = episodes[(episodes.algo == algo) & (episodes.env_id == env)]
            if part.empty:
                continue
            per_seed = part.groupby("seed")["score"].mean().to_numpy()
            low, high = bootstrap_interval(per_seed)
            trains = [read_run(Path(args.out) / run_id)["train"] for run_id in part["run_id"].unique()]
            fps = np.mean([t["frames_per_s"] for t in trains])
            frames = np.mean([t["frames"] for t in trains])
            seconds = np.mean([t["seconds"] for t in trains])
            print(f"| {algo} | {env} | {per_seed.mean():.3f} | [{low:.3f}, {high:.3f}] | {len(per_seed)} | {fps:,.0f} | {frames:,.0f} | {seconds:.0f} |")


if __name__ == "__main__":
    main()
