"""Statistics of paired episodes: the normalised mean return and probability of improvement.

Every policy of a block plays the same episodes (trace, budget fraction, trial), so episodes pair
across policies. Two statistics use that pairing:

- the **normalised mean return** ``(mean R - mean R_low) / (mean R_high - mean R_low)`` over paired
  episodes (offbench's score: ``low`` is all-robot, ``high`` the oracle): the fraction of the
  oracle's gain in mean return that a policy captures. It is an increasing affine function of the
  mean return, so it orders policies exactly as their mean returns do. The mean of per-episode
  ratios does not: it weighs an episode where the oracle gains little as much as one where it
  gains a lot, and a policy with a better mean return than all-robot can score below 0 there.
  When ``mean R_high - mean R_low`` is at most :data:`MIN_GAIN` the oracle gains nothing to
  normalise by, and the value is undefined (NaN);
- **probability of improvement on paired episodes**: the chance that X's return beats Y's on the
  same episode, ties counting one half, over every pair of an X run and a Y run.

Their intervals come from :func:`offbench.stats.resampled_interval` (``scipy.stats.bootstrap``):
what is resampled is the *index* of an episode or a run, so an episode's paired values move
together. Everything here works on arrays; :mod:`offbench.stat_tables` applies it to tables.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from offbench.stats import DEFAULT_REPS, Interval, SeedLike, resampled_interval

__all__ = [
    "MIN_GAIN",
    "normalize",
    "normalized_mean",
    "normalized_mean_interval",
    "episode_improvement",
    "episode_improvement_interval",
]

#: The oracle's mean gain over all-robot (reward units) at or below which a score is undefined.
MIN_GAIN = 1e-9


def normalize(value, low, high):
    """``(value - low) / (high - low)`` elementwise; NaN where ``high - low <= MIN_GAIN``.

    Args:
        value: a policy's (mean) return(s).
        low: the all-robot (mean) return(s), paired with ``value``.
        high: the oracle (mean) return(s), paired with ``value``.

    Returns:
        A float for scalars, else an array.
    """
    value, low, high = (np.asarray(v, dtype=float) for v in (value, low, high))
    gain = high - low
    with np.errstate(divide="ignore", invalid="ignore"):
        result = np.where(gain > MIN_GAIN, (value - low) / np.where(gain > MIN_GAIN, gain, 1.0), np.nan)
    return float(result) if result.ndim == 0 else result


def _triple(stratum: Sequence) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    value, low, high = (np.asarray(v, dtype=float).reshape(-1) for v in stratum)
    if not value.size or value.size != low.size or value.size != high.size:
        raise ValueError("a normalised mean needs as many (at least one) low and high values as values, paired")
    if not (np.isfinite(value).all() and np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError("a normalised mean needs finite values")
    return value, low, high


def normalized_mean(values, low, high) -> float:
    """``(mean(values) - mean(low)) / (mean(high) - mean(low))`` over paired observations.

    Args:
        values: a policy's episode returns.
        low: all-robot's returns on the same episodes, in the same order.
        high: the oracle's returns on the same episodes.

    Returns:
        The normalised mean return; NaN when the mean gain of ``high`` over ``low`` is at most
        :data:`MIN_GAIN`.
    """
    value, lo, hi = _triple((values, low, high))
    return normalize(value.mean(), lo.mean(), hi.mean())


def _counts(indices: np.ndarray, n: int) -> np.ndarray:
    """How often each of ``n`` observations is drawn: resampled indices ``(..., n)`` -> counts ``(..., n)``."""
    shape = np.shape(indices)
    flat = np.asarray(indices).reshape(-1, shape[-1]).astype(np.intp)
    # One bincount for every resample at once: resample r's indices are shifted to r * n.
    flat += np.arange(flat.shape[0], dtype=np.intp)[:, None] * n
    counts = np.bincount(flat.reshape(-1), minlength=flat.shape[0] * n)
    return counts.reshape(shape[:-1] + (n,)).astype(float)


def normalized_mean_interval(
    strata: Sequence[Sequence],
    *,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: SeedLike = 0,
) -> Interval:
    """The normalised mean return of pooled strata, with a bootstrap interval over episodes.

    Args:
        strata: ``(values, low, high)`` triples of paired 1-D arrays, e.g. one per run: each
            run's episodes are resampled within the run, an episode's three values together.
        reps: bootstrap resamples.
        confidence: interval coverage.
        seed: int seed or Generator.

    Returns:
        The normalised mean over every stratum's observations pooled, with its interval; all NaN
        when it is undefined. A resample in which the oracle gains nothing is undefined too, and
        makes the interval NaN.
    """
    triples = [_triple(s) for s in strata]
    if not triples:
        raise ValueError("a normalised mean needs at least one stratum")
    point = normalize(*(np.concatenate([t[k] for t in triples]).mean() for k in range(3)))
    if not np.isfinite(point):
        return Interval(np.nan, np.nan, np.nan)
    gains = [(v - lo, hi - lo) for v, lo, hi in triples]
    total = sum(v.size for v, _, _ in triples)

    def statistic(*indices: np.ndarray, axis: int = -1) -> np.ndarray:
        counts = [_counts(i, g[0].size) for i, g in zip(indices, gains)]
        gained = sum(c @ g[0] for c, g in zip(counts, gains)) / total
        possible = sum(c @ g[1] for c, g in zip(counts, gains)) / total
        return normalize(gained, 0.0, possible)

    samples = [np.arange(v.size, dtype=float) for v, _, _ in triples]
    return resampled_interval(samples, statistic, point, reps=reps, confidence=confidence, seed=seed)


def _wins(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``(episodes, x runs, y runs)``: 1 where X's return beats Y's on the episode, 1/2 for a tie."""
    a, b = x[:, :, None], y[:, None, :]
    return (a > b) + 0.5 * (a == b)


def _paired_returns(x, y) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    x, y = (v[:, None] if v.ndim == 1 else v for v in (x, y))
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0] or not x.size or not y.size:
        raise ValueError("paired returns must be (episodes x runs) arrays with the same episodes (rows), at least one")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("paired returns must be finite")
    return x, y


def episode_improvement(x, y) -> float:
    """P(X > Y) on paired episodes: the chance X's return beats Y's on the same episode.

    Every run of X meets every run of Y on every episode; ties count one half, so
    ``P(X > Y) + P(Y > X) = 1``.

    Args:
        x: X's returns, ``(episodes, runs)`` (or 1-D for one run).
        y: Y's returns on the same episodes, in the same row order.

    Returns:
        A probability in [0, 1].
    """
    x, y = _paired_returns(x, y)
    return float(_wins(x, y).mean())


def episode_improvement_interval(
    x,
    y,
    *,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: SeedLike = 0,
) -> Interval:
    """:func:`episode_improvement` with a bootstrap interval.

    Episodes, X's runs and Y's runs are resampled, each on its own, so the interval holds both the
    finite set of test episodes and the spread over seeds (a policy with one run, as the
    deterministic baselines have, adds none).

    Args:
        x: X's returns, ``(episodes, runs)``.
        y: Y's returns on the same episodes.
        reps: bootstrap resamples.
        confidence: interval coverage.
        seed: int seed or Generator.

    Returns:
        The probability and its interval.
    """
    x, y = _paired_returns(x, y)
    wins = _wins(x, y)
    sizes = wins.shape
    flat = wins.reshape(sizes[0], -1)

    def statistic(episodes: np.ndarray, xs: np.ndarray, ys: np.ndarray, axis: int = -1) -> np.ndarray:
        ce, cx, cy = (_counts(i, n) for i, n in zip((episodes, xs, ys), sizes))
        # Sum over the drawn episodes first (one matrix product), then over the drawn run pairs.
        per_pair = (ce @ flat).reshape(ce.shape[:-1] + sizes[1:])
        return (per_pair * cx[..., :, None] * cy[..., None, :]).sum(axis=(-2, -1)) / np.prod(sizes)

    samples = [np.arange(n, dtype=float) for n in sizes]
    return resampled_interval(samples, statistic, float(wins.mean()), reps=reps, confidence=confidence, seed=seed)
