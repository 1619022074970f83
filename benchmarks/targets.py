"""The issue's targets per scenario, from a results directory (what `offbench run` wrote).

    python benchmarks/targets.py results/full          # or reports/full's source directory

For each block (env, env options, protocol): the best learner's and the best heuristic's IQM score
with their 95% intervals over seeds, whether the intervals are separated (the learner's wholly
above), whether some heuristic beats the robot alone, and the learners' constant runs (never the
cloud, or the robot at every step). The definitions are in offbench/verdict.py.
"""

from __future__ import annotations

import argparse

import pandas as pd

import offbench
from offbench.verdict import verdict_table


def _interval(point: float, low: float, high: float) -> str:
    return "n/a" if point != point else f"{point:.3f} [{low:.3f}, {high:.3f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", help="a results directory")
    args = parser.parse_args()
    results = offbench.load_results(args.results)
    episodes, notes = _complete_blocks(results.episodes)
    if episodes.empty:
        raise SystemExit(f"targets: no block of {args.results} has both all-robot and oracle runs yet")
    table = verdict_table(episodes, results.runs)
    print("| scenario | best learner (IQM [95% CI]) | best heuristic (IQM [95% CI]) | separated | "
          "a heuristic beats all-robot | constant learner runs |")
    print("| --- | --- | --- | --- | --- | --- |")
    for row in table.itertuples():
        label = row.env_id + (f" {row.env_config}" if row.env_config else "")
        learner = f"{row.best_learner} {_interval(row.learner_iqm, row.learner_iqm_low, row.learner_iqm_high)}"
        heuristic = f"{row.best_heuristic} {_interval(row.heuristic_iqm, row.heuristic_iqm_low, row.heuristic_iqm_high)}"
        print(f"| {label} | {learner} | {heuristic} | {'yes' if row.separated else 'no'} | "
              f"{'yes' if row.heuristic_beats_robot else 'no'} | {row.constant_learners or 'none'} |")
    for note in notes:
        print(f"- {note}")


def _complete_blocks(episodes):
    """The episodes of the blocks that can be scored, and a line for each block left out or partial.

    A block without all-robot or oracle runs (a grid still running) cannot be normalised and is left
    out; a block whose policies have run on different numbers of seeds is kept and said.
    """
    keys = ["env_id", "env_config", "protocol"]
    keep, notes = [], []
    for block, frame in episodes.groupby(keys, sort=True):
        label = block[0] + (f" {block[1]}" if block[1] else "")
        missing = [ref for ref in ("all-robot", "oracle") if ref not in set(frame["algo"])]
        if missing:
            notes.append(f"{label} left out: no {' or '.join(missing)} runs yet")
            continue
        keep.append(frame)
        seeds = frame.groupby("algo")["seed"].nunique()
        fewer = seeds[seeds < seeds.max()]
        if len(fewer):
            notes.append(f"{label} is partial: " + ", ".join(f"{a} {n} of {seeds.max()} seeds" for a, n in fewer.items()))
    return (pd.concat(keep) if keep else episodes.iloc[0:0]), notes


if __name__ == "__main__":
    main()
