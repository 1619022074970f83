"""Loading for reports: a results directory through :func:`offbench.results.load_results`, checked.

The loader keeps what :func:`~offbench.results.load_results` keeps and lists what it leaves out;
on top of that it refuses, with a one-line reason, what no report can be made from: a missing or
empty directory, an output path that is a file, and tables without the columns a report reads.
"""

from __future__ import annotations

from pathlib import Path

from offbench.results import Results, ResultsError, load_results
from offbench.schema import EPISODES_FILE, REPORT_COLUMNS, RUN_FILE

__all__ = ["ReportError", "REQUIRED_COLUMNS", "load", "check_out_dir"]

#: Episode columns the report reads (:data:`offbench.schema.REPORT_COLUMNS`).
REQUIRED_COLUMNS = REPORT_COLUMNS


class ReportError(ResultsError):
    """A results directory a report cannot be made from (the message says why and what to do)."""


def check_out_dir(out: Path) -> None:
    """Refuse an output path that exists and is not a directory.

    Raises:
        ReportError: naming the path.
    """
    if out.exists() and not out.is_dir():
        raise ReportError(f"the report directory {out} is an existing file; give a directory (--out DIR)")


def _check_columns(results: Results) -> None:
    """Every column the report needs is present in every run's table."""
    episodes = results.episodes
    if episodes.empty and not results.fleet_episodes.empty:
        return  # fleet runs only: their tables were checked when they were read
    missing = [c for c in REQUIRED_COLUMNS if c not in episodes]
    if missing:
        raise ReportError(
            f"the episodes tables lack column(s) {', '.join(missing)}; the report needs "
            f"{', '.join(REQUIRED_COLUMNS)}"
        )
    # Tables concatenate by column name, so a column one table lacks shows up as empty rows.
    for column in REQUIRED_COLUMNS:
        holes = episodes[column].isna()
        if not holes.any():
            continue
        runs = sorted(set(episodes.loc[holes, "run_id"].astype(str)))
        where = [str(results.run_dirs[r] / EPISODES_FILE) if r in results.run_dirs else r for r in runs]
        raise ReportError(f"column {column} is missing or empty in {', '.join(where)}")


def load(results_dir: Path) -> Results:
    """The results a report is made from.

    Args:
        results_dir: a directory of run directories.

    Returns:
        The :class:`~offbench.results.Results` (with what was failed or ignored).

    Raises:
        ReportError: for a missing directory, one with no run, or tables lacking a column.
        ResultsError: when no run under the directory finished (the message counts the rest).
    """
    if not results_dir.exists():
        raise ReportError(f"results directory not found: {results_dir}")
    if not results_dir.is_dir():
        raise ReportError(f"{results_dir} is not a directory")
    if next(results_dir.rglob(RUN_FILE), None) is None and next(results_dir.rglob(EPISODES_FILE), None) is None:
        raise ReportError(
            f"{results_dir} holds no runs (no {RUN_FILE} under it); make some with "
            f"`offbench run --out {results_dir}`"
        )
    results = load_results(results_dir)
    _check_columns(results)
    return results
