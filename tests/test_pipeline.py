"""The pipeline: run directories, resume, failures, determinism, pairing, workers."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pandas as pd
import pytest

from offbench.evaluation import EPISODE_COLUMNS, EvalProtocol
from offbench.pipeline import Cell, check_cells, run_cell, run_grid, validate_cells
from offbench.registry import AlgoEntry, algo_registry
from offbench.results import load_episodes
from offbench.scores import add_normalized_score, summary_table

SMALL = EvalProtocol(num_traces=6, budget_fracs=(0.1, 0.5, 1.0), trials=2)


def _cell(algo, seed=0, env="Faces-v0", **kw):
    return Cell(env, algo, seed=seed, protocol=SMALL, **kw)


def test_run_cell_writes_tables_and_metadata(tmp_path):
    outcome = run_cell(_cell("all-cloud"), tmp_path)
    assert outcome.status == "ok", outcome.error
    run = json.loads((outcome.run_dir / "run.json").read_text())
    assert run["status"] == "ok"
    assert run["config"]["protocol"]["trials"] == 2
    assert {"torch", "torchrl", "tensordict", "python", "offbench"} <= set(run["versions"])
    assert run["env"]["reward"]["preset"] == "paper-code"
    assert "eval_s" in run["timings"]
    episodes = pd.read_parquet(outcome.run_dir / "episodes.parquet")
    assert len(episodes) == SMALL.trials * SMALL.episodes_per_trial
    required = {"run_id", "env_id", "algo", "seed", "trace_id", "budget_frac", "budget", "trial",
                "return", "loss_term", "cost_term", "cloud_queries", "robot_queries", "accuracy"}
    assert required <= set(episodes.columns) and set(EPISODE_COLUMNS) <= set(episodes.columns)
    assert (episodes["return"] - episodes["loss_term"] - episodes["cost_term"]).abs().max() < 1e-3
    assert (episodes["cloud_queries"] <= episodes["budget"]).all()
    assert sorted(episodes["budget"].unique()) == [8, 40, 80]
    # No temporary files are left behind.
    assert not [p for p in outcome.run_dir.iterdir() if p.name.startswith(".")]


def test_rerun_skips_finished_cells_and_reruns_changed_ones(tmp_path):
    first = run_cell(_cell("all-robot"), tmp_path)
    mtime = (first.run_dir / "episodes.parquet").stat().st_mtime_ns
    again = run_cell(_cell("all-robot"), tmp_path)
    assert again.status == "skipped"
    assert (first.run_dir / "episodes.parquet").stat().st_mtime_ns == mtime
    changed = run_cell(_cell("all-robot", env_options={"reward": "paper-text"}), tmp_path)
    assert changed.status == "ok" and changed.run_dir != first.run_dir


def test_failed_cell_records_error_and_grid_goes_on(tmp_path):
    def broken(ctx):
        raise RuntimeError("this policy cannot be built")

    algo_registry.register(AlgoEntry(id="broken-policy", description="fails", build=broken))
    try:
        outcomes = run_grid([_cell("broken-policy"), _cell("all-robot"), _cell("oracle")], tmp_path)
    finally:
        algo_registry.unregister("broken-policy")
    assert [o.status for o in outcomes] == ["failed", "ok", "ok"]
    run = json.loads((outcomes[0].run_dir / "run.json").read_text())
    assert run["status"] == "failed" and "cannot be built" in run["error"]
    assert "Traceback" in run["traceback"]
    episodes, failed = load_episodes(tmp_path)
    assert set(episodes.algo) == {"all-robot", "oracle"} and len(failed) == 1
    # A rerun retries only the failed cell.
    algo_registry.register(AlgoEntry(id="broken-policy", description="fails", build=broken))
    try:
        again = run_grid([_cell("broken-policy"), _cell("all-robot")], tmp_path)
    finally:
        algo_registry.unregister("broken-policy")
    assert [o.status for o in again] == ["failed", "skipped"]


def test_same_seed_same_tables_and_trials(tmp_path):
    a = run_cell(_cell("random", seed=3), tmp_path / "a")
    b = run_cell(_cell("random", seed=3), tmp_path / "b")
    c = run_cell(_cell("random", seed=4), tmp_path / "c")
    ta, tb, tc = (pd.read_parquet(o.run_dir / "episodes.parquet") for o in (a, b, c))
    cols = [c for c in ta.columns if c != "run_id"]
    pd.testing.assert_frame_equal(ta[cols], tb[cols])
    assert not ta["return"].equals(tc["return"])
    # A stochastic policy differs between trials, a deterministic one does not.
    trials = ta.pivot_table(index=["trace_id", "budget_frac"], columns="trial", values="return")
    assert (trials[0] != trials[1]).any()
    d = pd.read_parquet(run_cell(_cell("all-cloud"), tmp_path / "d").run_dir / "episodes.parquet")
    trials = d.pivot_table(index=["trace_id", "budget_frac"], columns="trial", values="return")
    assert (trials[0] == trials[1]).all()


def test_same_tables_in_another_process_with_another_hash_seed(tmp_path):
    script = (
        "import sys; from offbench.pipeline import Cell, run_cell; from offbench.evaluation import EvalProtocol;"
        "p = EvalProtocol(num_traces=6, budget_fracs=(0.1, 0.5, 1.0), trials=2);"
        "print(run_cell(Cell('Faces-Staged-v0', 'random', seed=5, protocol=p), sys.argv[1]).status)"
    )
    tables = []
    for hash_seed in ("1", "12345"):
        out = tmp_path / hash_seed
        env = {**os.environ, "PYTHONHASHSEED": hash_seed}
        done = subprocess.run([sys.executable, "-c", script, str(out)], env=env, capture_output=True, text=True)
        assert done.stdout.strip().endswith("ok"), done.stderr
        tables.append(load_episodes(out)[0])
    pd.testing.assert_frame_equal(tables[0], tables[1])


def test_workers_give_the_same_results(tmp_path):
    cells = [_cell("random", seed=1), _cell("all-robot"), _cell("oracle")]
    run_grid(cells, tmp_path / "serial", workers=1)
    run_grid(cells, tmp_path / "parallel", workers=2)
    serial = load_episodes(tmp_path / "serial")[0].sort_values(["algo", "episode"]).reset_index(drop=True)
    parallel = load_episodes(tmp_path / "parallel")[0].sort_values(["algo", "episode"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(serial, parallel)


def test_normalized_score_pairs_episodes(tmp_path):
    run_grid([_cell("all-robot"), _cell("oracle"), _cell("all-cloud")], tmp_path)
    episodes = add_normalized_score(load_episodes(tmp_path)[0])
    by_algo = episodes.groupby("algo")["score"]
    assert by_algo.min()["oracle"] == pytest.approx(1.0) and by_algo.max()["oracle"] == pytest.approx(1.0)
    assert by_algo.max()["all-robot"] == pytest.approx(0.0)
    one = episodes[(episodes.algo == "all-cloud")].iloc[0]
    ref = episodes.set_index(["algo", "trace_id", "budget_frac", "trial"])["return"]
    key = (one.trace_id, one.budget_frac, one.trial)
    expected = (one["return"] - ref[("all-robot", *key)]) / (ref[("oracle", *key)] - ref[("all-robot", *key)])
    assert one["score"] == pytest.approx(expected)
    table = summary_table(episodes)
    assert table.iloc[0].algo == "oracle"
    assert table.set_index("algo").loc["all-robot", "score"] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="no oracle episodes"):
        add_normalized_score(episodes[episodes.algo != "oracle"])


def test_validate_cells_rejects_bad_input_before_work():
    with pytest.raises(KeyError, match="did you mean all-robot"):
        validate_cells([_cell("all-robots")])
    with pytest.raises(ValueError, match="has no option"):
        validate_cells([_cell("threshold", algo_options={"treshold": 0.5})])
    with pytest.raises(ValueError, match="has no option .rewrd.; did you mean reward"):
        validate_cells([_cell("all-robot", env_options={"rewrd": "paper-text"})])
    with pytest.raises(ValueError, match="outside"):
        EvalProtocol(budget_fracs=(0.0, 0.5))
    with pytest.raises(ValueError, match="asks for 500"):
        validate_cells([Cell("Faces-v0", "all-robot", protocol=EvalProtocol(num_traces=500))])


def test_tuning_uses_validation_traces_never_test(tmp_path, monkeypatch):
    import offbench.pipeline as pipeline

    cell = _cell("threshold", algo_options={"step": 0.25})
    fingerprint = check_cells([cell])[0].fingerprint
    splits = []
    real = pipeline.make_env

    def spy(env_id, **kwargs):
        splits.append(kwargs.get("split"))
        return real(env_id, **kwargs)

    monkeypatch.setattr(pipeline, "make_env", spy)
    outcome = run_cell(cell, tmp_path, fingerprint=fingerprint)
    assert outcome.status == "ok", outcome.error
    assert splits[0] == "test" and set(splits[1:]) == {"val"}
    run = json.loads((outcome.run_dir / "run.json").read_text())
    tuning = run["policy"]["tuning"]
    assert tuning["parameter"] == "threshold" and set(map(float, tuning["validation_returns"])) == {0.0, 0.25, 0.5, 0.75, 1.0}


def test_build_context_gives_only_the_declared_splits_and_never_test(tmp_path):
    seen = {}

    def build(ctx):
        for split in ("test", "train", "val"):
            try:
                ctx.make_env(split=split)
                seen[split] = "ok"
            except ValueError as exc:
                seen[split] = str(exc)
        from offbench.baselines.heuristics import AllRobotPolicy

        return AllRobotPolicy(ctx.env)

    algo_registry.register(AlgoEntry(id="split-probe", description="probe", build=build, splits=("val",)))
    try:
        outcome = run_cell(_cell("split-probe"), tmp_path)
    finally:
        algo_registry.unregister("split-probe")
    assert outcome.status == "ok", outcome.error
    assert seen["val"] == "ok"
    assert "asked for the test split" in seen["test"]
    assert "declares splits=val" in seen["train"]
