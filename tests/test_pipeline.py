"""The pipeline: run directories, resume, failures, determinism, pairing, workers."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pandas as pd
import pytest
import torch

from offbench.evaluation import EvalProtocol
from offbench.pipeline import Cell, CheckedCell, check_cells, run_cell, run_grid
from offbench.registry import AlgoEntry, algo_registry
from offbench.results import load_episodes
from offbench.schema import EPISODE_COLUMNS
from offbench.scores import add_normalized_score, summary_table

SMALL = EvalProtocol(num_traces=6, budget_fracs=(0.1, 0.5, 1.0), trials=2)
TINY = EvalProtocol(num_traces=3, budget_fracs=(0.2,), trials=10)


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


@pytest.mark.slow
@pytest.mark.subprocess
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


@pytest.mark.slow
@pytest.mark.subprocess
def test_workers_give_the_same_results(tmp_path):
    cells = [_cell("random", seed=1), _cell("all-robot"), _cell("oracle")]
    run_grid(cells, tmp_path / "serial", workers=1)
    run_grid(cells, tmp_path / "parallel", workers=2)
    serial = load_episodes(tmp_path / "serial")[0].sort_values(["algo", "episode"]).reset_index(drop=True)
    parallel = load_episodes(tmp_path / "parallel")[0].sort_values(["algo", "episode"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(serial, parallel)


@pytest.mark.slow
@pytest.mark.subprocess
def test_parallel_runs_start_the_longest_cells_first_and_return_outcomes_in_grid_order(tmp_path):
    from offbench.checking import dispatch_order

    cells = [
        _cell("random"),
        Cell("Faces-v0", "dqn", seed=0, algo_options={"frames": 100_000}),
        _cell("all-robot"),
        Cell("Faces-v0", "ppo", seed=0, algo_options={"frames": 300_000}),
        Cell("Faces-v0", "dqn", seed=1, algo_options={"frames": 100_000}),
        Cell("Faces-v0", "no-such-policy", seed=0),
    ]
    checked = check_cells(cells[:5])
    # Training cells by expected time (frames), ties in grid order; then the rest in grid order.
    assert dispatch_order(cells) == [3, 1, 4, 0, 2, 5]
    assert dispatch_order(checked) == [3, 1, 4, 0, 2]
    small = [_cell("random", seed=1), _cell("all-robot"), _cell("oracle")]
    outcomes = run_grid(small, tmp_path, workers=2)
    assert [o.cell for o in outcomes] == small


def test_the_local_pool_submits_cells_in_dispatch_order(tmp_path, monkeypatch):
    """run_grid hands cells to its workers longest first (an in-process pool records the order)."""
    from concurrent.futures import Future

    import offbench.executors as executors

    submitted = []

    class RecordingPool:
        def __init__(self, *args, **kwargs):
            pass

        def submit(self, fn, *args, **kwargs):
            submitted.append(args[0].cell if isinstance(args[0], CheckedCell) else args[0])
            future = Future()
            future.set_result(fn(*args, **kwargs))
            return future

        def shutdown(self, *args, **kwargs):
            pass

    monkeypatch.setattr(executors, "ProcessPoolExecutor", RecordingPool)
    cells = [_cell("all-robot"), Cell("Faces-v0", "ppo", seed=0, algo_options={"frames": 1024, "num_envs": 8,
                                                                             "rollout": 16}), _cell("oracle")]
    outcomes = run_grid(cells, tmp_path, workers=2)
    assert submitted == [cells[1], cells[0], cells[2]]
    assert [o.cell for o in outcomes] == cells and all(o.status == "ok" for o in outcomes)


def test_normalized_score_pairs_episodes(tmp_path):
    run_grid([_cell("all-robot"), _cell("oracle"), _cell("all-cloud")], tmp_path)
    episodes = add_normalized_score(load_episodes(tmp_path)[0])
    by_algo = episodes.groupby("algo")["episode_score"]
    assert by_algo.min()["oracle"] == pytest.approx(1.0) and by_algo.max()["oracle"] == pytest.approx(1.0)
    assert by_algo.max()["all-robot"] == pytest.approx(0.0)
    one = episodes[(episodes.algo == "all-cloud")].iloc[0]
    ref = episodes.set_index(["algo", "trace_id", "budget_frac", "trial"])["return"]
    key = (one.trace_id, one.budget_frac, one.trial)
    expected = (one["return"] - ref[("all-robot", *key)]) / (ref[("oracle", *key)] - ref[("all-robot", *key)])
    assert one["episode_score"] == pytest.approx(expected)
    assert (one["robot_return"], one["oracle_return"]) == (ref[("all-robot", *key)], ref[("oracle", *key)])
    table = summary_table(episodes)
    assert table.iloc[0].algo == "oracle"
    assert table.set_index("algo").loc["all-robot", "score"] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="no oracle episodes"):
        add_normalized_score(episodes[episodes.algo != "oracle"])


def test_check_cells_rejects_bad_input_before_work():
    with pytest.raises(KeyError, match="did you mean all-robot"):
        check_cells([_cell("all-robots")])
    with pytest.raises(ValueError, match="has no option"):
        check_cells([_cell("threshold", algo_options={"treshold": 0.5})])
    with pytest.raises(ValueError, match="has no option .rewrd.; did you mean reward"):
        check_cells([_cell("all-robot", env_options={"rewrd": "paper-text"})])
    with pytest.raises(ValueError, match="outside"):
        EvalProtocol(budget_fracs=(0.0, 0.5))
    with pytest.raises(ValueError, match="asks for 500"):
        check_cells([Cell("Faces-v0", "all-robot", protocol=EvalProtocol(num_traces=500))])


def test_tuning_uses_validation_traces_never_test(tmp_path, monkeypatch):
    import offbench.context as context

    cell = _cell("threshold", algo_options={"step": 0.25})
    fingerprint = check_cells([cell])[0].fingerprint
    splits = []
    real = context.make_env

    def spy(env_id, **kwargs):
        splits.append(kwargs.get("split"))
        return real(env_id, **kwargs)

    monkeypatch.setattr(context, "make_env", spy)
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


# ----------------------------------------------------------------------------- action checks
class _Emit(torch.nn.Module):
    """A policy network that returns whatever ``make(obs, mask)`` returns as its action."""

    def __init__(self, make):
        super().__init__()
        self.make = make

    def forward(self, obs, mask):
        return self.make(obs, mask)


def _register_emitter(algo_id, make):
    from tensordict.nn import TensorDictModule

    def build(ctx):
        module = _Emit(make)
        return TensorDictModule(module, in_keys=["observation", "action_mask"], out_keys=["action"])

    return algo_registry.register(AlgoEntry(id=algo_id, description="test", build=build, splits=()))


@pytest.mark.parametrize(
    "make,message",
    [
        (lambda obs, mask: torch.full(mask.shape[:-1], 7), r"returned action value\(s\) \[7\]; valid actions are 0..3"),
        (lambda obs, mask: torch.nn.functional.one_hot(torch.full(mask.shape[:-1], 2), 4), r"of shape \[3, 4\]; expected \[3\]"),
        (lambda obs, mask: torch.full(mask.shape[:-1], 2.0), r"dtype torch.float32"),
        (lambda obs, mask: torch.full((*mask.shape[:-1], 1), 2), r"shape \[3, 1\]; expected \[3\]"),
        (lambda obs, mask: torch.full(mask.shape[:-1], -1), r"value\(s\) \[-1\]"),
    ],
    ids=["out-of-range", "one-hot", "float", "trailing-dim", "negative"],
)
def test_invalid_actions_fail_the_cell_naming_the_policy(tmp_path, make, message):
    _register_emitter("bad-actions", make)
    try:
        outcome = run_cell(Cell("Faces-v0", "bad-actions", protocol=TINY), tmp_path)
    finally:
        algo_registry.unregister("bad-actions")
    assert outcome.status == "failed"
    assert "InvalidActionError: policy 'bad-actions'" in outcome.error
    assert re.search(message, outcome.error), outcome.error


def test_masked_actions_are_counted_per_episode(tmp_path):
    # Always reuse the robot cache: masked at t = 0 (it is empty), valid afterwards... never filled.
    _register_emitter("reuse-empty", lambda obs, mask: torch.zeros(mask.shape[:-1], dtype=torch.int64))
    try:
        bad = run_cell(Cell("Faces-v0", "reuse-empty", protocol=TINY), tmp_path)
    finally:
        algo_registry.unregister("reuse-empty")
    assert bad.status == "ok", bad.error
    table = pd.read_parquet(bad.run_dir / "episodes.parquet")
    # The robot cache is never filled, so every one of the 80 decisions is masked and scores wrong.
    assert (table["masked_actions"] == 80).all() and (table["accuracy"] == 0).all()
    good = run_cell(Cell("Faces-v0", "all-robot", protocol=TINY), tmp_path)
    assert (pd.read_parquet(good.run_dir / "episodes.parquet")["masked_actions"] == 0).all()


def test_every_registered_policy_but_the_oracle_gets_an_env_without_the_privileged_key():
    from offbench.context import build_context as _context

    cell = Cell("Faces-v0", "all-robot", protocol=TINY)
    for entry in algo_registry.entries():
        ctx = _context(cell, entry, {}, progress=False)
        keys = set(ctx.env.observation_spec.keys())
        assert ("privileged" in keys) == (entry.id == "oracle"), entry.id
        assert entry.privileged == (entry.id == "oracle")


# ----------------------------------------------------------------------------- resume
def _run_json(outcome):
    return json.loads((outcome.run_dir / "run.json").read_text())


@pytest.mark.slow
def test_resume_reruns_when_the_traces_behind_a_scenario_change(tmp_path):
    from offbench.cli import main

    traces = tmp_path / "traces.parquet"
    assert main(["traces", "export", "Faces-v0", "--split", "test", "--out", str(traces)]) == 0
    cells = [Cell("Faces-v0", algo, env_options={"traces": str(traces)}, protocol=TINY) for algo in ("all-robot", "oracle", "all-cloud")]
    first = run_grid(cells, tmp_path / "r")
    assert [o.status for o in first] == ["ok"] * 3
    assert [o.status for o in run_grid(cells, tmp_path / "r")] == ["skipped"] * 3
    # Another bank in the same file: every cell, references included, must be recomputed.
    assert main(["traces", "export", "Faces-v0", "--split", "test", "--out", str(traces), "--env-opt", "data_seed=1"]) == 0
    again = run_grid(cells, tmp_path / "r")
    assert [o.status for o in again] == ["ok"] * 3
    assert all("test traces changed" in o.note for o in again), [o.note for o in again]


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["truncate", "empty", "swap", "delete-run-json", "delete-table"])
def test_resume_reruns_damaged_results(tmp_path, damage):
    a = run_cell(Cell("Faces-v0", "all-robot", protocol=TINY), tmp_path)
    b = run_cell(Cell("Faces-v0", "all-cloud", protocol=TINY), tmp_path)
    table = a.run_dir / "episodes.parquet"
    if damage == "truncate":
        table.write_bytes(table.read_bytes()[: len(table.read_bytes()) // 2])
    elif damage == "empty":
        table.write_bytes(b"")
    elif damage == "swap":
        table.write_bytes((b.run_dir / "episodes.parquet").read_bytes())
    elif damage == "delete-run-json":
        (a.run_dir / "run.json").unlink()
    else:
        table.unlink()
    again = run_cell(Cell("Faces-v0", "all-robot", protocol=TINY), tmp_path)
    assert again.status == "ok" and again.note, again
    fresh = pd.read_parquet(again.run_dir / "episodes.parquet")
    assert set(fresh["algo"]) == {"all-robot"} and len(fresh) == TINY.num_episodes


def test_resume_reruns_when_a_plugin_changes_its_defaults(tmp_path):
    from offbench.baselines.heuristics import AllRobotPolicy

    def entry(default):
        return AlgoEntry(id="tunable", description="", build=lambda ctx: AllRobotPolicy(ctx.env),
                         defaults={"knob": default}, splits=())

    algo_registry.register(entry(1))
    try:
        assert run_cell(Cell("Faces-v0", "tunable", protocol=TINY), tmp_path).status == "ok"
        assert run_cell(Cell("Faces-v0", "tunable", protocol=TINY), tmp_path).status == "skipped"
    finally:
        algo_registry.unregister("tunable")
    algo_registry.register(entry(2))
    try:
        again = run_cell(Cell("Faces-v0", "tunable", protocol=TINY), tmp_path)
    finally:
        algo_registry.unregister("tunable")
    assert again.status == "ok" and "resolved algorithm config changed" in again.note


def test_a_failed_rerun_never_replaces_a_finished_result(tmp_path):
    from offbench.baselines.heuristics import AllRobotPolicy

    calls = {"n": 0}

    def build(ctx):
        calls["n"] += 1
        if calls["n"] > 1:
            raise RuntimeError("broken on the second run")
        return AllRobotPolicy(ctx.env)

    algo_registry.register(AlgoEntry(id="flaky", description="", build=build, splits=()))
    try:
        first = run_cell(Cell("Faces-v0", "flaky", protocol=TINY), tmp_path)
        before = (first.run_dir / "episodes.parquet").read_bytes()
        second = run_cell(Cell("Faces-v0", "flaky", protocol=TINY), tmp_path, resume=False)
    finally:
        algo_registry.unregister("flaky")
    assert first.status == "ok" and second.status == "failed" and second.kept_previous
    assert _run_json(second)["status"] == "ok"
    assert (second.run_dir / "episodes.parquet").read_bytes() == before
    failure = json.loads((second.run_dir / "last_failure.json").read_text())
    assert failure["status"] == "failed" and "broken on the second run" in failure["error"]
    # No staging directory or temporary file is left behind.
    assert not (tmp_path / ".staging").exists() or not list((tmp_path / ".staging").iterdir())
    assert not [p for p in second.run_dir.iterdir() if p.name.startswith(".")]


def test_every_split_a_cell_uses_is_validated_before_work(tmp_path):
    from offbench.cli import main
    from offbench.envs.traces import TraceFileError

    for split in ("test", "val"):
        assert main(["traces", "export", "Faces-v0", "--split", split, "--out", str(tmp_path / f"t_{split}.parquet")]) == 0
    (tmp_path / "t_val.parquet").write_bytes(b"not parquet")
    options = {"traces": str(tmp_path / "t_{split}.parquet")}
    # all-robot reads the test split only: fine. threshold tunes on val: refused up front.
    check_cells([Cell("Faces-v0", "all-robot", env_options=options, protocol=TINY)])
    with pytest.raises(TraceFileError, match=r"val split.*t_val.parquet"):
        check_cells([Cell("Faces-v0", "all-robot", env_options=options, protocol=TINY),
                     Cell("Faces-v0", "threshold", env_options=options, protocol=TINY)])
    assert not (tmp_path / "out").exists()
