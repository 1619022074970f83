"""Learning curves: every learned run's ``train.csv``, aggregated per algorithm on one frames axis.

A training batch in which no episode ended logs a NaN return; the curve carries the last value over
such batches (and starts at the first batch where an episode ended), so the aggregate is NaN-free.
Seeds log at their own frame counts and may stop early (a time limit): each seed's curve is read as
a step function on the union of every seed's frame counts, up to its own last frame, and the mean
and the band (lowest to highest seed) at a frame count are over the seeds that reached it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from offbench.errors import one_line
from offbench.schema import TRAIN_COLUMNS, TRAIN_FILE

__all__ = ["TRAIN_FILE", "SeedCurve", "read_curve", "aggregate_curves", "learning_curves"]


@dataclass(frozen=True)
class SeedCurve:
    """One run's learning curve, NaN-free: frames (increasing) and the carried mean return."""

    seed: int
    frames: np.ndarray
    mean_return: np.ndarray


def read_curve(path: Path, seed: int) -> SeedCurve | str:
    """A run's train.csv as a :class:`SeedCurve`, or a one-line reason why it cannot be used."""
    try:
        curve = pd.read_csv(path)
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        return f"{path} cannot be read ({one_line(exc, kind=False)})"
    missing = [c for c in TRAIN_COLUMNS if c not in curve]
    if missing:
        return f"{path} lacks column(s) {', '.join(missing)}"
    # As floats: a train.csv of a header only (no episode ended) reads back as text columns.
    curve = curve[list(TRAIN_COLUMNS)].apply(pd.to_numeric, errors="coerce").astype(float)
    curve = curve[np.isfinite(curve["frames"])].sort_values("frames", kind="stable")
    # Batches where no episode ended carry the last value; before the first one there is none.
    curve["mean_return"] = curve["mean_return"].replace([np.inf, -np.inf], np.nan).ffill()
    curve = curve.dropna().drop_duplicates("frames", keep="last")
    if curve.empty:
        return f"{path} has no batch in which an episode ended"
    return SeedCurve(int(seed), curve["frames"].to_numpy(dtype=float), curve["mean_return"].to_numpy(dtype=float))


def aggregate_curves(curves: list[SeedCurve]) -> pd.DataFrame:
    """Mean and band over seeds of NaN-free seed curves, on the union of their frame counts.

    Args:
        curves: at least one :class:`SeedCurve`.

    Returns:
        Columns ``frames``, ``mean``, ``low``, ``high`` (lowest and highest seed) and ``seeds``
        (how many seeds reached that frame count); no NaN.
    """
    if not curves:
        raise ValueError("aggregate_curves needs at least one curve")
    grid = np.unique(np.concatenate([c.frames for c in curves]))
    values = np.full((len(curves), grid.size), np.nan)
    for i, curve in enumerate(curves):
        index = np.searchsorted(curve.frames, grid, side="right") - 1
        reached = (index >= 0) & (grid <= curve.frames[-1])
        values[i, reached] = curve.mean_return[index[reached]]
    seeds = np.isfinite(values).sum(axis=0)
    keep = seeds > 0
    values, grid, seeds = values[:, keep], grid[keep], seeds[keep]
    return pd.DataFrame({
        "frames": grid,
        "mean": np.nanmean(values, axis=0),
        "low": np.nanmin(values, axis=0),
        "high": np.nanmax(values, axis=0),
        "seeds": seeds,
    })


def learning_curves(runs: pd.DataFrame, run_dirs: dict[str, Path]) -> tuple[dict[str, pd.DataFrame], dict[str, int], list[str]]:
    """The aggregated learning curve of every algorithm among ``runs`` that wrote a train.csv.

    Args:
        runs: one row per run with ``run_id``, ``algo`` and ``seed``.
        run_dirs: ``run_id -> run directory``.

    Returns:
        ``(curves, seeds, notes)``: ``algo ->`` :func:`aggregate_curves` frame, ``algo ->`` number
        of seed curves, and one line per train.csv that could not be used.
    """
    per_algo: dict[str, list[SeedCurve]] = {}
    notes = []
    for row in runs.drop_duplicates("run_id").sort_values(["algo", "seed"]).itertuples(index=False):
        run_dir = run_dirs.get(str(row.run_id))
        if run_dir is None or not (run_dir / TRAIN_FILE).exists():
            continue
        curve = read_curve(run_dir / TRAIN_FILE, int(row.seed))
        if isinstance(curve, str):
            notes.append(f"{curve}; its learning curve is left out")
            continue
        per_algo.setdefault(str(row.algo), []).append(curve)
    curves = {algo: aggregate_curves(seeds) for algo, seeds in per_algo.items()}
    return curves, {algo: len(seeds) for algo, seeds in per_algo.items()}, notes
