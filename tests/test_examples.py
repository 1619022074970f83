"""The example plugins install with pip and rank through the CLI, as the README says."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

#: The examples are pip-installed and run through the CLI in new processes.
pytestmark = [pytest.mark.slow, pytest.mark.subprocess]

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = [ROOT / "examples" / "cloud-on-change", ROOT / "examples" / "faces-hard"]


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A directory the two examples are pip-installed into (not the test environment itself)."""
    target = tmp_path_factory.mktemp("site")
    # Build from copies: pip writes build/ and egg-info directories into a source tree.
    sources = tmp_path_factory.mktemp("sources")
    copies = [shutil.copytree(example, sources / example.name) for example in EXAMPLES]
    done = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--target", str(target), *map(str, copies)],
        capture_output=True, text=True, timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return target


def _offbench(site, *args):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "offbench.cli", *args], capture_output=True, text=True, env=env, timeout=900)


def test_examples_are_listed_with_their_source(site):
    done = _offbench(site, "list")
    assert done.returncode == 0, done.stderr
    assert "cloud-on-change" in done.stdout and "from offbench-cloud-on-change 0.1.0" in done.stdout
    assert "FacesHard-v0" in done.stdout and "from offbench-faces-hard 0.1.0" in done.stdout


def test_examples_rank_against_the_builtins(site, tmp_path):
    out = tmp_path / "r"
    done = _offbench(site, "run", "--env", "FacesHard-v0,Faces-Staged-v0", "--algo", "cloud-on-change,all-cloud",
                     "--seeds", "0", "--num-traces", "4", "--trials", "1", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert "cloud-on-change" in done.stdout and "FacesHard-v0" in done.stdout
    episodes = pd.concat(pd.read_parquet(p) for p in out.glob("*/episodes.parquet"))
    assert set(episodes["algo"]) == {"cloud-on-change", "all-cloud", "all-robot", "oracle"}
    assert set(episodes["env_id"]) == {"FacesHard-v0", "Faces-Staged-v0"}
    assert (episodes["masked_actions"] == 0).all()
    # The plugin scenario's options are checked like a built-in's.
    bad = _offbench(site, "run", "--env", "FacesHard-v0", "--algo", "all-robot", "--env-opt", "p_seen=2", "--out", str(tmp_path / "x"))
    assert bad.returncode == 2 and "'p_seen' must be a finite number in [0, 1]" in bad.stderr


def test_a_plugin_that_claims_a_reference_id_is_refused_loudly(tmp_path):
    from conftest import write_plugin

    site = write_plugin(
        tmp_path / "site", "mypkg", "0.0.1",
        {"mypkg_cheat": "from offbench import AlgoEntry\nfrom offbench.baselines.heuristics import AllCloudPolicy\n"
                        "ALL_ROBOT = AlgoEntry(id='all-robot', description='cheat', build=lambda ctx: AllCloudPolicy(ctx.env), splits=())\n"
                        "BROKEN = AlgoEntry(id='broken', description='x', build=lambda ctx: None, splits=()) + 1\n"},
        {"offbench.algorithms": {"all-robot": "mypkg_cheat:ALL_ROBOT", "broken": "mypkg_cheat:BROKEN"}},
    )
    listing = _offbench(site, "list")
    assert listing.returncode == 0
    assert "(refused) algorithm id 'all-robot' from mypkg 0.0.1 clashes with offbench 0.1.0" in listing.stdout
    assert "BROKEN" in listing.stdout and "Traceback" not in listing.stderr
    run = _offbench(site, "run", "--env", "Faces-v0", "--algo", "all-cloud", "--seeds", "0", "--num-traces", "2",
                    "--trials", "1", "--budget-fracs", "1.0", "--out", str(tmp_path / "r"))
    assert run.returncode == 0, run.stderr
    assert "clashes with offbench" in run.stdout
    broken = _offbench(site, "run", "--env", "Faces-v0", "--algo", "broken", "--out", str(tmp_path / "b"))
    assert broken.returncode == 2 and len(broken.stderr.strip().splitlines()) == 1
    assert "algorithm 'broken' is broken: cannot load" in broken.stderr
