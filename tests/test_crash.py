"""Crashes and concurrency: a killed run resumes, two runs into one directory both end well."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pandas as pd

from offbench.pipeline import cell_from_run, verify_episodes
from offbench.results import load_episodes, read_run

GRID = ["--env", "Faces-v0", "--algo", "random,all-cloud", "--seeds", "0,1,2", "--num-traces", "3",
        "--trials", "2", "--budget-fracs", "0.2,1.0"]


def _start(out, *extra):
    return subprocess.Popen(
        [sys.executable, "-m", "offbench.cli", "run", *GRID, "--out", str(out), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def _finished(out):
    return [p for p in out.glob("*/run.json") if (read_run(p.parent) or {}).get("status") == "ok"]


def _complete_and_valid(out):
    episodes, failed = load_episodes(out)
    assert not failed
    for run_file in out.glob("*/run.json"):
        run = read_run(run_file.parent)
        assert verify_episodes(run_file.parent, cell_from_run(run), run) is None
    return episodes.sort_values(["algo", "seed", "episode"]).reset_index(drop=True)


def test_a_killed_run_resumes_where_it_stopped(tmp_path):
    reference = _start(tmp_path / "reference")
    assert reference.wait(timeout=900) == 0, reference.stderr.read()

    out = tmp_path / "killed"
    proc = _start(out)
    deadline = time.time() + 600
    while not _finished(out) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    done_before = len(_finished(out))
    assert done_before >= 1

    again = _start(out)
    stdout, stderr = again.communicate(timeout=900)
    assert again.returncode == 0, stderr
    assert stdout.count("skipped (finished before)") == done_before
    pd.testing.assert_frame_equal(_complete_and_valid(out), _complete_and_valid(tmp_path / "reference"))


def test_two_concurrent_runs_into_one_directory(tmp_path):
    out = tmp_path / "shared"
    first, second = _start(out, "--quiet"), _start(out, "--quiet")
    for proc in (first, second):
        _, stderr = proc.communicate(timeout=900)
        assert proc.returncode == 0, stderr
    serial = tmp_path / "serial"
    proc = _start(serial, "--quiet")
    assert proc.wait(timeout=900) == 0
    pd.testing.assert_frame_equal(_complete_and_valid(out), _complete_and_valid(serial))
    # Nothing half-written is left in the run directories.
    assert not [p for p in out.rglob("*.tmp") if ".staging" not in p.parts]


def test_interrupt_keeps_finished_cells(tmp_path):
    out = tmp_path / "interrupted"
    proc = _start(out)
    deadline = time.time() + 600
    while not _finished(out) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    if proc.returncode == 130:  # interrupted mid-run (it may also have finished first)
        assert "interrupted; finished cells are kept" in stderr and "Traceback" not in stderr
    assert _finished(out)
    assert os.path.isdir(out)
