"""What a report holds, in figures: the ``README.md`` written beside its leaderboard.

Every figure comes from the results the report read (each run's run.json and episodes table):
how many runs, episodes, policies, seeds and blocks, what was left out, each learner's training
frames, budget and seconds, the runs' wall time, and the report's files. It is rewritten with
the report, so a published copy describes itself and no hand-written description can go stale.
The text depends on the results only (no clock), so the same results give the same file.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

import numpy as np

from offbench.report.analysis import Analysis

__all__ = ["HOLDINGS_FILE", "holdings"]

#: The file name of the section in the report directory.
HOLDINGS_FILE = "README.md"


def _plural(n: int, word: str, many: str | None = None) -> str:
    return f"{n:,} {word if n == 1 else (many or word + 's')}"


def _span(values: list[float], unit: str = "", digits: int = 0) -> str:
    """``a`` or ``a-b`` with thousands separators."""
    low, high = min(values), max(values)
    text = f"{low:,.{digits}f}" if round(low, digits) == round(high, digits) else f"{low:,.{digits}f}-{high:,.{digits}f}"
    return text + unit


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 120:
        return f"{seconds} s"
    minutes, rest = divmod(seconds, 60)
    if minutes < 120:
        return f"{minutes} min {rest} s"
    return f"{minutes // 60} h {minutes % 60} min"


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        return None
    return float(value)


def _training_lines(runs: dict[str, dict[str, Any]], names: dict[str, str]) -> list[str]:
    """One line per learned policy: frames trained per run, the budget's name, training seconds."""
    by_policy: dict[str, list[dict[str, Any]]] = {}
    for run_id, run in runs.items():
        if isinstance(run.get("train"), dict) and run_id in names:
            by_policy.setdefault(names[run_id], []).append(run)
    lines = []
    for policy in sorted(by_policy):
        records = by_policy[policy]
        frames = [f for r in records if (f := _number(r["train"].get("frames"))) is not None]
        seconds = [s for r in records if (s := _number(r["train"].get("seconds"))) is not None]
        budgets = sorted({str((r.get("train_budget") or {}).get("name") or "unknown") for r in records})
        text = f"{policy}: {_span(frames, ' frames') if frames else 'frames unknown'} per run ({', '.join(budgets)} budget)"
        text += f", training {_span(seconds, ' s', 1 if max(seconds) < 10 else 0)} per run" if seconds else ""
        lines.append(text + f" ({_plural(len(records), 'run')})")
    return lines


def _time_line(runs: dict[str, dict[str, Any]]) -> str | None:
    """The runs' wall time together, and from the first run's start to the last one's end."""
    totals, spans, copies = [], [], 0
    for run in runs.values():
        total = _number((run.get("timings") or {}).get("total_s"))
        if total is None:
            continue
        if run.get("shared_from"):
            copies += 1  # another seed's table, copied (offbench.sharing): its time is not a run's
        else:
            totals.append(total)
        try:
            start = datetime.strptime(str(run.get("started")), "%Y-%m-%dT%H:%M:%S%z").timestamp()
        except ValueError:
            continue
        spans.append((start, start + total))
    if not totals:
        return None
    text = (f"time: the wall times of the {_plural(len(totals), 'run')} add up to {_duration(sum(totals))} "
            f"(each run {_span(totals, ' s', 1)})")
    if copies:
        text += (f"; {_plural(copies, 'more run')} copied the table of a policy's first seed, as its results do "
                 "not depend on the seed")
    if len(spans) == len(totals) + copies:
        first, last = min(s for s, _ in spans), max(e for _, e in spans)
        text += (f"; from the first run's start to the last run's end, {_duration(last - first)} "
                 "(the benchmark's wall time when it ran in one go)")
    return text


def holdings(analysis: Analysis, *, command: str, figures: list[str]) -> str:
    """The Markdown of the report's ``README.md``.

    Args:
        analysis: the report's analysis (its results and blocks).
        command: the command that made the report.
        figures: the file names of the report's figures.
    """
    results = analysis.results
    episodes = results.episodes
    seeds = sorted(set(episodes["seed"].tolist()))
    names = episodes.groupby("run_id", sort=True)["algo"].first().to_dict()
    policies = sorted(set(episodes["algo"]))
    lines = [
        "# What this report holds",
        "",
        "Written by `offbench report` from the runs it read, every time it writes the report, so these figures "
        "describe the tables and figures beside them.",
        "",
        f"- made by: `{command}`",
        f"- {_plural(len(results.runs), 'finished run')}, {_plural(len(episodes), 'episode')}, "
        f"{_plural(len(policies), 'policy', 'policies')}, {_plural(len(seeds), 'seed')} "
        f"({', '.join(map(str, seeds))}), {_plural(len(analysis.blocks), 'block')}; left out: "
        f"{_plural(len(results.failed), 'failed run')}, {_plural(len(results.ignored), 'ignored item')}",
    ]
    for block in analysis.blocks:
        per_run = sorted(set(block.episodes.groupby("run_id").size()))
        lines.append(f"- {block.label}: {_plural(len(block.order), 'policy', 'policies')}, "
                     f"{_plural(block.episodes['run_id'].nunique(), 'run')}, "
                     f"{'/'.join(f'{n:,}' for n in per_run)} episodes per run")
    lines.append(f"- policies: {', '.join(policies)}")
    training = _training_lines(results.runs, names)
    if training:
        lines.append("- training:")
        lines.extend(f"  - {line}" for line in training)
    time_line = _time_line(results.runs)
    if time_line:
        lines.append(f"- {time_line}")
    lines.append(f"- files: leaderboard.md, index.html, {_plural(len(figures), 'PNG figure')}")
    return "\n".join(lines) + "\n"
