"""Leaderboard statistics after rliable's recommendations, on ``scipy.stats.bootstrap``.

The unit of analysis is the *run*: one (env, policy, seed) cell, scored by its normalised mean
return over its evaluation episodes (:mod:`offbench.paired`). Envs (in reports: blocks, an env with its options and
evaluation protocol) are the *strata* (rliable's tasks). Point estimates are
interquartile means, means and medians over the runs of every stratum pooled together; intervals
come from a stratified bootstrap: runs are resampled with replacement within each stratum,
independently of the others, the statistic is recomputed on every resample, and the interval is the
percentile interval of those values (rliable's default method).

The resampling is :func:`scipy.stats.bootstrap`'s: every stratum is one of its samples, and a
multi-sample bootstrap resamples each sample on its own, which is exactly a stratified bootstrap.
This module adds only what scipy lacks: the interquartile mean, strata of a single run (scipy needs
two observations per sample; a single run is the same in every resample, so it is held fixed),
probability of improvement and performance profiles.

Everything here works on arrays (numpy, scipy); :mod:`offbench.paired` adds the statistics of
paired episodes on the same bootstrap, and :mod:`offbench.stat_tables` applies both to tidy pandas
tables (per-run scores by policy and env, improvement matrices, profiles per policy).

rliable itself is not a dependency: it does not install next to pandas 3. Every random function
takes a ``seed`` (an int, or a :class:`numpy.random.Generator` to draw from), so the same seed
gives the same numbers in any process.

The interquartile mean uses fractional trimming: it is the mean of the empirical distribution
restricted to its 25th-75th percentile range. It equals ``scipy.stats.trim_mean(x, 0.25)`` (what
rliable computes) when the number of values is a multiple of 4, and unlike ``trim_mean`` it does
not fall back to the plain mean for fewer than 4 runs, which a 3-seed benchmark would otherwise
always hit.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.stats

__all__ = [
    "Interval",
    "AGGREGATES",
    "DEFAULT_REPS",
    "interquartile_mean",
    "bootstrap_samples",
    "percentile_interval",
    "interval_estimate",
    "resampled_interval",
    "aggregate_estimates",
    "probability_of_improvement",
    "probability_of_improvement_interval",
    "profile_band",
    "derive_rng",
]

#: Bootstrap resamples when the caller does not say (rliable's examples use 2,000 and up).
DEFAULT_REPS = 2000
#: Resampled values held in memory at once; larger bootstraps run in batches of resamples.
_CHUNK_ELEMENTS = 4_000_000

SeedLike = int | np.random.Generator
Statistic = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Interval:
    """A point estimate with a confidence interval.

    Attributes:
        point: the statistic on the data.
        low: lower end of the interval.
        high: upper end of the interval.
    """

    point: float
    low: float
    high: float

    @property
    def width(self) -> float:
        """``high - low``."""
        return self.high - self.low


# --------------------------------------------------------------------------- helpers
def derive_rng(seed: SeedLike, *names: object) -> np.random.Generator:
    """A generator for one named computation, derived from ``seed``.

    With an int seed, the stream depends only on ``(seed, *names)``, so adding a policy to a
    results directory does not change the intervals of the others. A Generator is used as is.

    Args:
        seed: an int seed or a Generator.
        *names: what the numbers are for (env, policy, ...); hashed with CRC-32, which is stable
            across processes (unlike ``hash``).

    Returns:
        A numpy Generator.
    """
    if isinstance(seed, np.random.Generator):
        return seed
    keys = [zlib.crc32(str(name).encode()) for name in names]
    return np.random.default_rng([int(seed), *keys])


def _as_strata(values: np.ndarray | Sequence) -> list[np.ndarray]:
    """Strata as a list of 1-D float arrays.

    A 1-D array is one stratum; a 2-D array is rliable's ``runs x tasks`` matrix (one stratum per
    column); a sequence of 1-D arrays is ragged strata (different numbers of runs per env).
    """
    if isinstance(values, (list, tuple)) and len(values) and not np.isscalar(values[0]):
        strata = [np.asarray(s, dtype=float).reshape(-1) for s in values]
    else:
        array = np.asarray(values, dtype=float)
        if array.ndim == 1:
            strata = [array]
        elif array.ndim == 2:
            strata = [array[:, j] for j in range(array.shape[1])]
        else:
            raise ValueError(f"scores must be 1-D or 2-D (runs x strata), got shape {array.shape}")
    if not strata or any(s.size == 0 for s in strata):
        raise ValueError("every stratum needs at least one value")
    if any(not np.isfinite(s).all() for s in strata):
        raise ValueError("scores must be finite (drop NaN runs before computing statistics)")
    return strata


def _check_reps(reps: int, confidence: float) -> None:
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")


def _hold_fixed(samples: list[np.ndarray], statistic: Callable[..., np.ndarray]) -> tuple[list[np.ndarray], Callable[..., np.ndarray]]:
    """The samples scipy can resample, and the statistic with the single-value samples put back.

    A sample with one observation (a stratum of one run) is the same in every resample; scipy
    refuses it, so it is left out of the resampling and broadcast back beside the resampled ones.
    """
    moving = [s for s in samples if s.shape[-1] > 1]

    def with_fixed(*resampled: np.ndarray, axis: int = -1) -> np.ndarray:
        like = resampled[0]
        it = iter(resampled)
        args = []
        for sample in samples:
            if sample.shape[-1] > 1:
                args.append(next(it))
                continue
            # (..., 1) against resamples (..., k, n): add the resample axes, then broadcast.
            extra = like.ndim - sample.ndim
            shaped = sample.reshape(sample.shape[:-1] + (1,) * extra + (1,))
            args.append(np.broadcast_to(shaped, like.shape[:-1] + (1,)))
        return statistic(*args)

    return moving, with_fixed


def _bootstrap(
    samples: list[np.ndarray],
    statistic: Callable[..., np.ndarray],
    *,
    reps: int,
    confidence: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stratified percentile bootstrap through :func:`scipy.stats.bootstrap`.

    Args:
        samples: arrays with observations along the last axis; each is resampled on its own.
        statistic: ``statistic(*samples)`` reduces the last axis of each (leading axes broadcast).
        reps: resamples.
        confidence: interval coverage.
        rng: the generator every resample draws from.

    Returns:
        ``(distribution, low, high)``: the statistic on each resample (resamples first) and the
        percentile interval.
    """
    _check_reps(reps, confidence)
    moving, wrapped = _hold_fixed(samples, statistic)
    if not moving:
        value = np.asarray(statistic(*samples), dtype=float)
        return np.broadcast_to(value, (reps, *value.shape)).copy(), value, value
    width = sum(s.size for s in moving)
    result = scipy.stats.bootstrap(
        moving, wrapped, n_resamples=reps, batch=max(1, _CHUNK_ELEMENTS // width), vectorized=True,
        axis=-1, confidence_level=confidence, method="percentile", rng=rng,
    )
    distribution = np.moveaxis(np.asarray(result.bootstrap_distribution, dtype=float), -1, 0)
    return distribution, np.asarray(result.confidence_interval.low), np.asarray(result.confidence_interval.high)


def _concatenated(statistic: Statistic) -> Callable[..., np.ndarray]:
    """A statistic of strata side by side (what the pooled aggregates are) as a multi-sample one."""
    return lambda *strata, axis=-1: statistic(np.concatenate(strata, axis=-1))


# -------------------------------------------------------------------- point estimates
def _iqm_weights(n: int) -> np.ndarray:
    """Weight of each sorted value in the interquartile mean of ``n`` values (they sum to 1)."""
    edges = np.arange(n + 1) / n
    # Each sorted value holds probability mass [i/n, (i+1)/n); keep its overlap with [1/4, 3/4].
    overlap = np.clip(np.minimum(edges[1:], 0.75) - np.maximum(edges[:-1], 0.25), 0.0, None)
    return overlap / 0.5


def _iqm_last_axis(values: np.ndarray) -> np.ndarray:
    return np.sort(values, axis=-1) @ _iqm_weights(values.shape[-1])


def interquartile_mean(values: np.ndarray | Sequence[float], axis: int | None = None) -> np.ndarray | float:
    """The interquartile mean: the mean of the middle 50% of the values.

    Values are trimmed fractionally (a value straddling a quartile counts for the part inside),
    so IQM([1..8]) = mean(3, 4, 5, 6) = 4.5 and IQM([1, 2, 10]) = (1 + 4*2 + 10) / 6.

    Args:
        values: finite numbers.
        axis: axis to reduce; ``None`` pools every value (rliable's aggregate IQM).

    Returns:
        A float for ``axis=None``, else an array without that axis.

    Raises:
        ValueError: for no values or non-finite values.
    """
    array = np.asarray(values, dtype=float)
    if axis is None:
        array = array.reshape(-1)
        axis = 0
    if array.shape[axis] == 0:
        raise ValueError("the interquartile mean of no values is undefined")
    if not np.isfinite(array).all():
        raise ValueError("the interquartile mean needs finite values")
    result = _iqm_last_axis(np.moveaxis(array, axis, -1))
    return float(result) if np.ndim(result) == 0 else result


#: Aggregate statistics over pooled runs, each mapping ``(..., n)`` to ``(...)``.
AGGREGATES: dict[str, Statistic] = {
    "iqm": _iqm_last_axis,
    "mean": lambda x: np.mean(x, axis=-1),
    "median": lambda x: np.median(x, axis=-1),
}


# --------------------------------------------------------------- stratified bootstrap
def bootstrap_samples(
    strata: np.ndarray | Sequence,
    statistic: Statistic,
    *,
    reps: int = DEFAULT_REPS,
    seed: SeedLike = 0,
) -> np.ndarray:
    """The statistic on ``reps`` stratified bootstrap resamples.

    Every resample draws, within each stratum, as many values as it has, with replacement, and
    joins the strata side by side (stratum order kept), so the statistic sees ``(k, N)`` arrays of
    ``k`` resamples of all ``N`` values.

    Args:
        strata: a 1-D array (one stratum), a ``runs x strata`` matrix, or a list of 1-D arrays.
        statistic: maps a ``(k, N)`` array to ``(k,)``, row by row.
        reps: number of resamples.
        seed: int seed or Generator.

    Returns:
        The statistic of each resample, shape ``(reps,)``.
    """
    groups = _as_strata(strata)
    distribution, _, _ = _bootstrap(
        groups, _concatenated(statistic), reps=reps, confidence=0.95, rng=derive_rng(seed, "bootstrap")
    )
    return distribution


def percentile_interval(samples: np.ndarray, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """The percentile interval of bootstrap samples along their first axis.

    Args:
        samples: ``(reps, ...)`` bootstrap values.
        confidence: coverage in (0, 1).

    Returns:
        ``(low, high)``, each shaped like one sample.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(samples, [tail, 1.0 - tail], axis=0)
    return low, high


def _interval(point: float, low: float, high: float) -> Interval:
    # Rounding in the quantiles can put a zero-width interval a hair off its point.
    return Interval(float(point), float(min(low, point)), float(max(high, point)))


def interval_estimate(
    strata: np.ndarray | Sequence,
    statistic: Statistic,
    *,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: SeedLike = 0,
) -> Interval:
    """A scalar statistic with its stratified bootstrap percentile interval.

    Args:
        strata: see :func:`bootstrap_samples`.
        statistic: maps a ``(k, N)`` array to ``(k,)`` (e.g. a value of :data:`AGGREGATES`).
        reps: bootstrap resamples.
        confidence: interval coverage.
        seed: int seed or Generator.

    Returns:
        The point estimate on the data and the interval.
    """
    groups = _as_strata(strata)
    point = float(np.asarray(statistic(np.concatenate(groups)[None, :]))[0])
    _, low, high = _bootstrap(
        groups, _concatenated(statistic), reps=reps, confidence=confidence, rng=derive_rng(seed, "bootstrap")
    )
    return _interval(point, low, high)


def resampled_interval(
    samples: Sequence[np.ndarray],
    statistic: Callable[..., np.ndarray],
    point: float,
    *,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: SeedLike = 0,
) -> Interval:
    """``point`` with the percentile interval of a multi-sample statistic over stratified resamples.

    Args:
        samples: 1-D arrays, each resampled on its own (a stratum; one value is held fixed).
        statistic: ``statistic(*resampled)`` reduces the last axis of each (leading axes broadcast).
        point: the statistic on the data.
        reps: bootstrap resamples.
        confidence: interval coverage.
        seed: int seed or Generator.

    Returns:
        The point with its interval.
    """
    samples = [np.asarray(s, dtype=float).reshape(-1) for s in samples]
    _, low, high = _bootstrap(samples, statistic, reps=reps, confidence=confidence, rng=derive_rng(seed, "resampled"))
    return _interval(point, low, high)


def aggregate_estimates(
    scores: np.ndarray | Sequence,
    *,
    metrics: Sequence[str] = ("iqm", "mean", "median"),
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: SeedLike = 0,
) -> dict[str, Interval]:
    """IQM, mean and median of per-run scores, each with a stratified bootstrap interval.

    Args:
        scores: per-run scores: a 1-D array (one env), a ``runs x envs`` matrix, or a list of
            1-D arrays (ragged: envs with different numbers of runs).
        metrics: names from :data:`AGGREGATES`.
        reps: bootstrap resamples.
        confidence: interval coverage.
        seed: int seed or Generator; each metric draws its own stream from it.

    Returns:
        ``{metric: Interval}``.
    """
    unknown = sorted(set(metrics) - set(AGGREGATES))
    if unknown:
        raise ValueError(f"unknown metric(s) {', '.join(unknown)}; known: {', '.join(AGGREGATES)}")
    strata = _as_strata(scores)
    return {
        name: interval_estimate(
            strata, AGGREGATES[name], reps=reps, confidence=confidence, seed=derive_rng(seed, name)
        )
        for name in metrics
    }


# ---------------------------------------------------------- probability of improvement
def _wins(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) over every (x_i, y_j) pair along the last axes, ties counting 1/2."""
    a, b = x[..., :, None], y[..., None, :]
    return ((a > b) + 0.5 * (a == b)).mean(axis=(-2, -1))


def _check_pairs(xs: list[np.ndarray], ys: list[np.ndarray], paired: bool) -> None:
    if len(xs) != len(ys):
        raise ValueError(f"X has {len(xs)} strata and Y has {len(ys)}; they must match")
    if paired and any(a.size != b.size for a, b in zip(xs, ys)):
        raise ValueError("paired comparison needs as many runs of X as of Y in every stratum")


def _pair_wins(xs: list[np.ndarray], ys: list[np.ndarray]) -> list[np.ndarray]:
    """Per stratum, each (x_i, y_i) pair's outcome: 1 if x_i wins, 1/2 for a tie, else 0."""
    return [(a > b) + 0.5 * (a == b) for a, b in zip(xs, ys)]


def probability_of_improvement(
    x: np.ndarray | Sequence, y: np.ndarray | Sequence, *, paired: bool = False
) -> float:
    """P(X > Y): the chance a run of X scores higher than a run of Y, averaged over strata.

    Unpaired (rliable's definition), within a stratum it is the Mann-Whitney U statistic over
    ``n * m``: the fraction of all (x_i, y_j) pairs with x_i > y_j, ties counting one half. Paired
    compares run i of X with run i of Y only. Either way ``P(X > Y) + P(Y > X) = 1``.

    Args:
        x: X's per-run scores (1-D, a ``runs x strata`` matrix, or a list of 1-D arrays).
        y: Y's, in the same strata order.
        paired: compare runs position by position (needs equal run counts).

    Returns:
        A probability in [0, 1].
    """
    xs, ys = _as_strata(x), _as_strata(y)
    _check_pairs(xs, ys, paired)
    if paired:
        return float(np.mean([w.mean() for w in _pair_wins(xs, ys)]))
    return float(np.mean([_wins(a, b) for a, b in zip(xs, ys)]))


def probability_of_improvement_interval(
    x: np.ndarray | Sequence,
    y: np.ndarray | Sequence,
    *,
    paired: bool = False,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: SeedLike = 0,
) -> Interval:
    """P(X > Y) (see :func:`probability_of_improvement`) with a stratified bootstrap interval.

    Args:
        x: X's per-run scores.
        y: Y's per-run scores, in the same strata order.
        paired: resample (x_i, y_i) pairs together instead of X's and Y's runs independently.
        reps: bootstrap resamples.
        confidence: interval coverage.
        seed: int seed or Generator.

    Returns:
        The probability and its interval.
    """
    xs, ys = _as_strata(x), _as_strata(y)
    _check_pairs(xs, ys, paired)
    point = probability_of_improvement(xs, ys, paired=paired)
    rng = derive_rng(seed, "poi")
    if paired:
        # A pair's outcome is one observation: resampling pairs is resampling their outcomes.
        samples = _pair_wins(xs, ys)

        def statistic(*wins: np.ndarray, axis: int = -1) -> np.ndarray:
            return np.mean([w.mean(axis=-1) for w in wins], axis=0)
    else:
        # X's and Y's runs of every stratum are separate samples, each resampled on its own.
        samples = [s for pair in zip(xs, ys) for s in pair]

        def statistic(*parts: np.ndarray, axis: int = -1) -> np.ndarray:
            return np.mean([_wins(parts[i], parts[i + 1]) for i in range(0, len(parts), 2)], axis=0)

    _, low, high = _bootstrap(samples, statistic, reps=reps, confidence=confidence, rng=rng)
    return _interval(point, low, high)


# ------------------------------------------------------------------ performance profiles
def _fractions_above(strata: Sequence, taus: np.ndarray) -> list[np.ndarray]:
    """Per stratum, a ``(taus, runs)`` array: the fraction of each run's values above each tau."""
    if not len(strata):
        raise ValueError("a performance profile needs at least one stratum")
    out = []
    for stratum in strata:
        runs = [np.atleast_1d(np.asarray(r, dtype=float)) for r in stratum]
        if not runs or any(r.size == 0 for r in runs):
            raise ValueError("every stratum and every run of a profile needs at least one value")
        if any(not np.isfinite(r).all() for r in runs):
            raise ValueError("profile values must be finite")
        out.append(np.stack([(r[:, None] > taus[None, :]).mean(axis=0) for r in runs], axis=-1))
    return out


def profile_band(
    strata: Sequence,
    taus: np.ndarray | Sequence[float],
    *,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: SeedLike = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fraction of scores above each threshold tau, with a stratified bootstrap band.

    A stratum is a sequence of runs; a run is either one number (its score: a *run-score*
    profile, the fraction of runs above tau) or an array of its episodes' scores (an
    *episode-score* profile: each run counts the fraction of its episodes above tau). Runs are
    resampled within each stratum (a run's whole curve at once), and strata are averaged with
    equal weight, as rliable does.

    Args:
        strata: e.g. ``[[0.2, 0.5, 0.9]]`` (one env, three runs) or ``[[ep_scores_seed0, ...]]``.
        taus: thresholds.
        reps: bootstrap resamples.
        confidence: band coverage.
        seed: int seed or Generator.

    Returns:
        ``(point, low, high)``, one value per tau each.
    """
    taus = np.asarray(taus, dtype=float).reshape(-1)
    fractions = _fractions_above(strata, taus)

    def statistic(*parts: np.ndarray, axis: int = -1) -> np.ndarray:
        return np.mean([f.mean(axis=-1) for f in parts], axis=0)

    point = statistic(*fractions)
    _, low, high = _bootstrap(fractions, statistic, reps=reps, confidence=confidence, rng=derive_rng(seed, "profile"))
    return point, np.minimum(low, point), np.maximum(high, point)
