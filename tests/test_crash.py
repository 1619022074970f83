"""Crashes and concurrency: a killed run resumes, two runs into one directory both end well."""

from __future__ import annotations

import glob
import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

from offbench.cells import cell_from_run
from offbench.results import load_episodes, read_run
from offbench.resume import verify_episodes

#: Every test here starts offbench runs in new processes and waits for them.
pytestmark = [pytest.mark.slow, pytest.mark.subprocess]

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
    cells = {p.parent.name for p in _finished(tmp_path / "reference")}
    assert len(cells) >= 4  # the grid's six cells and the two reference policies

    out = tmp_path / "killed"
    proc = _start(out)
    deadline = time.time() + 600
    while not _finished(out) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    # The kill landed mid-run: some cells had finished, and others had not.
    finished = {p.parent.name for p in _finished(out)}
    assert finished, "no cell had finished when the run was killed"
    assert finished < cells, f"every cell had finished before the kill ({len(finished)} of {len(cells)})"
    left = len(cells) - len(finished)

    again = _start(out)
    stdout, stderr = again.communicate(timeout=900)
    assert again.returncode == 0, stderr
    assert stdout.count("skipped (finished before)") == len(finished)
    # all-cloud's seeds past the first copy its table (its results do not depend on the seed).
    assert stdout.count(": done in ") + stdout.count(": copied from ") == left, stdout
    assert {p.parent.name for p in _finished(out)} == cells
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


def _children(pid):
    """Process ids whose parent is ``pid`` (Linux /proc)."""
    kids = []
    for stat in glob.glob("/proc/[0-9]*/stat"):
        try:
            fields = open(stat).read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.split("/")[2]))
    return kids


def _alive(pid):
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads /proc to find the workers")
@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_a_stopped_parallel_run_leaves_no_worker_training_behind(tmp_path, how):
    out = tmp_path / "stopped"
    # Two learner cells long enough to be stopped mid-training, in two worker processes.
    proc = subprocess.Popen(
        [sys.executable, "-m", "offbench.cli", "run", "--env", "Faces-v0", "--algo", "ppo", "--seeds", "0,1",
         "--frames", "20000000", "--num-traces", "2", "--trials", "1", "--budget-fracs", "1.0",
         "--workers", "2", "--quiet", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        staged = list((out / ".staging").glob("Faces-v0__ppo__*")) if (out / ".staging").is_dir() else []
        if staged:
            break
        time.sleep(0.5)
    workers = _children(proc.pid)
    assert proc.poll() is None and workers, "the run should be training in its workers"
    proc.send_signal(how)
    _, stderr = proc.communicate(timeout=120)
    if how == signal.SIGTERM:
        assert proc.returncode == 143 and "terminated; finished cells are kept" in stderr, stderr
        assert "Traceback" not in stderr
    deadline = time.time() + 30
    while time.time() < deadline and any(_alive(pid) for pid in workers):
        time.sleep(0.5)
    assert not [pid for pid in workers if _alive(pid)], "workers went on after the run was stopped"
    # Nothing unfinished was published as a result.
    assert not [p for p in out.glob("Faces-v0__ppo__*/run.json") if (read_run(p.parent) or {}).get("status") == "ok"]
