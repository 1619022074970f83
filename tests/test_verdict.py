"""The verdict per scenario: separated intervals of the best learner and the best heuristic, and
learners that end on a constant policy."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from offbench.verdict import constant_runs, verdict_table

TRACES = 8


def _run(algo: str, seed: int, returns: float, *, cloud: float = 2.0, robot: float = 10.0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    values = returns + rng.normal(0.0, 0.5, TRACES)
    return pd.DataFrame({
        "run_id": f"E-v0__{algo}__seed{seed}", "env_id": "E-v0", "env_config": "", "protocol": "P", "algo": algo,
        "seed": seed, "trace_id": np.arange(TRACES), "budget_frac": 0.5, "trial": 0, "return": values,
        "loss_term": values, "cost_term": 0.0, "cloud_queries": cloud, "robot_queries": robot, "decisions": 20,
        "accuracy": 0.5,
    })


def _grid(learner_return: float, *, learner_cloud: float = 2.0) -> tuple[pd.DataFrame, dict]:
    parts, runs = [], {}
    for seed in range(3):
        parts += [
            _run("all-robot", seed, -100.0, cloud=0.0, robot=20.0),
            _run("oracle", seed, 0.0),
            _run("periodic", seed, -50.0),
            _run("ppo", seed, learner_return + 2.0 * seed, cloud=learner_cloud),
        ]
        runs[f"E-v0__ppo__seed{seed}"] = {"train": {"frames": 1000, "seconds": 1.0}, "train_budget": {"name": "quick"}}
    return pd.concat(parts, ignore_index=True), runs


def test_a_learner_whose_interval_clears_the_heuristic_is_separated() -> None:
    episodes, runs = _grid(-30.0)
    row = verdict_table(episodes, runs, reps=200).iloc[0]
    assert (row["best_learner"], row["best_heuristic"]) == ("ppo", "periodic")  # the oracle is no heuristic
    assert row["learner_iqm_low"] > row["heuristic_iqm_high"] and bool(row["separated"])
    assert bool(row["heuristic_beats_robot"]) and row["constant_learners"] == ""


def test_a_learner_below_the_heuristic_is_not_separated() -> None:
    episodes, runs = _grid(-60.0)
    row = verdict_table(episodes, runs, reps=200).iloc[0]
    assert row["best_heuristic"] == "periodic" and not bool(row["separated"])


def test_constant_learners_are_named() -> None:
    episodes, runs = _grid(-100.0, learner_cloud=0.0)
    row = verdict_table(episodes, runs, reps=200).iloc[0]
    assert row["constant_learners"] == "ppo (3 never ask the cloud, of 3 runs)"
    flags = constant_runs(episodes).set_index("algo")
    assert bool(flags.loc["all-robot", "always_robot"].all()) and not bool(flags.loc["periodic", "never_cloud"].any())


def test_missing_columns_are_named() -> None:
    episodes, _ = _grid(-30.0)
    with pytest.raises(ValueError, match=r"lacks column\(s\) \['decisions'\]"):
        constant_runs(episodes.drop(columns="decisions"))


def test_the_targets_script_leaves_out_blocks_without_references_and_says_partial_ones() -> None:
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "targets.py"
    spec = importlib.util.spec_from_file_location("targets_script", path)
    targets = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(targets)
    episodes, _ = _grid(-30.0)
    running = _run("ppo", 0, -30.0).assign(env_id="F-v0", run_id="F-v0__ppo__seed0")  # a grid still running
    partial = episodes[~((episodes["algo"] == "periodic") & (episodes["seed"] > 0))]
    kept, notes = targets._complete_blocks(pd.concat([partial, running], ignore_index=True))
    assert set(kept["env_id"]) == {"E-v0"}
    assert notes == ["E-v0 is partial: periodic 1 of 3 seeds", "F-v0 left out: no all-robot or oracle runs yet"]
