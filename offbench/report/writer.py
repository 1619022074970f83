"""``write_report``: load, analyse, draw, render and write a results directory's report."""

from __future__ import annotations

import shlex
from pathlib import Path

from offbench import stats
from offbench.atomic import atomic_write_bytes, atomic_write_text
from offbench.fleet_scores import FleetScoreError, fleet_leaderboard
from offbench.report.analysis import ReportError, analyse
from offbench.report.document import document
from offbench.report.figures import Plots, block_figures, plotting
from offbench.report.fleet import fleet_section, scaling_figure, scaling_groups
from offbench.report.holdings import HOLDINGS_FILE, holdings
from offbench.report.loading import check_out_dir, load
from offbench.report.render import to_html, to_markdown

__all__ = ["REPORT_FILES", "write_report"]

#: The documents every report holds (figures come beside them): the leaderboard as Markdown and
#: as HTML, and what the report holds, in figures (:mod:`offbench.report.holdings`).
REPORT_FILES = ("leaderboard.md", "index.html", HOLDINGS_FILE)


def write_report(
    results_dir: str | Path,
    out_dir: str | Path | None = None,
    *,
    seed: int = 0,
    command: str | None = None,
    reps: int = stats.DEFAULT_REPS,
) -> Path:
    """Write the leaderboard, the HTML page and the figures of a results directory.

    Args:
        results_dir: a directory of run directories (``offbench run --out``).
        out_dir: where the report goes (default: ``results_dir/report``); a directory.
        seed: seed of every bootstrap (same seed, same numbers and figures).
        command: the command line to record in the provenance block (default: the equivalent
            ``offbench report`` command).
        reps: bootstrap resamples per interval.

    Returns:
        The report directory, holding ``leaderboard.md``, ``index.html``, the PNG figures and
        ``README.md`` (what the report holds, in figures).

    Raises:
        ReportError: for a missing or empty results directory, an ``out_dir`` that is a file,
            missing columns, or a block without all-robot and oracle runs.
        ResultsError: when no run under the directory finished.
    """
    root = Path(results_dir)
    out = Path(out_dir) if out_dir is not None else root / "report"
    check_out_dir(out)
    if command is None:
        parts = ["offbench", "report", str(results_dir)]
        parts += ["--out", str(out_dir)] if out_dir is not None else []
        parts += ["--seed", str(seed)] if seed != 0 else []
        command = shlex.join(parts)
    plotting()  # a missing extra fails here, before any work
    results = load(root)
    try:
        fleets = fleet_leaderboard(results.fleet_episodes, seed=seed, reps=reps) if not results.fleet_episodes.empty else []
    except FleetScoreError as exc:
        raise ReportError(str(exc)) from None
    if results.episodes.empty:
        return _write_fleet_only(out, fleets, command, seed=seed, reps=reps, runs=results.runs)
    analysis = analyse(results, seed=seed, reps=reps)
    algos = set(analysis.results.episodes["algo"]) | {a for block in fleets for a in block.table["algo"]}
    plots = Plots(sorted(algos), seed=seed, reps=reps)
    scaling = [(group, scaling_figure(group, plots)) for group in scaling_groups(fleets)]
    for block in analysis.blocks:
        block.figures = block_figures(block, plots)
    for sweep in analysis.sweeps:
        sweep.figures = [plots.capacity_sweep(sweep)]
    blocks = document(analysis, command=command) + fleet_section(fleets, scaling)
    figures = [fig for block in analysis.blocks for fig in block.figures]
    figures += [fig for sweep in analysis.sweeps for fig in sweep.figures]
    figures += [fig for _, fig in scaling]
    for fig in figures:
        atomic_write_bytes(out / fig.name, fig.png)
    atomic_write_text(out / "leaderboard.md", to_markdown(blocks))
    atomic_write_text(out / "index.html", to_html(blocks))
    atomic_write_text(out / HOLDINGS_FILE, holdings(analysis, command=command, figures=[fig.name for fig in figures]))
    return out


def _provenance(runs: dict, command: str) -> list[str]:
    """What made a fleet-only report's runs: the command, the commits and the library versions."""
    items = [f"made by: `{command}`", f"{len(runs)} finished runs"]
    for key in ("git_commit", "offbench", "torch", "torchrl", "tensordict", "numpy", "pandas", "python", "cpu"):
        values = sorted({str(run.get("versions", {}).get(key)) for run in runs.values() if run.get("versions", {}).get(key)})
        if values:
            items.append(f"{key}: {', '.join(values)}")
    return items


def _write_fleet_only(out: Path, fleets: list, command: str, *, seed: int, reps: int, runs: dict) -> Path:
    """The report of a results directory that holds fleet runs only."""
    plots = Plots(sorted({a for block in fleets for a in block.table["algo"]}), seed=seed, reps=reps)
    scaling = [(group, scaling_figure(group, plots)) for group in scaling_groups(fleets)]
    blocks = [("h1", "offbench leaderboard"), *fleet_section(fleets, scaling),
              ("h2", "Provenance"), ("list", _provenance(runs, command))]
    for _, fig in scaling:
        atomic_write_bytes(out / fig.name, fig.png)
    atomic_write_text(out / "leaderboard.md", to_markdown(blocks))
    atomic_write_text(out / "index.html", to_html(blocks))
    lines = [f"# {out.name}", "", f"Made with `{command}`: {len(fleets)} fleet block(s).", ""]
    for block in fleets:
        lines.append(f"- {block.label}: {len(block.table) - 1} policies, mean bound {block.mean_bound:.1f} per fleet episode")
    for group, fig in scaling:
        sizes = ", ".join(str(n) for n in sorted(set(group.scores["robots"])))
        lines.append(f"- {group.title} at {sizes} robots: `{fig.name}`")
    atomic_write_text(out / HOLDINGS_FILE, "\n".join(lines) + "\n")
    return out
