"""The regression benchmarks' compare step: tolerances, verdicts, exit status, baseline updates."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def regression(monkeypatch):
    """The ``benchmarks.regression`` package, importable from the repository root."""
    monkeypatch.syspath_prepend(str(ROOT))
    from benchmarks.regression import compare, metrics

    return compare, metrics


def _measurement(metrics, name, value, *, group="env", direction="higher", reference="ref-v1", tolerance=None, load=None):
    tolerance = tolerance or metrics.Tolerance(relative=0.5)
    detail = {"figure": f"{value} things/s"}
    if load is not None:
        detail["load_average"] = {"before": [load, load, load], "after": [load, load, load]}
    return metrics.Measurement(name, group, value, direction, "x reference", tolerance, reference, detail)


def _run_file(path: Path, *measurements) -> Path:
    data = {
        "machine_info": {"cpu": {"brand_raw": "Test CPU", "count": 2}, "system": "Linux"},
        "commit_info": {"id": "abc123", "dirty": False},
        "datetime": "2026-01-01T00:00:00",
        "benchmarks": [{"name": "test_plain", "extra_info": {}}]
        + [{"name": f"test_{m.name}", "extra_info": {"regression": m.to_dict()}} for m in measurements],
    }
    path.write_text(json.dumps(data))
    return path


def _baseline_file(path: Path, compare, **entries) -> Path:
    baseline = compare.Baseline({name: entry for name, entry in entries.items()})
    path.write_text(json.dumps(baseline.to_dict()))
    return path


def _entry(compare, metrics, name, value, *, group="env", direction="higher", reference="ref-v1", tolerance=None, note=""):
    tolerance = tolerance or metrics.Tolerance(relative=0.5)
    return compare.BaselineEntry(name, group, value, direction, tolerance, "x reference", reference, {}, note)


def test_relative_tolerance_is_a_factor_both_ways(regression):
    _, metrics = regression
    tol = metrics.Tolerance(relative=0.5)
    # "1.5 times worse" whichever way the metric points.
    assert tol.limit(3.0, "higher") == pytest.approx(2.0)
    assert tol.limit(2.0, "lower") == pytest.approx(3.0)
    assert tol.better_limit(3.0, "higher") == pytest.approx(4.5)
    absolute = metrics.Tolerance(absolute=0.1)
    assert absolute.limit(-0.3, "higher") == pytest.approx(-0.4)
    assert absolute.limit(0.3, "lower") == pytest.approx(0.4)


@pytest.mark.parametrize("kwargs", [{}, {"relative": 0.5, "absolute": 0.1}, {"relative": 0.0}, {"absolute": -1.0},
                                    {"relative": float("nan")}, {"relative": True}])
def test_bad_tolerances_are_refused(regression, kwargs):
    _, metrics = regression
    with pytest.raises(metrics.MetricError):
        metrics.Tolerance(**kwargs)


def test_verdicts(regression, tmp_path):
    compare, metrics = regression
    baseline = compare.Baseline.read(_baseline_file(
        tmp_path / "baseline.json", compare,
        fast=_entry(compare, metrics, "fast", 1.0),
        slow=_entry(compare, metrics, "slow", 1.0, direction="lower"),
        steady=_entry(compare, metrics, "steady", 1.0),
        gone=_entry(compare, metrics, "gone", 1.0),
        moved=_entry(compare, metrics, "moved", 1.0, reference="ref-v0"),
        other=_entry(compare, metrics, "other", 1.0, group="quality"),
    ))
    run = compare.read_runs([_run_file(
        tmp_path / "run.json",
        _measurement(metrics, "fast", 0.6),  # 1.67x slower than 1.0: beyond x1.5
        _measurement(metrics, "slow", 1.6, direction="lower"),
        _measurement(metrics, "steady", 0.7),  # 1.43x slower: within x1.5
        _measurement(metrics, "moved", 1.0),
        _measurement(metrics, "added", 2.0),
        _measurement(metrics, "quicker", 9.0, group="cli"),
    )])
    baseline.metrics["quicker"] = _entry(compare, metrics, "quicker", 2.0, group="cli")
    verdicts = {row.name: row.verdict for row in compare.judge(run, baseline)}
    assert verdicts == {
        "fast": "REGRESSED",
        "slow": "REGRESSED",
        "steady": "ok",
        "gone": "MISSING",  # its group was measured, it was not
        "moved": "REFERENCE CHANGED",
        "added": "new",
        "quicker": "better",
    }  # "other" belongs to a group that was not run: not judged


def test_several_runs_give_the_median_and_the_range(regression, tmp_path):
    compare, metrics = regression
    runs = compare.read_runs([
        _run_file(tmp_path / f"run{i}.json", _measurement(metrics, "speed", value)) for i, value in enumerate([0.9, 0.5, 1.1])
    ])
    baseline = compare.Baseline({"speed": _entry(compare, metrics, "speed", 1.0)})
    (row,) = compare.judge(runs, baseline)
    assert row.now == pytest.approx(0.9)
    assert row.spread == (0.5, 1.1)
    assert row.verdict == "ok"


def _main(compare, *args: str) -> int:
    return compare.main([str(a) for a in args])


def test_exit_status_and_table(regression, tmp_path, capsys):
    compare, metrics = regression
    base = _baseline_file(tmp_path / "baseline.json", compare, speed=_entry(compare, metrics, "speed", 1.0))
    good = _run_file(tmp_path / "good.json", _measurement(metrics, "speed", 0.9))
    bad = _run_file(tmp_path / "bad.json", _measurement(metrics, "speed", 0.5))
    assert _main(compare, good, "--baseline", base) == 0
    out = capsys.readouterr().out
    assert "speed" in out and "ok" in out and "--update" in out
    assert _main(compare, bad, "--baseline", base) == 1
    out = capsys.readouterr().out
    assert "REGRESSED" in out and f"--update {bad}" in out


@pytest.mark.parametrize("content, message", [
    (None, "no such file"),
    ("{not json", "not valid JSON"),
    ('{"benchmarks": [{"name": "x", "extra_info": {}}]}', "no regression measurements"),
    ('{"results": []}', "not pytest-benchmark JSON"),
], ids=["absent", "not-json", "no-measurements", "not-pytest-benchmark"])
def test_unusable_input_is_exit_2_with_one_line(regression, tmp_path, capsys, content, message):
    compare, _ = regression
    path = tmp_path / "run.json"
    if content is not None:
        path.write_text(content)
    assert _main(compare, path, "--baseline", tmp_path / "baseline.json") == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_a_malformed_baseline_is_named(regression, tmp_path, capsys):
    compare, metrics = regression
    base = tmp_path / "baseline.json"
    base.write_text(json.dumps({"format": 1, "metrics": {"speed": {"group": "env", "value": 1.0, "direction": "up",
                                                                   "tolerance": {"relative": 0.5}}}}))
    run = _run_file(tmp_path / "run.json", _measurement(metrics, "speed", 1.0))
    assert _main(compare, run, "--baseline", base) == 2
    assert "metric speed" in capsys.readouterr().err


def test_update_keeps_tolerances_notes_and_other_groups(regression, tmp_path):
    compare, metrics = regression
    base = _baseline_file(
        tmp_path / "baseline.json", compare,
        speed=_entry(compare, metrics, "speed", 1.0, tolerance=metrics.Tolerance(relative=0.8), note="noisy"),
        gone=_entry(compare, metrics, "gone", 1.0),
        score=_entry(compare, metrics, "score", 0.8, group="quality", tolerance=metrics.Tolerance(absolute=0.05)),
    )
    runs = [_run_file(tmp_path / f"run{i}.json", _measurement(metrics, "speed", v, load=3.0),
                      _measurement(metrics, "added", 2.0, tolerance=metrics.Tolerance(relative=0.3)))
            for i, v in enumerate([0.4, 0.6, 0.5])]
    assert _main(compare, "--update", *runs, "--baseline", base) == 0
    data = json.loads(base.read_text())
    speed = data["metrics"]["speed"]
    assert speed["value"] == pytest.approx(0.5)
    assert speed["tolerance"] == {"relative": 0.8} and speed["note"] == "noisy"
    assert speed["measured"] == {"runs": 3, "min": 0.4, "max": 0.6}
    assert data["metrics"]["added"]["tolerance"] == {"relative": 0.3}
    assert "gone" not in data["metrics"]
    assert data["metrics"]["score"]["value"] == 0.8  # the quality group was not run: untouched
    assert data["groups"]["env"]["runs"] == 3 and data["groups"]["env"]["load_average_1min"] == [3.0, 3.0]
    # The updated baseline passes against the runs it was made from.
    assert _main(compare, *runs, "--baseline", base) == 0


def test_markdown_is_appended(regression, tmp_path):
    compare, metrics = regression
    base = _baseline_file(tmp_path / "baseline.json", compare, speed=_entry(compare, metrics, "speed", 1.0))
    run = _run_file(tmp_path / "run.json", _measurement(metrics, "speed", 0.5))
    summary = tmp_path / "summary.md"
    summary.write_text("earlier step\n")
    assert _main(compare, run, "--baseline", base, "--markdown", summary) == 1
    text = summary.read_text()
    assert text.startswith("earlier step\n")
    assert "| speed | 0.500 | 1.000 |" in text and "**REGRESSED**" in text


@pytest.mark.subprocess
def test_runs_as_a_module_from_the_repository_root(tmp_path):
    from_root = subprocess.run(
        [sys.executable, "-m", "benchmarks.regression.compare", str(tmp_path / "absent.json")],
        cwd=ROOT, capture_output=True, text=True,
    )
    assert from_root.returncode == 2
    assert "no such file" in from_root.stderr


def test_the_committed_baseline_reads(regression):
    compare, _ = regression
    baseline = compare.Baseline.read(compare.BASELINE_PATH)
    groups = {entry.group for entry in baseline.metrics.values()}
    assert {"env", "oracle", "cli", "quality"} <= groups


class _FakeBenchmark:
    """pytest-benchmark's ``pedantic`` contract: per round, ``setup()`` untimed, then ``target()``."""

    def __init__(self):
        self.extra_info = {}

    def pedantic(self, target, setup, rounds, iterations, warmup_rounds):
        assert iterations == 1 and warmup_rounds == 0
        result = None
        for _ in range(rounds):
            setup()
            result = target()
        return result


def test_reference_and_subject_alternate_and_the_ratio_is_of_the_best_rounds(regression, monkeypatch):
    from benchmarks.regression import measure

    calls = []
    # A fake CPU clock: each call of a side costs the next of its listed times.
    costs = {"reference": iter([9.0, 2.0, 3.0, 2.5]), "subject": iter([9.0, 5.0, 4.0, 6.0])}
    clock = [0.0]
    monkeypatch.setattr(measure, "cpu_seconds", lambda: clock[0])

    def side(name):
        def run():
            calls.append(name)
            clock[0] += next(costs[name])
            return name
        return run

    paired = measure.time_against_reference(_FakeBenchmark(), side("subject"), side("reference"), rounds=3, warmup=1)
    assert calls == ["reference", "subject"] * 4
    assert paired.reference.cpu == [2.0, 3.0, 2.5]  # the warm-up round is not recorded
    assert paired.time_ratio() == pytest.approx(4.0 / 2.0)
    assert paired.result == "subject"
    with pytest.raises(ValueError, match="rounds"):
        measure.time_against_reference(_FakeBenchmark(), side("subject"), side("reference"), rounds=0)


def test_reference_loops_do_their_work(regression):
    from benchmarks.regression.reference import BackwardInductionReference, EnvStepReference

    env_loop = EnvStepReference(64, horizon=8, num_traces=10)
    obs = env_loop.step()
    assert obs.shape == (64, EnvStepReference.COLUMNS)
    env_loop.run(20)  # wraps around the horizon
    assert int(env_loop.t.max()) < 8
    dp = BackwardInductionReference(50, traces=5, horizon=8)
    values = dp.run()
    assert values.shape == (50,) and bool(values.isfinite().all())


def test_partial_runs_judge_and_update_only_what_they_measured(regression, tmp_path, capsys):
    compare, metrics = regression
    base = _baseline_file(tmp_path / "baseline.json", compare,
                          one=_entry(compare, metrics, "one", 1.0), two=_entry(compare, metrics, "two", 1.0))
    run = _run_file(tmp_path / "run.json", _measurement(metrics, "one", 1.1))
    assert _main(compare, run, "--baseline", base) == 1  # "two" is missing
    assert "MISSING" in capsys.readouterr().out
    assert _main(compare, run, "--baseline", base, "--partial") == 0
    assert _main(compare, "--update", "--partial", run, "--baseline", base) == 0
    data = json.loads(base.read_text())["metrics"]
    assert data["one"]["value"] == pytest.approx(1.1) and data["two"]["value"] == 1.0


def test_a_partial_update_records_the_old_runs_and_the_new_of_a_group(regression, tmp_path):
    compare, metrics = regression
    base = _baseline_file(tmp_path / "baseline.json", compare,
                          one=_entry(compare, metrics, "one", 1.0), two=_entry(compare, metrics, "two", 1.0))
    data = json.loads(base.read_text())
    data["groups"] = {"env": {"runs": 2, "commits": ["old1"], "run_times": ["2026-01-01T00:00:00"],
                              "machine": ["Old CPU"], "load_average_1min": [1.0, 2.0], "updated": "x"}}
    base.write_text(json.dumps(data))
    run = _run_file(tmp_path / "run.json", _measurement(metrics, "one", 1.1, load=4.0))
    assert _main(compare, "--update", "--partial", run, "--baseline", base) == 0
    group = json.loads(base.read_text())["groups"]["env"]
    assert group["runs"] == 3 and "old1" in group["commits"] and "abc123" in group["commits"]
    assert "Old CPU" in group["machine"] and group["load_average_1min"] == [1.0, 4.0]
    # Measuring every metric of the group replaces the record.
    both = _run_file(tmp_path / "both.json", _measurement(metrics, "one", 1.1), _measurement(metrics, "two", 1.0))
    assert _main(compare, "--update", "--partial", both, "--baseline", base) == 0
    assert json.loads(base.read_text())["groups"]["env"]["runs"] == 1

