"""Judge regression-benchmark results against the committed baseline, or update the baseline.

    python -m benchmarks.regression.compare RUN.json [RUN.json ...]           # judge (exit 1 on a regression)
    python -m benchmarks.regression.compare --update RUN.json [RUN.json ...]  # write them into the baseline
    python -m benchmarks.regression.compare RUN.json --markdown "$GITHUB_STEP_SUMMARY"
    python -m benchmarks.regression.compare --partial RUN.json                # a pytest -k subset

``RUN.json`` files are pytest-benchmark's ``--benchmark-json`` output of ``test_speed.py`` or
``test_quality.py``. With several files (runs of the same benchmarks), each metric's value is the
median over them and its range is shown.

Verdicts: ``ok`` (within the tolerance), ``same`` (exactly the baseline's value, as a seeded
score on the machine that measured it), ``better`` (better than the baseline by more than the
tolerance: consider updating it), ``new`` (not in the baseline yet, e.g. a scenario added since),
and the failures: ``REGRESSED`` (worse by more than the tolerance), ``MISSING`` (in the baseline,
in a group that was run, but not measured), ``REFERENCE CHANGED`` / ``DIRECTION CHANGED`` (the
baseline was measured against another reference loop or with the other direction: re-measure).

Exit status: 0 when nothing failed, 1 when something did, 2 for unusable input (one line).
``--update`` sets every measured metric's value to the new one, keeps the baseline's
tolerances (new metrics get the benchmark's default), drops metrics of the measured groups that
were not measured, and keeps the other groups as they were.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from offbench.atomic import atomic_write_json, atomic_write_text

from .metrics import DIRECTIONS, EXTRA_INFO_KEY, Measurement, MetricError, Tolerance

__all__ = [
    "BASELINE_PATH",
    "BASELINE_FORMAT",
    "CompareError",
    "BaselineEntry",
    "Baseline",
    "Run",
    "Row",
    "read_runs",
    "judge",
    "update_baseline",
    "format_table",
    "format_markdown",
    "main",
]

#: The committed baseline.
BASELINE_PATH = Path(__file__).with_name("baseline.json")
#: Version of the baseline file's layout.
BASELINE_FORMAT = 1
#: Verdicts that fail the comparison.
FAILING = ("REGRESSED", "MISSING", "REFERENCE CHANGED", "DIRECTION CHANGED")


class CompareError(ValueError):
    """Input the compare step cannot use: a missing or malformed file (the message says which)."""


@dataclass
class BaselineEntry:
    """The expected value of one metric.

    Attributes:
        name: the metric's name.
        group: the metric's group.
        value: the expected value.
        direction: ``"higher"`` or ``"lower"`` is better.
        tolerance: how far it may move in the bad direction.
        unit: what the value counts.
        reference: the reference loop version it was measured against (None for non-ratios).
        measured: how the value was measured (runs, range).
        note: why the tolerance is what it is, when it differs from the default (kept by updates).
    """

    name: str
    group: str
    value: float
    direction: str
    tolerance: Tolerance
    unit: str = ""
    reference: str | None = None
    measured: dict[str, Any] = field(default_factory=dict)
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (without the name, which is the key)."""
        data: dict[str, Any] = {
            "group": self.group,
            "value": self.value,
            "direction": self.direction,
            "tolerance": self.tolerance.to_dict(),
            "unit": self.unit,
            "reference": self.reference,
            "measured": self.measured,
        }
        if self.note:
            data["note"] = self.note
        return data


@dataclass
class Baseline:
    """The committed expectations: metrics, and where each group was last measured.

    Attributes:
        metrics: entries by metric name.
        groups: per group, the machine, commit, date, runs and load of its last update.
    """

    metrics: dict[str, BaselineEntry] = field(default_factory=dict)
    groups: dict[str, dict[str, Any]] = field(default_factory=dict)

    @classmethod
    def read(cls, path: Path) -> Baseline:
        """Read a baseline file (an absent file is an empty baseline).

        Raises:
            CompareError: for a file that is not a baseline (naming the bad entry).
        """
        if not path.exists():
            return cls()
        data = _read_json(path)
        if not isinstance(data, dict) or data.get("format") != BASELINE_FORMAT or not isinstance(data.get("metrics"), dict):
            raise CompareError(f"{path} is not a baseline file of format {BASELINE_FORMAT}")
        metrics = {}
        for name, entry in data["metrics"].items():
            where = f"{path}: metric {name}"
            if not isinstance(entry, dict):
                raise CompareError(f"{where} must be an object")
            missing = [k for k in ("group", "value", "direction", "tolerance") if k not in entry]
            if missing:
                raise CompareError(f"{where} lacks {', '.join(missing)}")
            value = entry["value"]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise CompareError(f"{where}: value must be a finite number, got {value!r}")
            if entry["direction"] not in DIRECTIONS:
                raise CompareError(f"{where}: direction must be 'higher' or 'lower', got {entry['direction']!r}")
            try:
                tolerance = Tolerance.from_dict(entry["tolerance"], where)
            except MetricError as exc:
                raise CompareError(str(exc)) from None
            metrics[name] = BaselineEntry(
                name=name, group=str(entry["group"]), value=float(entry["value"]), direction=entry["direction"],
                tolerance=tolerance, unit=str(entry.get("unit", "")), reference=entry.get("reference"),
                measured=dict(entry.get("measured") or {}), note=str(entry.get("note", "")),
            )
        return cls(metrics, dict(data.get("groups") or {}))

    def to_dict(self) -> dict[str, Any]:
        """The JSON form."""
        return {
            "about": (
                "Expected figures of the regression benchmarks (docs/ci.md). Judge a run with "
                "'python -m benchmarks.regression.compare RUN.json'; update with '--update RUN.json'."
            ),
            "format": BASELINE_FORMAT,
            "groups": self.groups,
            "metrics": {name: self.metrics[name].to_dict() for name in sorted(self.metrics)},
        }


@dataclass
class Run:
    """The measurements of one pytest-benchmark JSON file.

    Attributes:
        path: the file.
        measurements: by metric name.
        machine: a one-line description of the machine it ran on.
        commit: the git commit pytest-benchmark recorded ("" when none).
        when: pytest-benchmark's timestamp.
    """

    path: Path
    measurements: dict[str, Measurement]
    machine: str = ""
    commit: str = ""
    when: str = ""


@dataclass
class Row:
    """One line of the comparison.

    Attributes:
        name: the metric.
        group: its group.
        now: the measured value (the median over runs), None when missing.
        spread: ``(min, max)`` over the runs, None for one run.
        baseline: the baseline entry, None for a new metric.
        tolerance: the tolerance in force.
        verdict: see the module docstring.
        figure: the benchmark's human-readable absolute figure (e.g. steps/s).
    """

    name: str
    group: str
    now: float | None
    spread: tuple[float, float] | None
    baseline: BaselineEntry | None
    tolerance: Tolerance | None
    verdict: str
    figure: str = ""

    @property
    def failed(self) -> bool:
        """Whether this row fails the comparison."""
        return self.verdict in FAILING


def _read_json(path: Path) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CompareError(f"{path}: no such file") from None
    except OSError as exc:
        raise CompareError(f"{path}: cannot read it ({exc.strerror or type(exc).__name__})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise CompareError(f"{path} is not valid JSON (line {exc.lineno}: {exc.msg})") from None


def _machine(info: Mapping[str, Any]) -> str:
    cpu = info.get("cpu") if isinstance(info.get("cpu"), Mapping) else {}
    brand = cpu.get("brand_raw") or info.get("processor") or info.get("machine") or "unknown CPU"
    count = cpu.get("count")
    cores = f", {count} logical cores" if count else ""
    return f"{brand}{cores}, {info.get('system', '')} {info.get('python_implementation', '')} {info.get('python_version', '')}".strip()


def read_runs(paths: Sequence[str | Path]) -> list[Run]:
    """Read pytest-benchmark JSON files and the measurements their benchmarks recorded.

    Raises:
        CompareError: for a missing or malformed file, a file without regression measurements, or
            a metric recorded twice in one file.
    """
    if not paths:
        raise CompareError("give at least one pytest-benchmark JSON file (--benchmark-json output)")
    runs = []
    for raw in paths:
        path = Path(raw)
        data = _read_json(path)
        if not isinstance(data, dict) or not isinstance(data.get("benchmarks"), list):
            raise CompareError(f"{path} is not pytest-benchmark JSON (no 'benchmarks' list)")
        found: dict[str, Measurement] = {}
        for bench in data["benchmarks"]:
            info = (bench.get("extra_info") or {}).get(EXTRA_INFO_KEY) if isinstance(bench, dict) else None
            if info is None:
                continue
            try:
                measurement = Measurement.from_dict(info)
            except MetricError as exc:
                raise CompareError(f"{path}: {exc}") from None
            if measurement.name in found:
                raise CompareError(f"{path}: metric {measurement.name} is recorded twice")
            found[measurement.name] = measurement
        if not found:
            raise CompareError(
                f"{path} holds no regression measurements: was it written by "
                "'pytest benchmarks/regression/... --benchmark-json=FILE'?"
            )
        commit = data.get("commit_info") or {}
        commit_id = str(commit.get("id") or "")
        if commit_id and commit.get("dirty"):
            commit_id += " (dirty)"
        runs.append(Run(path, found, _machine(data.get("machine_info") or {}), commit_id, str(data.get("datetime", ""))))
    return runs


def _collect(runs: Sequence[Run]) -> dict[str, list[Measurement]]:
    by_name: dict[str, list[Measurement]] = {}
    for run in runs:
        for name, measurement in run.measurements.items():
            by_name.setdefault(name, []).append(measurement)
    return by_name


def judge(runs: Sequence[Run], baseline: Baseline, *, partial: bool = False) -> list[Row]:
    """Compare the runs' measurements with the baseline, one row per metric.

    Args:
        runs: the runs (several: each metric's median).
        baseline: the expectations.
        partial: judge only what was measured (a ``-k`` subset), instead of also reporting the
            baseline metrics of the measured groups that are missing.
    """
    by_name = _collect(runs)
    groups = {m.group for ms in by_name.values() for m in ms}
    expected = set() if partial else {n for n, e in baseline.metrics.items() if e.group in groups}
    rows = []
    for name in sorted(set(by_name) | expected):
        entry = baseline.metrics.get(name)
        measured = by_name.get(name)
        if measured is None:
            assert entry is not None
            rows.append(Row(name, entry.group, None, None, entry, entry.tolerance, "MISSING"))
            continue
        values = [m.value for m in measured]
        now = statistics.median(values)
        spread = (min(values), max(values)) if len(values) > 1 else None
        last = measured[-1]
        figure = str(last.detail.get("figure", ""))
        if entry is None:
            rows.append(Row(name, last.group, now, spread, None, last.tolerance, "new", figure))
            continue
        if last.reference != entry.reference:
            verdict = "REFERENCE CHANGED"
        elif last.direction != entry.direction:
            verdict = "DIRECTION CHANGED"
        else:
            worst = entry.tolerance.limit(entry.value, entry.direction)
            best = entry.tolerance.better_limit(entry.value, entry.direction)
            higher = entry.direction == "higher"
            if now == entry.value:
                verdict = "same"
            elif (now < worst) if higher else (now > worst):
                verdict = "REGRESSED"
            elif (now > best) if higher else (now < best):
                verdict = "better"
            else:
                verdict = "ok"
        rows.append(Row(name, entry.group, now, spread, entry, entry.tolerance, verdict, figure))
    return rows


def update_baseline(runs: Sequence[Run], baseline: Baseline, *, partial: bool = False) -> tuple[Baseline, list[str]]:
    """The baseline with the runs' values written in.

    Args:
        runs: the runs (several: each metric's median).
        baseline: the baseline to update.
        partial: keep the baseline metrics the runs did not measure (a ``-k`` subset) instead of
            dropping those of the measured groups; a group with such kept metrics then records
            its old runs and the new ones together.

    Returns:
        The new baseline and the names of the metrics it dropped (in a measured group, but no
        longer measured).
    """
    by_name = _collect(runs)
    groups = {m.group for ms in by_name.values() for m in ms}
    dropped = [] if partial else sorted(n for n, e in baseline.metrics.items() if e.group in groups and n not in by_name)
    metrics = {n: e for n, e in baseline.metrics.items() if n not in by_name and n not in dropped}
    loads: dict[str, list[float]] = {}
    for name, measured in by_name.items():
        values = [m.value for m in measured]
        last = measured[-1]
        old = baseline.metrics.get(name)
        metrics[name] = BaselineEntry(
            name=name, group=last.group, value=statistics.median(values), direction=last.direction,
            tolerance=old.tolerance if old is not None else last.tolerance, unit=last.unit,
            reference=last.reference,
            measured={"runs": len(values), "min": min(values), "max": max(values)},
            note=old.note if old is not None else "",
        )
        for m in measured:
            load = m.detail.get("load_average") or {}
            for key in ("before", "after"):
                if load.get(key):
                    loads.setdefault(last.group, []).append(float(load[key][0]))
    group_info = dict(baseline.groups)
    for group in sorted(groups):
        group_runs = [r for r in runs if any(m.group == group for m in r.measurements.values())]
        one_minute = loads.get(group, [])
        info = {
            "updated": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "runs": len(group_runs),
            "run_times": sorted({r.when for r in group_runs if r.when}),
            "commits": sorted({r.commit for r in group_runs if r.commit}),
            "machine": sorted({r.machine for r in group_runs if r.machine}),
            "load_average_1min": [min(one_minute), max(one_minute)] if one_minute else [],
        }
        # A partial update that leaves some of the group's metrics as they were: the group was
        # measured by the old runs and the new ones together, so its record holds both.
        kept = any(e.group == group and n not in by_name for n, e in metrics.items())
        old = baseline.groups.get(group)
        if partial and kept and old:
            loads_all = [*(old.get("load_average_1min") or []), *info["load_average_1min"]]
            info = {
                "updated": info["updated"],
                "runs": int(old.get("runs") or 0) + info["runs"],
                **{key: sorted({*(old.get(key) or []), *info[key]}) for key in ("run_times", "commits", "machine")},
                "load_average_1min": [min(loads_all), max(loads_all)] if loads_all else [],
            }
        group_info[group] = info
    return Baseline(metrics, group_info), dropped


def _number(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:.3f}" if abs(value) < 100 else f"{value:,.0f}"


def _cells(row: Row) -> list[str]:
    now = _number(row.now)
    if row.spread is not None:
        now += f" ({_number(row.spread[0])}..{_number(row.spread[1])})"
    base = row.baseline
    if base is not None and row.tolerance is not None:
        limit = row.tolerance.limit(base.value, base.direction)
        sign = ">=" if base.direction == "higher" else "<="
        tolerance = f"{row.tolerance.describe()} (pass {sign} {_number(limit)})"
    else:
        tolerance = row.tolerance.describe() if row.tolerance is not None else "-"
    better = base.direction if base is not None else "-"
    return [row.name, now, _number(base.value) if base else "-", tolerance, better, row.verdict, row.figure]


_HEADER = ["metric", "now", "baseline", "tolerance", "better", "verdict", "absolute (last run)"]


def format_table(rows: Sequence[Row]) -> str:
    """The comparison as an aligned text table."""
    cells = [_HEADER] + [_cells(r) for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(_HEADER))]
    lines = ["  ".join(c[i].ljust(widths[i]) for i in range(len(_HEADER))).rstrip() for c in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def format_markdown(rows: Sequence[Row]) -> str:
    """The comparison as a Markdown table."""
    lines = ["| " + " | ".join(_HEADER) + " |", "| " + " | ".join(["---"] * len(_HEADER)) + " |"]
    for row in rows:
        cells = _cells(row)
        cells[5] = f"**{cells[5]}**" if row.failed else cells[5]
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines)


def _update_command(paths: Sequence[str], partial: bool) -> str:
    flags = "--update --partial " if partial else "--update "
    return "python -m benchmarks.regression.compare " + flags + " ".join(str(p) for p in paths)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.regression.compare",
        description="Judge pytest-benchmark JSON of the regression benchmarks against the baseline.",
    )
    parser.add_argument("runs", nargs="+", help="pytest-benchmark --benchmark-json files (several: the median)")
    parser.add_argument("--baseline", default=str(BASELINE_PATH), help="baseline file (default: the committed one)")
    parser.add_argument("--update", action="store_true", help="write the runs' values into the baseline")
    parser.add_argument("--markdown", metavar="FILE", help="also append the table as Markdown (e.g. $GITHUB_STEP_SUMMARY)")
    parser.add_argument("--partial", action="store_true",
                        help="the runs measured a subset (pytest -k): judge or update only what they measured")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: 0 = no regression, 1 = a regression (or a missing metric), 2 = bad input."""
    args = _parser().parse_args(argv)
    baseline_path = Path(args.baseline)
    try:
        runs = read_runs(args.runs)
        baseline = Baseline.read(baseline_path)
        if args.update:
            baseline, dropped = update_baseline(runs, baseline, partial=args.partial)
            atomic_write_json(baseline_path, baseline.to_dict())
            rows = judge(runs, baseline, partial=True)
            print(format_table(rows))
            for name in dropped:
                print(f"dropped {name}: no longer measured")
            print(f"\nwrote {len(rows)} metrics of group(s) {', '.join(sorted({r.group for r in rows}))} into {baseline_path}")
            return 0
        rows = judge(runs, baseline, partial=args.partial)
    except CompareError as exc:
        print(f"compare: error: {exc}", file=sys.stderr)
        return 2
    failed = [r for r in rows if r.failed]
    print(format_table(rows))
    machines = sorted({r.machine for r in runs if r.machine})
    print(f"\n{len(runs)} run(s) on {'; '.join(machines) or 'an unknown machine'}; baseline {baseline_path}")
    if failed:
        print(f"FAILED: {', '.join(f'{r.name} ({r.verdict})' for r in failed)}")
    elif any(r.verdict in ("new", "better") for r in rows):
        print("passed; some metrics are new or better than the baseline")
    else:
        print("passed")
    print(f"to accept these figures as the new baseline: {_update_command(args.runs, args.partial)}")
    if args.markdown:
        status = "failed" if failed else "passed"
        text = (
            f"### Regression benchmarks: {status}\n\n{format_markdown(rows)}\n\n"
            f"Ratios to reference loops timed in the same run (docs/ci.md). "
            f"To accept these figures: `{_update_command(args.runs, args.partial)}`\n"
        )
        target = Path(args.markdown)
        try:
            before = target.read_text(encoding="utf-8") if target.exists() else ""
            atomic_write_text(target, before + text)
        except OSError as exc:
            print(f"compare: error: cannot write {target}: {exc.strerror or exc}", file=sys.stderr)
            return 2
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
