"""The issue's targets per scenario, from a results directory (what `offbench run` wrote).

    python benchmarks/targets.py results/full          # or reports/full's source directory

For each block (env, env options, protocol): the best learner's and the best heuristic's IQM score
with their 95% intervals over seeds, whether the intervals are separated (the learner's wholly
above), whether some heuristic beats the robot alone, and the learners' constant runs (never the
cloud, or the robot at every step). The definitions are in offbench/verdict.py.
"""

from __future__ import annotations

import argparse

import offbench
from offbench.verdict import verdict_table


def _interval(point: float, low: float, high: float) -> str:
    return "n/a" if point != point else f"{point:.3f} [{low:.3f}, {high:.3f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", help="a results directory")
    args = parser.parse_args()
    results = offbench.load_results(args.results)
    table = verdict_table(results.episodes, results.runs)
    print("| scenario | best learner (IQM [95% CI]) | best heuristic (IQM [95% CI]) | separated | "
          "a heuristic beats all-robot | constant learner runs |")
    print("| --- | --- | --- | --- | --- | --- |")
    for row in table.itertuples():
        label = row.env_id + (f" {row.env_config}" if row.env_config else "")
        learner = f"{row.best_learner} {_interval(row.learner_iqm, row.learner_iqm_low, row.learner_iqm_high)}"
        heuristic = f"{row.best_heuristic} {_interval(row.heuristic_iqm, row.heuristic_iqm_low, row.heuristic_iqm_high)}"
        print(f"| {label} | {learner} | {heuristic} | {'yes' if row.separated else 'no'} | "
              f"{'yes' if row.heuristic_beats_robot else 'no'} | {row.constant_learners or 'none'} |")


if __name__ == "__main__":
    main()
