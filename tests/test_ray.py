"""The Ray executor: the same tables as local runs, failures per cell, a clear error without Ray."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pandas as pd
import pytest

from conftest import write_plugin

pytest.importorskip("ray")

#: Ray starts its own processes; the CLI runs in new ones.
pytestmark = [pytest.mark.slow, pytest.mark.subprocess]

GRID = ["run", "--env", "Faces-v0", "--algo", "random,all-cloud", "--seeds", "0,1", "--num-traces", "3",
        "--trials", "2", "--budget-fracs", "0.2,1.0", "--quiet"]


def _offbench(*args, env=None):
    return subprocess.run([sys.executable, "-m", "offbench.cli", *args], capture_output=True, text=True,
                          timeout=900, env=env)


def _table(out):
    frame = pd.concat(pd.read_parquet(p) for p in sorted(out.glob("*/episodes.parquet")))
    return frame.sort_values(["algo", "seed", "episode"]).reset_index(drop=True)


def test_ray_gives_the_local_tables_and_resumes(tmp_path):
    local = _offbench(*GRID, "--out", str(tmp_path / "local"))
    assert local.returncode == 0, local.stderr
    ray = _offbench(*GRID, "--out", str(tmp_path / "ray"), "--executor", "ray", "--workers", "2")
    assert ray.returncode == 0, ray.stderr
    pd.testing.assert_frame_equal(_table(tmp_path / "local"), _table(tmp_path / "ray"))
    again = _offbench(*[a for a in GRID if a != "--quiet"], "--out", str(tmp_path / "ray"), "--executor", "ray", "--workers", "2")
    assert again.returncode == 0 and again.stdout.count("skipped (finished before)") == 6, again.stdout



#: A tiny LIDAR fleet (2 robots, 3 test traces of 20 steps) with the bound, a heuristic and MAPPO.
FLEET_GRID = ["run", "--env", "Lidar-Fleet-v0", "--algo", "all-robot,bound,staggered,mappo", "--seeds", "0,1",
              "--num-traces", "3", "--trials", "1", "--budget-fracs", "0.2,1.0", "--quiet", "--no-report",
              "--env-opt", "robots=2", "--env-opt", "drive_steps=60", "--env-opt", "horizon=20",
              "--env-opt", "eval_stride=20", "--env-opt", "drives={fit = 3, train = 1, val = 1, test = 1}",
              "--algo-opt", "mappo.frames=64", "--algo-opt", "mappo.num_envs=2", "--algo-opt", "mappo.rollout=8"]


def _fleet_table(out):
    frame = pd.concat(pd.read_parquet(p) for p in sorted(out.glob("*/episodes.parquet")))
    return frame.sort_values(["algo", "seed", "trial", "fleet_episode", "robot"]).reset_index(drop=True)


def test_a_fleet_grid_under_ray_gives_the_local_tables(tmp_path):
    local = _offbench(*FLEET_GRID, "--out", str(tmp_path / "local"))
    assert local.returncode == 0, local.stderr
    ray = _offbench(*FLEET_GRID, "--out", str(tmp_path / "ray"), "--executor", "ray", "--workers", "2")
    assert ray.returncode == 0, ray.stderr
    table = _fleet_table(tmp_path / "ray")
    assert set(table["algo"]) == {"all-robot", "bound", "staggered", "mappo"} and table["fleet_bound"].notna().any()
    pd.testing.assert_frame_equal(_fleet_table(tmp_path / "local"), table)

def test_a_dying_worker_fails_only_its_cell(tmp_path):
    site = write_plugin(
        tmp_path / "site", "killer", "0.1",
        {"killer_mod": textwrap.dedent(
            """
            import os
            from offbench import AlgoEntry

            def build(ctx):
                os._exit(3)

            def fail(ctx):
                raise RuntimeError("this policy refuses to build")

            KILLER = AlgoEntry(id="killer", description="kills its worker", build=build, splits=())
            FAILER = AlgoEntry(id="failer", description="raises", build=fail, splits=())
            """)},
        {"offbench.algorithms": {"killer": "killer_mod:KILLER", "failer": "killer_mod:FAILER"}},
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
    done = _offbench("run", "--env", "Faces-v0", "--algo", "killer,failer,all-cloud", "--seeds", "0", "--num-traces", "2",
                     "--trials", "1", "--budget-fracs", "1.0", "--out", str(tmp_path / "r"), "--executor", "ray",
                     "--workers", "2", env=env)
    assert done.returncode == 1, done.stderr
    assert "Faces-v0__killer__seed0" in done.stdout and "its Ray worker died" in done.stdout
    assert "this policy refuses to build" in done.stdout
    assert (tmp_path / "r").glob("*all-cloud*/episodes.parquet")
    assert len(list((tmp_path / "r").glob("*/episodes.parquet"))) == 3  # all-cloud and the two references


def test_without_ray_the_error_names_the_extra(tmp_path):
    script = (
        "import sys; sys.modules['ray'] = None\n"
        "from offbench.cli import main\n"
        f"sys.exit(main(['run', '--env', 'Faces-v0', '--algo', 'all-robot', '--out', {str(tmp_path / 'o')!r}, '--executor', 'ray']))\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and 'pip install -e ".[ray]"' in lines[0], done.stderr
    assert not (tmp_path / "o").exists()
