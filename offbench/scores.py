"""The headline metric: the normalised score, paired episode by episode.

``score = (R - R_all_robot) / (R_oracle - R_all_robot)`` on the same episode (env, env options,
trace, budget fraction, trial): 0 = no better than the robot alone, 1 = the hindsight optimum.
Episodes where the oracle does no better than all-robot (a zero denominator) carry no information
about a policy and get a NaN score; the summary says how many were scored.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

__all__ = ["REFERENCE_ALGOS", "PAIR_KEYS", "add_normalized_score", "summary_table"]

#: The two policies every score is normalised by.
REFERENCE_ALGOS = ("all-robot", "oracle")
#: Columns that identify one episode across policies.
PAIR_KEYS = ["env_id", "env_config", "trace_id", "budget_frac", "trial"]

_EPS = 1e-9


def add_normalized_score(episodes: pd.DataFrame) -> pd.DataFrame:
    """A copy of the episodes table with a ``score`` column.

    Raises:
        ValueError: if all-robot or oracle episodes are missing for an env that has other policies.
    """
    frame = episodes.copy()
    if "env_config" not in frame:
        frame["env_config"] = ""
    refs = {}
    for algo in REFERENCE_ALGOS:
        ref = frame[frame["algo"] == algo]
        if ref.empty:
            raise ValueError(
                f"no {algo} episodes: the normalised score needs both {' and '.join(REFERENCE_ALGOS)} "
                "on the same episodes"
            )
        # Both references are deterministic, so seeds agree; the mean just collapses them.
        refs[algo] = ref.groupby(PAIR_KEYS, dropna=False)["return"].mean().rename(f"R_{algo}")
    joined = frame.join(refs["all-robot"], on=PAIR_KEYS).join(refs["oracle"], on=PAIR_KEYS)
    missing = joined["R_all-robot"].isna() | joined["R_oracle"].isna()
    if missing.any():
        envs = sorted(set(joined.loc[missing, "env_id"]))
        raise ValueError(f"all-robot and oracle episodes are missing for {', '.join(envs)}")
    denominator = joined["R_oracle"] - joined["R_all-robot"]
    score = (joined["return"] - joined["R_all-robot"]) / denominator.where(denominator > _EPS)
    frame["score"] = score.to_numpy()
    return frame


def summary_table(episodes: pd.DataFrame) -> pd.DataFrame:
    """One row per (env, env options, policy): returns, normalised score, cloud queries, accuracy."""
    frame = add_normalized_score(episodes)
    grouped = frame.groupby(["env_id", "env_config", "algo"], dropna=False, sort=True)
    table = grouped.agg(
        seeds=("seed", "nunique"),
        episodes=("return", "size"),
        mean_return=("return", "mean"),
        median_return=("return", "median"),
        score=("score", "mean"),
        scored=("score", lambda s: int(np.isfinite(s).sum())),
        cloud_queries=("cloud_queries", "mean"),
        accuracy=("accuracy", "mean"),
    ).reset_index()
    return table.sort_values(["env_id", "env_config", "score"], ascending=[True, True, False], kind="stable")
