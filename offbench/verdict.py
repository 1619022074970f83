"""The verdict per scenario: does the best learner beat the best heuristic, and does any learner
end on a constant policy?

Read from the same summary every leaderboard shows (:func:`offbench.scores.summary_table`), per
block (env, env options, protocol):

* **separated**: the best learner's IQM interval lies wholly above the best heuristic's (the 95%
  stratified bootstrap intervals over seeds do not overlap). "Best" is by IQM; heuristics are the
  policies that neither learn nor read the future (the oracle is a reference, not a competitor).
* **constant runs**: a learner's run is constant when, on every episode, it never asks the cloud
  (``cloud_queries == 0``) or it asks the robot at every decision (``robot_queries ==
  decisions``). That matters where some heuristic beats the robot alone (score > 0): there a
  constant policy has learned nothing the scenario rewards.

``python benchmarks/targets.py RESULTS_DIR`` prints the table.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from offbench import scores

__all__ = ["VERDICT_COLUMNS", "constant_runs", "verdict_table"]

VERDICT_COLUMNS = (
    "env_id", "env_config", "protocol",
    "best_learner", "learner_iqm", "learner_iqm_low", "learner_iqm_high",
    "best_heuristic", "heuristic_iqm", "heuristic_iqm_low", "heuristic_iqm_high",
    "separated", "heuristic_beats_robot", "constant_learners",
)


def constant_runs(episodes: pd.DataFrame) -> pd.DataFrame:
    """One row per run: ``never_cloud`` and ``always_robot`` (on every one of its episodes).

    Raises:
        ValueError: if a column it reads is missing (named).
    """
    missing = [c for c in ("run_id", "algo", "cloud_queries", "robot_queries", "decisions") if c not in episodes]
    if missing:
        raise ValueError(f"episodes table lacks column(s) {missing}: cannot tell constant policies")
    frame = episodes.assign(
        _never=episodes["cloud_queries"] == 0, _always=episodes["robot_queries"] == episodes["decisions"]
    )
    keys = [c for c in (*scores.BLOCK_KEYS, "algo", "run_id") if c in frame]
    out = frame.groupby(keys, sort=True).agg(never_cloud=("_never", "all"), always_robot=("_always", "all"))
    return out.reset_index()


def _privileged(algo: str) -> bool:
    from offbench.registry import algo_registry

    try:
        return bool(algo_registry.get(algo).privileged)
    except Exception:  # a policy whose plugin is not installed here: only the oracle's id is known
        return algo == "oracle"


def verdict_table(
    episodes: pd.DataFrame,
    runs: Mapping[str, Mapping[str, Any]] | None = None,
    *,
    seed: int = 0,
    reps: int = scores.stats.DEFAULT_REPS,
) -> pd.DataFrame:
    """One row per block: :data:`VERDICT_COLUMNS` (see the module docstring).

    Args:
        episodes: rows of episodes tables (``load_results(DIR).episodes``).
        runs: ``run_id -> run.json`` (``load_results(DIR).runs``): which runs trained a policy.
        seed: seed of the bootstrap intervals.
        reps: bootstrap resamples per interval.
    """
    summary = scores.summary_table(episodes, runs, seed=seed, reps=reps)
    constant = constant_runs(episodes)
    rows = []
    for key, block in summary.groupby(list(scores.BLOCK_KEYS), sort=True):
        learners = block[block["learned"].astype(bool)]
        heuristics = block[~block["learned"].astype(bool) & ~block["algo"].map(_privileged)]
        row: dict[str, Any] = dict(zip(scores.BLOCK_KEYS, key))
        for prefix, group in (("learner", learners), ("heuristic", heuristics)):
            ranked = group.dropna(subset=["iqm"]).sort_values(["iqm", "algo"], ascending=[False, True])
            best = ranked.iloc[0] if len(ranked) else None
            row[f"best_{prefix}"] = "" if best is None else best["algo"]
            for stat in ("iqm", "iqm_low", "iqm_high"):
                row[f"{prefix}_{stat}"] = np.nan if best is None else float(best[stat])
        row["separated"] = bool(row["learner_iqm_low"] > row["heuristic_iqm_high"])
        row["heuristic_beats_robot"] = bool((heuristics["score"] > 0).any())
        in_block = constant
        for name, value in zip(scores.BLOCK_KEYS, key):
            if name in in_block:
                in_block = in_block[in_block[name] == value]
        notes = []
        for algo in sorted(learners["algo"]):
            mine = in_block[in_block["algo"] == algo]
            never, always = int(mine["never_cloud"].sum()), int(mine["always_robot"].sum())
            if never or always:
                kinds = [f"{n} never ask the cloud" for n in [never] if n] + [f"{a} ask the robot at every step" for a in [always] if a]
                notes.append(f"{algo} ({', '.join(kinds)}, of {len(mine)} runs)")
        row["constant_learners"] = "; ".join(notes)
        rows.append(row)
    return pd.DataFrame(rows).reindex(columns=list(VERDICT_COLUMNS))
