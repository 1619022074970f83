"""The statistics of :mod:`offbench.stats` over tidy tables: one row per run or per episode.

:mod:`offbench.stats` holds the statistics on arrays (the interquartile mean, the stratified
bootstrap, probability of improvement over runs, performance profiles) and :mod:`offbench.paired`
those of paired episodes (the normalised mean return, probability of improvement on paired
episodes); this module groups a pandas table into the arrays they take (runs by group and stratum,
episodes by their pairing keys) and puts the results back into tables, for :mod:`offbench.scores`
and the report.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from offbench.paired import episode_improvement_interval, normalize
from offbench.stats import (
    DEFAULT_REPS,
    SeedLike,
    aggregate_estimates,
    derive_rng,
    probability_of_improvement_interval,
    profile_band,
)

__all__ = [
    "run_scores",
    "normalized_run_scores",
    "episode_improvement_matrix",
    "aggregate_table",
    "improvement_matrix",
    "performance_profile",
    "performance_profiles",
]


def run_scores(
    episodes: pd.DataFrame,
    *,
    value: str = "score",
    run: str = "run_id",
    keep: Sequence[str] = ("env", "algo", "seed"),
) -> pd.DataFrame:
    """One row per run: the mean of ``value`` over the run's episodes.

    Episodes whose value is NaN (a normalised score with a zero denominator) are left out of their
    run's mean; a run with no finite value at all is dropped.

    Args:
        episodes: a tidy episodes table.
        value: the column to average.
        run: the column naming the run.
        keep: columns constant within a run to carry along (those present are kept).

    Returns:
        Columns ``run``, the ``keep`` columns present, ``value`` and ``episodes`` (scored count).
    """
    if run not in episodes or value not in episodes:
        raise ValueError(f"run_scores needs columns {run!r} and {value!r}")
    keys = [run, *[k for k in keep if k in episodes and k != run]]
    finite = episodes[np.isfinite(episodes[value].to_numpy(dtype=float))]
    grouped = finite.groupby(keys, sort=True, dropna=False)[value]
    table = grouped.agg(["mean", "size"]).reset_index()
    return table.rename(columns={"mean": value, "size": "episodes"})


def normalized_run_scores(
    episodes: pd.DataFrame,
    *,
    value: str = "return",
    low: str = "robot_return",
    high: str = "oracle_return",
    run: str = "run_id",
    keep: Sequence[str] = ("env", "algo", "seed"),
) -> pd.DataFrame:
    """One row per run: its normalised mean return over its paired episodes.

    ``score = (mean value - mean low) / (mean high - mean low)`` over the run's episodes
    (:func:`offbench.paired.normalize`; NaN when the mean gain of ``high`` is at most
    :data:`offbench.paired.MIN_GAIN`).

    Args:
        episodes: a tidy episodes table with each episode's paired ``low`` and ``high`` returns.
        value: the return column.
        low: the paired return of the lower reference (all-robot).
        high: the paired return of the upper reference (the oracle).
        run: the column naming the run.
        keep: columns constant within a run to carry along (those present are kept).

    Returns:
        Columns ``run``, the ``keep`` columns present, ``score``, ``mean_<value>``, ``mean_<low>``,
        ``mean_<high>`` (the three means) and ``episodes``.
    """
    missing = [c for c in (run, value, low, high) if c not in episodes]
    if missing:
        raise ValueError(f"normalized_run_scores needs column(s) {', '.join(map(repr, missing))}")
    keys = [run, *[k for k in keep if k in episodes and k != run]]
    grouped = episodes.groupby(keys, sort=True, dropna=False)
    table = grouped[[value, low, high]].mean().rename(columns={c: f"mean_{c}" for c in (value, low, high)})
    table.insert(0, "score", normalize(table[f"mean_{value}"], table[f"mean_{low}"], table[f"mean_{high}"]))
    table["episodes"] = grouped.size()
    return table.reset_index()


def _strata_of(runs: pd.DataFrame, stratum: str, value: str) -> list[np.ndarray]:
    return [g[value].to_numpy(dtype=float) for _, g in runs.groupby(stratum, sort=True)]


def aggregate_table(
    runs: pd.DataFrame,
    *,
    by: str | Sequence[str] = "algo",
    stratum: str = "env",
    value: str = "score",
    metrics: Sequence[str] = ("iqm", "mean", "median"),
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: int = 0,
) -> pd.DataFrame:
    """IQM, mean and median with intervals per group (policy), stratified by env.

    Args:
        runs: one row per run (see :func:`run_scores`).
        by: the column(s) of groups to compare.
        stratum: the column of strata (resampling happens within each).
        value: the per-run score column.
        metrics: names from :data:`AGGREGATES`.
        reps: bootstrap resamples.
        confidence: interval coverage.
        seed: int seed; each group's stream derives from ``(seed, group)``.

    Returns:
        One row per group: the ``by`` column(s), ``runs``, ``strata``, and per metric its point
        estimate and ``<metric>_low``, ``<metric>_high``.
    """
    keys = [by] if isinstance(by, str) else list(by)
    rows = []
    for group, frame in runs.groupby(keys, sort=True):
        names = group if isinstance(group, tuple) else (group,)
        estimates = aggregate_estimates(
            _strata_of(frame, stratum, value), metrics=metrics, reps=reps, confidence=confidence,
            seed=derive_rng(seed, *keys, *names),
        )
        row = {**dict(zip(keys, names)), "runs": len(frame), "strata": frame[stratum].nunique()}
        for name, est in estimates.items():
            row.update({name: est.point, f"{name}_low": est.low, f"{name}_high": est.high})
        rows.append(row)
    columns = [*keys, "runs", "strata", *[f"{m}{s}" for m in metrics for s in ("", "_low", "_high")]]
    return pd.DataFrame(rows, columns=columns)


def improvement_matrix(
    runs: pd.DataFrame,
    *,
    by: str = "algo",
    stratum: str = "env",
    value: str = "score",
    order: Sequence[str] | None = None,
    paired: bool = False,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: int = 0,
) -> pd.DataFrame:
    """P(X > Y) with intervals for every ordered pair of groups (policies).

    Only strata where both groups have runs count for a pair. When ``paired``, runs are matched
    by their order within each stratum (sort ``runs`` by seed first).

    Args:
        runs: one row per run.
        by: the column of groups.
        stratum: the column of strata.
        value: the per-run score column.
        order: groups to compare, in this order (default: sorted).
        paired: see :func:`probability_of_improvement`.
        reps: bootstrap resamples.
        confidence: interval coverage.
        seed: int seed; each pair's stream derives from ``(seed, x, y)``.

    Returns:
        Long form: ``x``, ``y``, ``point``, ``low``, ``high``, ``strata`` (X != Y only).
    """
    groups = list(order) if order is not None else sorted(runs[by].unique())
    per_group = {g: dict(tuple(runs[runs[by] == g].groupby(stratum, sort=True))) for g in groups}
    rows = []
    for gx in groups:
        for gy in groups:
            if gx == gy:
                continue
            shared = sorted(set(per_group[gx]) & set(per_group[gy]))
            if not shared:
                continue
            xs = [per_group[gx][s][value].to_numpy(dtype=float) for s in shared]
            ys = [per_group[gy][s][value].to_numpy(dtype=float) for s in shared]
            est = probability_of_improvement_interval(
                xs, ys, paired=paired, reps=reps, confidence=confidence, seed=derive_rng(seed, gx, gy)
            )
            rows.append({"x": gx, "y": gy, "point": est.point, "low": est.low, "high": est.high,
                         "strata": len(shared)})
    return pd.DataFrame(rows, columns=["x", "y", "point", "low", "high", "strata"])


def episode_improvement_matrix(
    episodes: pd.DataFrame,
    *,
    by: str = "algo",
    pair: Sequence[str] = ("trace_id", "budget_frac", "trial"),
    run: str = "run_id",
    value: str = "return",
    order: Sequence[str] | None = None,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: int = 0,
) -> pd.DataFrame:
    """P(X > Y) on paired episodes, with intervals, for every ordered pair of groups (policies).

    Episodes pair by the ``pair`` columns (so pass one block's episodes); every run of X meets
    every run of Y on every episode both played (:func:`offbench.paired.episode_improvement`).
    Each unordered pair is estimated once: ``P(Y > X) = 1 - P(X > Y)``, its interval mirrored.

    Args:
        episodes: one block's episodes.
        by: the column of groups.
        pair: the columns that identify one episode across groups.
        run: the column naming runs (resampled, with the episodes).
        value: the return column.
        order: groups to compare, in this order (default: sorted).
        reps: bootstrap resamples.
        confidence: interval coverage.
        seed: int seed; each pair's stream derives from ``(seed, x, y)``.

    Returns:
        Long form: ``x``, ``y``, ``point``, ``low``, ``high``, ``episodes`` (paired episodes), X != Y only.
    """
    groups = list(order) if order is not None else sorted(episodes[by].unique())
    wide = {
        g: episodes[episodes[by] == g].pivot_table(index=list(pair), columns=run, values=value, aggfunc="mean")
        for g in groups
    }
    rows = []
    for i, gx in enumerate(groups):
        for gy in groups[i + 1:]:
            both = wide[gx].join(wide[gy], how="inner", lsuffix="_x", rsuffix="_y").dropna()
            if both.empty:
                continue
            split = wide[gx].shape[1]
            est = episode_improvement_interval(both.iloc[:, :split].to_numpy(), both.iloc[:, split:].to_numpy(),
                                               reps=reps, confidence=confidence, seed=derive_rng(seed, gx, gy))
            rows.append({"x": gx, "y": gy, "point": est.point, "low": est.low, "high": est.high, "episodes": len(both)})
            rows.append({"x": gy, "y": gx, "point": 1.0 - est.point, "low": 1.0 - est.high, "high": 1.0 - est.low,
                         "episodes": len(both)})
    return pd.DataFrame(rows, columns=["x", "y", "point", "low", "high", "episodes"])


def performance_profile(
    strata: Sequence,
    taus: np.ndarray | Sequence[float],
    *,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: SeedLike = 0,
) -> pd.DataFrame:
    """:func:`offbench.stats.profile_band` as a table: one row per tau, ``tau``, ``point``,
    ``low``, ``high`` (see there for ``strata``)."""
    taus = np.asarray(taus, dtype=float).reshape(-1)
    point, low, high = profile_band(strata, taus, reps=reps, confidence=confidence, seed=seed)
    return pd.DataFrame({"tau": taus, "point": point, "low": low, "high": high})


def performance_profiles(
    episodes: pd.DataFrame,
    taus: np.ndarray | Sequence[float],
    *,
    by: str = "algo",
    stratum: str = "env",
    run: str = "run_id",
    value: str = "score",
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: int = 0,
) -> pd.DataFrame:
    """Performance profiles of an episode value per group, from a tidy episodes table (offbench's
    report draws them of per-episode normalised returns).

    NaN values (episodes where the value is undefined) are left out.

    Args:
        episodes: one row per episode.
        taus: thresholds.
        by: the column of groups (one profile each).
        stratum: the column of strata.
        run: the column naming runs (the resampled unit).
        value: the episode score column.
        reps: bootstrap resamples.
        confidence: band coverage.
        seed: int seed; each group's stream derives from ``(seed, group)``.

    Returns:
        Long form: ``by``, ``tau``, ``point``, ``low``, ``high``.
    """
    finite = episodes[np.isfinite(episodes[value].to_numpy(dtype=float))]
    parts = []
    for group, frame in finite.groupby(by, sort=True):
        strata = [
            [r[value].to_numpy(dtype=float) for _, r in s.groupby(run, sort=True)]
            for _, s in frame.groupby(stratum, sort=True)
        ]
        profile = performance_profile(strata, taus, reps=reps, confidence=confidence, seed=derive_rng(seed, by, group))
        profile.insert(0, by, group)
        parts.append(profile)
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=[by, "tau", "point", "low", "high"])
