"""The command line end to end on small grids, and its errors on bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from offbench.cli import main
from offbench.results import load_episodes

SMALL = ["--num-traces", "5", "--trials", "2", "--budget-fracs", "0.2,1.0"]


def _offbench(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "offbench.cli", *args], capture_output=True, text=True, cwd=cwd
    )


@pytest.mark.slow
@pytest.mark.subprocess
def test_run_small_grid_end_to_end(tmp_path):
    out = tmp_path / "results"
    done = _offbench("run", "--env", "Faces-v0", "--algo", "random,all-cloud", "--seeds", "0,1", "--out", str(out), *SMALL)
    assert done.returncode == 0, done.stderr
    # References are added so the score can be computed, and the summary says so.
    assert "all-robot (reference)" in done.stdout and "oracle (reference)" in done.stdout
    assert "Faces-v0" in done.stdout and "score" in done.stdout
    episodes, failed = load_episodes(out)
    assert not failed
    assert set(episodes.algo) == {"random", "all-cloud", "all-robot", "oracle"}
    assert len(episodes[episodes.algo == "random"]) == 2 * 2 * 5 * 2
    again = _offbench("run", "--env", "Faces-v0", "--algo", "random,all-cloud", "--seeds", "0,1", "--out", str(out), *SMALL)
    assert again.returncode == 0 and again.stdout.count("skipped (finished before)") == 6


def test_run_grid_file(tmp_path):
    grid = tmp_path / "grid.toml"
    grid.write_text(
        f'envs = ["Faces-Staged-v0"]\nalgos = ["threshold", "oracle"]\nseeds = [2]\nout = "{tmp_path / "r"}"\n'
        "[protocol]\nnum_traces = 4\nbudget_fracs = [0.5]\ntrials = 1\n"
        "[algo_options.threshold]\nstep = 0.5\n"
    )
    assert main(["run", str(grid), "--quiet"]) == 0
    episodes, _ = load_episodes(tmp_path / "r")
    assert set(episodes.algo) == {"threshold", "oracle", "all-robot"}
    run = json.loads(next((tmp_path / "r").glob("*threshold*/run.json")).read_text())
    assert run["algo_config"]["step"] == 0.5


@pytest.mark.slow
@pytest.mark.subprocess
@pytest.mark.parametrize(
    "args,message",
    [
        (["run", "--env", "Face-v0"], "unknown env 'Face-v0'; did you mean Faces-v0"),
        (["run", "--algo", "orcale"], "did you mean oracle"),
        (["run", "--budget-fracs", "0.5,1.5"], "budget fraction 1.5 is outside (0, 1]"),
        (["run", "--seeds", "a,b"], "--seeds must be a comma-separated list of ints"),
        (["run", "missing.toml"], "grid file not found"),
        (["run", "--env-opt", "reward=paper-txt"], "got 'paper-txt'; did you mean paper-text"),
        (["traces", "export", "Faces-v9", "--out", "x.parquet"], "did you mean Faces-v0"),
    ],
)
def test_bad_input_fails_early_with_one_line(tmp_path, args, message):
    done = _offbench(*args, "--out", str(tmp_path / "out")) if args[0] == "run" else _offbench(*args, cwd=tmp_path)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("offbench: error:") and message in lines[0], done.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
@pytest.mark.subprocess
def test_bad_grid_files(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("envs = [\n")
    assert main(["run", str(bad)]) == 2
    bad.write_text('envz = ["Faces-v0"]\n')
    done = _offbench("run", str(bad))
    assert done.returncode == 2 and "unknown key(s) envz" in done.stderr


@pytest.mark.slow
@pytest.mark.subprocess
def test_workers_auto_is_every_cpu_of_the_process_and_bad_counts_are_refused(tmp_path):
    from offbench import api
    from offbench.grid import GridError, available_cpus, load_grid

    grid = tmp_path / "grid.toml"
    grid.write_text('envs = ["Faces-v0"]\nalgos = ["all-robot"]\nworkers = "auto"\n')
    assert load_grid(grid).workers == available_cpus() >= 1
    for bad in ("0", '"many"', "true", "1.5"):
        grid.write_text(f'envs = ["Faces-v0"]\nalgos = ["all-robot"]\nworkers = {bad}\n')
        with pytest.raises(GridError, match="workers must be an integer >= 1 or auto"):
            load_grid(grid)
    # The default benchmark (no ids, no grid file) runs on every CPU; chosen ids in one process.
    assert api.make_grid().workers == available_cpus()
    assert api.make_grid(envs=["Faces-v0"], algos=["all-robot"]).workers == 1
    assert api.make_grid(envs=["Faces-v0"], algos=["all-robot"], workers="auto").workers == available_cpus()
    done = _offbench("run", "--env", "Faces-v0", "--algo", "all-robot", "--workers", "two", "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and done.stderr.strip() == "offbench: error: --workers must be an integer >= 1 or auto, got 'two'"
    # A list of cells takes the same counts: 0 is refused, not run as one worker.
    from offbench.pipeline import Cell

    cells = [Cell("Faces-v0", "all-robot")]
    with pytest.raises(GridError, match="workers must be an integer >= 1 or auto, got 0"):
        api.run(cells, workers=0, out=tmp_path / "cells")
    protocol = ["--num-traces", "2", "--budget-fracs", "1.0", "--trials", "1", "--quiet"]
    assert main(["run", "--env", "Faces-v0", "--algo", "all-cloud", "--workers", "auto", "--out", str(tmp_path / "r"),
                 *protocol]) == 0
    assert set(load_episodes(tmp_path / "r")[0].algo) == {"all-cloud", "all-robot", "oracle"}


def test_workers_auto_leaves_each_cell_its_threads(monkeypatch, tmp_path):
    """auto divides the usable CPUs by the threads each cell runs on, and honours a cgroup quota."""
    import os

    from offbench import grid as grid_module

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(8)), raising=False)
    monkeypatch.setattr(grid_module, "_cgroup_cpu_quota", lambda: None)
    monkeypatch.delenv("OFFBENCH_NUM_THREADS", raising=False)
    assert grid_module.available_cpus() == 8
    monkeypatch.setenv("OFFBENCH_NUM_THREADS", "3")
    assert grid_module.available_cpus() == 2
    monkeypatch.setenv("OFFBENCH_NUM_THREADS", "16")
    assert grid_module.available_cpus() == 1
    monkeypatch.delenv("OFFBENCH_NUM_THREADS")
    monkeypatch.setattr(grid_module, "_cgroup_cpu_quota", lambda: 2.5)
    assert grid_module.available_cpus() == 2
    monkeypatch.undo()
    quota = tmp_path / "cpu.max"
    for text, cpus in (("250000 100000\n", 2.5), ("max 100000\n", None), ("garbage", None)):
        quota.write_text(text)
        assert grid_module._cgroup_cpu_quota(str(quota)) == cpus


@pytest.mark.slow
@pytest.mark.subprocess
def test_list_prints_registries():
    done = _offbench("list")
    assert done.returncode == 0
    for name in ("Faces-v0", "Faces-Staged-v0", "oracle", "budget-aware", "percentile"):
        assert name in done.stdout


def test_list_with_ids_shows_declared_options_and_refuses_unknown_ids(capsys):
    assert main(["list", "threshold", "Faces-v0"]) == 0
    out = capsys.readouterr().out
    assert "threshold (algorithm, from offbench" in out and "--algo-opt threshold.KEY=VALUE" in out
    assert "Faces-v0 (env, from offbench" in out and "--env-opt KEY=VALUE" in out
    # every declared option of each entry is listed, with its kind
    from offbench.registry import algo_registry, env_registry

    for key, option in algo_registry.get("threshold").option_schema().items():
        assert any(line.split()[:2] == [key, option.kind] for line in out.splitlines()), key
    from offbench.registry import RESERVED_ENV_OPTIONS

    env_keys = set(env_registry.get("Faces-v0").option_schema()) - set(RESERVED_ENV_OPTIONS)
    assert env_keys and all(f"    {key} " in out for key in env_keys)
    assert "    privileged " not in out  # reserved: offbench sets it, a user cannot
    assert main(["list", "thresold"]) == 2
    assert "did you mean threshold" in capsys.readouterr().err


def _recompute_all_robot(frame: pd.DataFrame, meta: dict) -> pd.Series:
    """All-robot returns computed from the traces file alone (docs/dynamics.md, paper protocol)."""
    reward = meta["reward"]
    wrong = (frame["robot_pred"] != frame["label"]).astype(float)
    step = -reward["alpha"] * wrong - reward["beta"] * reward["costs"][2]
    return step.groupby(frame["trace_id"]).sum()


def test_traces_export_holds_everything_to_recompute_returns(tmp_path):
    path = tmp_path / "faces_test.parquet"
    assert main(["traces", "export", "Faces-v0", "--split", "test", "--out", str(path)]) == 0
    meta = json.loads(pq.read_schema(path).metadata[b"offbench"])
    assert meta["env_id"] == "Faces-v0" and meta["protocol"] == "paper" and meta["horizon"] == 80
    assert meta["budget_rule"] == "N_budget = round(budget_frac * T)"
    assert meta["reward"]["costs"] == [0.0, 0.0, 1.0, 5.0]
    frame = pd.read_parquet(path)
    assert {"trace_id", "t", "label", "robot_pred", "robot_conf", "cloud_pred", "cloud_conf", "feat_frame_diff"} <= set(frame.columns)
    assert len(frame) == 100 * 80
    expected = _recompute_all_robot(frame, meta)

    out = tmp_path / "r"
    assert main(["run", "--env", "Faces-v0", "--algo", "all-robot", "--seeds", "0", "--out", str(out),
                 "--num-traces", "100", "--trials", "1", "--quiet"]) == 0
    episodes, _ = load_episodes(out)
    got = episodes[episodes.algo == "all-robot"].groupby("trace_id")["return"].first()
    np.testing.assert_allclose(got.sort_index().to_numpy(), expected.sort_index().to_numpy(), atol=1e-3)

    # The exported file replays through the env again: same returns from the file as from the generator.
    out2 = tmp_path / "r2"
    assert main(["run", "--env", "Faces-v0", "--algo", "all-robot", "--seeds", "0", "--out", str(out2),
                 "--num-traces", "100", "--trials", "1", "--env-opt", f"traces={path}", "--quiet"]) == 0
    replay, _ = load_episodes(out2)
    replay = replay[replay.algo == "all-robot"].sort_values("episode")["return"].to_numpy()
    np.testing.assert_allclose(replay, episodes[episodes.algo == "all-robot"].sort_values("episode")["return"].to_numpy())


def test_link_example_traces_are_written_in_mahimahi_format(tmp_path):
    from offbench.envs.links.mahimahi import read_mahimahi

    assert main(["traces", "link-examples", "--out", str(tmp_path), "--seconds", "2"]) == 0
    files = sorted(tmp_path.glob("*.mahi"))
    assert files
    for path in files:
        times = read_mahimahi(path)
        assert times.numel() > 0 and bool((times[1:] >= times[:-1]).all()) and int(times[-1]) <= 2000
