"""Staging leftovers: what a killed run leaves in .staging goes once a later run can tell it is dead."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import offbench
from offbench.schema import STAGING_DIR
from offbench.staging import STALE_SECONDS, staging_dir, staging_owner, sweep_staging

#: A process that makes a staging directory and dies the way a killed run does (no cleanup).
KILLED = (
    "import os, signal, sys; from pathlib import Path; from offbench.staging import staging_dir; "
    "print(staging_dir(Path(sys.argv[1]), sys.argv[2]).name, flush=True); os.kill(os.getpid(), signal.SIGKILL)"
)


def _killed_run(out, run_id):
    done = subprocess.run([sys.executable, "-c", KILLED, str(out), run_id], capture_output=True, text=True, timeout=120)
    assert done.returncode == -9, done.stderr
    return out / STAGING_DIR / done.stdout.strip()


def test_a_staging_directory_is_named_after_the_process_that_made_it(tmp_path):
    path = staging_dir(tmp_path, "Faces-v0__ppo__seed0")
    node, pid = staging_owner(path)
    assert pid == os.getpid() and len(node) == 8
    assert path.name.startswith("Faces-v0__ppo__seed0.")
    assert staging_owner(tmp_path / "Faces-v0__ppo__seed0.1a2b3c4d") is None  # an older offbench's name


def test_the_sweep_removes_what_dead_processes_left_and_keeps_the_rest(tmp_path):
    dead = _killed_run(tmp_path, "Faces-v0__ppo__seed0")
    mine = staging_dir(tmp_path, "Faces-v0__ppo__seed1")
    node = staging_owner(mine)[0]
    elsewhere = tmp_path / STAGING_DIR / f"Faces-v0__ppo__seed2.1a2b3c4d.{'0' if node[0] != '0' else '1'}{node[1:]}-1"
    older_offbench = tmp_path / STAGING_DIR / "Faces-v0__ppo__seed3.1a2b3c4d"
    stale = tmp_path / STAGING_DIR / "Faces-v0__ppo__seed4.1a2b3c4d"
    for path in (elsewhere, older_offbench, stale):
        path.mkdir()
    day_ago = time.time() - STALE_SECONDS - 60
    os.utime(stale, (day_ago, day_ago))
    sweep_staging(tmp_path)
    assert not dead.exists() and not stale.exists()
    # Still running (this process), another machine's, or an unnamed one younger than a day.
    assert mine.exists() and elsewhere.exists() and older_offbench.exists()


def test_a_rerun_removes_the_leftovers_of_the_cells_it_finished(tmp_path):
    out = tmp_path / "results"
    args = {"envs": ["Faces-v0"], "algos": ["all-robot"], "out": out, "num_traces": 1, "trials": 1,
            "budget_fracs": [0.5]}
    first = offbench.run(**args)
    leftovers = [_killed_run(out, o.cell.run_id) for o in first.outcomes]
    assert all(p.is_dir() for p in leftovers)
    again = offbench.run(**args, resume=False)
    assert again.ok and not (out / STAGING_DIR).exists()
