"""The published leaderboards' versions: one set, in the package, the constraints file and both
committed reports; and the one line that says when a run or report used others."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from offbench.published import (
    CONSTRAINTS_FILE,
    PUBLISHED_VERSIONS,
    public_version,
    uncommitted_note,
    version_drift,
)

ROOT = Path(__file__).resolve().parents[1]


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / CONSTRAINTS_FILE).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f"{CONSTRAINTS_FILE}: {line!r} is not an exact pin"
            pins[name.lower()] = version
    return pins


def test_the_constraints_file_pins_every_published_library_exactly():
    pins = _pins()
    for name, version in PUBLISHED_VERSIONS.items():
        if name != "python":
            assert pins[name] == version, name


def test_the_constraints_file_pins_every_dependency_of_the_main_install():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = [re.split(r"[<>=!~\[ ;]", dep, maxsplit=1)[0].lower() for dep in project["dependencies"]]
    missing = [n for n in names if n not in _pins()]
    assert not missing, f"{CONSTRAINTS_FILE} pins no version of {missing}"


@pytest.mark.parametrize("report", ["default", "full"])
def test_both_committed_leaderboards_were_made_with_the_published_versions(report):
    text = (ROOT / "reports" / report / "leaderboard.md").read_text()
    line = next(line for line in text.splitlines() if "runs made with (from their run.json)" in line)
    for name, version in PUBLISHED_VERSIONS.items():
        found = re.search(rf"\b{name} ([^;]+)", line)
        assert found, f"reports/{report} records no {name}"
        assert public_version(name, found.group(1).strip()) == public_version(name, version), (report, name)


def test_no_line_when_the_versions_agree_local_labels_and_python_patch_included():
    same = dict(PUBLISHED_VERSIONS, torch=PUBLISHED_VERSIONS["torch"] + "+cpu", python="3.11.99")
    assert version_drift(same) is None
    assert version_drift([same, same]) is None


def test_one_line_names_each_library_that_differs_and_the_command_that_reproduces():
    other = dict(PUBLISHED_VERSIONS, torch="2.16.0+cu132")
    line = version_drift([PUBLISHED_VERSIONS, other], "this run")
    assert line is not None and "\n" not in line
    assert "torch 2.15.0/2.16.0 (published: 2.15.0)" in line
    assert "numpy" not in line
    assert CONSTRAINTS_FILE in line and line.startswith("note: this run")


def test_the_report_and_the_cli_say_so(tmp_path):
    import json

    from offbench.published import results_drift
    from offbench.schema import RUN_FILE

    run = tmp_path / "Faces-v0__x__seed0"
    run.mkdir()
    (run / RUN_FILE).write_text(json.dumps({"versions": dict(PUBLISHED_VERSIONS, pandas="9.0.0")}))
    line = results_drift(str(tmp_path))
    assert line is not None and "pandas 9.0.0 (published: 3.1.2)" in line
    (run / RUN_FILE).write_text(json.dumps({"versions": PUBLISHED_VERSIONS}))
    assert results_drift(str(tmp_path)) is None


def test_runs_from_a_checkout_with_uncommitted_changes_are_named_and_counted(tmp_path):
    import json

    from offbench.published import results_uncommitted
    from offbench.schema import RUN_FILE

    clean = dict(PUBLISHED_VERSIONS, git_commit="0b7f919")
    dirty = dict(PUBLISHED_VERSIONS, git_commit="7997f81-dirty")
    assert uncommitted_note([clean, clean]) is None
    assert uncommitted_note([clean, dict(PUBLISHED_VERSIONS)]) is None  # no git checkout: nothing to say
    line = uncommitted_note([clean, dirty, dirty], "these tables")
    assert line is not None and "\n" not in line
    assert line.startswith("note: 2 of 3 runs of these tables") and "(7997f81-dirty)" in line
    for name, versions in (("a", clean), ("b", dirty)):
        run = tmp_path / f"Faces-v0__{name}__seed0"
        run.mkdir()
        (run / RUN_FILE).write_text(json.dumps({"versions": versions}))
    assert "1 of 2 runs" in results_uncommitted(str(tmp_path))
    (tmp_path / "Faces-v0__b__seed0" / RUN_FILE).write_text(json.dumps({"versions": clean}))
    assert results_uncommitted(str(tmp_path)) is None

