"""The one aggregation: episodes paired within a block, a run's score as its normalised mean return, the
summary every leaderboard shows, and the order of scores as the order of mean returns."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from offbench import scores
from offbench.paired import MIN_GAIN
from offbench.stats import interquartile_mean

REPS = 300


def _episodes(algo: str, returns, *, seed: int = 0, env_id: str = "E-v0", env_config: str = "", protocol: str = "P",
              run_id: str | None = None, **columns) -> pd.DataFrame:
    """Episodes of one run: trace i, budget 0.5, trial 0, with the given returns."""
    returns = np.asarray(returns, dtype=float)
    n = len(returns)
    frame = pd.DataFrame({
        "run_id": run_id or f"{env_id}{env_config}{protocol}__{algo}__seed{seed}",
        "env_id": env_id, "env_config": env_config, "protocol": protocol, "algo": algo, "seed": seed,
        "trace_id": np.arange(n), "budget_frac": 0.5, "trial": 0, "return": returns,
        "loss_term": returns / 2, "cost_term": returns / 2, "cloud_queries": 1.0, "accuracy": 0.5,
    })
    for name, values in columns.items():
        frame[name] = values
    return frame


def _block(protocol: str = "P", env_config: str = "", robot: float = -100.0, oracle: float = 0.0, **kw) -> list[pd.DataFrame]:
    return [
        _episodes("all-robot", [robot] * 4, protocol=protocol, env_config=env_config, **kw),
        _episodes("oracle", [oracle] * 4, protocol=protocol, env_config=env_config, **kw),
    ]


# ------------------------------------------------------------------------ pairing
def test_scores_pair_only_within_one_protocol():
    # The same env and episodes under two protocols, with different references: each policy is
    # scored against the references of its own protocol.
    frame = pd.concat([
        *_block("A", robot=-100.0, oracle=0.0), _episodes("x", [-50.0] * 4, protocol="A"),
        *_block("B", robot=-200.0, oracle=-100.0), _episodes("x", [-150.0] * 4, protocol="B"),
        _episodes("y", [-100.0] * 4, protocol="B"),
    ], ignore_index=True)
    scored = scores.add_normalized_score(frame)
    x = scored[scored.algo == "x"].set_index("protocol")
    assert x.loc["A", "robot_return"].tolist() == [-100.0] * 4 and x.loc["B", "robot_return"].tolist() == [-200.0] * 4
    assert x.loc["A", "oracle_return"].tolist() == [0.0] * 4 and x.loc["B", "oracle_return"].tolist() == [-100.0] * 4
    assert x.loc["A", "episode_score"].tolist() == [0.5] * 4 and x.loc["B", "episode_score"].tolist() == [0.5] * 4
    runs = scores.run_table(scored).set_index(["protocol", "algo"])["score"]
    assert (runs[("A", "x")], runs[("B", "x")], runs[("B", "y")]) == (0.5, 0.5, 1.0)
    assert list(scores.PAIR_KEYS[:3]) == ["env_id", "env_config", "protocol"]


def test_tables_without_protocol_count_as_one_protocol():
    frame = pd.concat([*_block(), _episodes("x", [-25.0] * 4)], ignore_index=True).drop(columns=["protocol", "env_config"])
    scored = scores.add_normalized_score(frame)
    assert set(scored["protocol"]) == {""} and set(scored["env_config"]) == {""}
    assert scored.loc[scored.algo == "x", "episode_score"].tolist() == [0.75] * 4
    table = scores.summary_table(frame, reps=REPS)
    assert set(table["protocol"]) == {""}


def test_a_block_without_references_is_named():
    frame = pd.concat([*_block("A"), _episodes("x", [-1.0] * 4, protocol="B"), _episodes("all-robot", [-9.0] * 4, protocol="B")],
                      ignore_index=True)
    with pytest.raises(ValueError, match="no oracle episodes for E-v0, protocol B"):
        scores.add_normalized_score(frame)
    # References on other traces than the policy's: the unpaired episodes are named, not dropped.
    other = pd.concat([*_block("A"), _episodes("x", [-1.0] * 5, protocol="A")], ignore_index=True)
    with pytest.raises(ValueError, match="missing for some episodes of E-v0, protocol A"):
        scores.add_normalized_score(other)


def _varying_block(robot, oracle, **kw) -> list[pd.DataFrame]:
    """References whose returns differ from episode to episode."""
    return [_episodes("all-robot", robot, **kw), _episodes("oracle", oracle, **kw)]


# ------------------------------------------------------- the score: normalised mean return
def test_a_run_scores_its_normalised_mean_return():
    robot, oracle = [-10.0, -100.0, -40.0, -60.0], [-9.0, 0.0, -20.0, -30.0]
    x = [-20.0, -50.0, -30.0, -45.0]
    frame = pd.concat([*_varying_block(robot, oracle), _episodes("x", x)], ignore_index=True)
    runs = scores.run_table(scores.add_normalized_score(frame)).set_index("algo")
    expected = (np.mean(x) - np.mean(robot)) / (np.mean(oracle) - np.mean(robot))
    assert runs.loc["x", "score"] == pytest.approx(expected)
    assert (runs.loc["x", "mean_return"], runs.loc["x", "mean_robot_return"], runs.loc["x", "mean_oracle_return"]) == \
        pytest.approx((np.mean(x), np.mean(robot), np.mean(oracle)))
    # The references score exactly 0 and 1, not approximately.
    assert (runs.loc["all-robot", "score"], runs.loc["oracle", "score"]) == (0.0, 1.0)
    row = scores.summary_table(frame, reps=REPS).set_index("algo").loc["x"]
    assert row["score"] == pytest.approx(expected) and row["iqm"] == pytest.approx(expected)


def test_a_policy_better_than_the_robot_on_average_scores_above_zero():
    # The Lidar-v0 case (all-cloud, seed 0): x loses badly on episodes where the oracle gains little
    # and wins on those where it gains a lot. The mean of per-episode ratios is negative and would
    # rank x below all-robot; the normalised mean return is positive, as x's mean return is higher.
    robot = [-10.0, -10.0, -10.0, -300.0]
    oracle = [-9.0, -9.0, -9.0, -100.0]
    x = [-12.0, -12.0, -12.0, -150.0]
    frame = pd.concat([*_varying_block(robot, oracle), _episodes("x", x)], ignore_index=True)
    scored = scores.add_normalized_score(frame)
    assert scored.loc[scored.algo == "x", "episode_score"].mean() < 0  # (-2 -2 -2 + 0.75) / 4
    assert np.mean(x) > np.mean(robot)
    table = scores.summary_table(frame, reps=REPS).set_index("algo")
    expected = (np.mean(x) - np.mean(robot)) / (np.mean(oracle) - np.mean(robot))  # 144 / 203
    assert table.loc["x", "score"] == pytest.approx(expected) and table.loc["x", "score"] > 0
    assert list(table.index) == ["oracle", "x", "all-robot"]


def test_the_oracle_gaining_nothing_leaves_the_score_undefined():
    # The oracle's mean return equals all-robot's: no gain to normalise by, for every run of the block.
    frame = pd.concat([*_block(robot=-10.0, oracle=-10.0), _episodes("x", [-5.0] * 4)], ignore_index=True)
    assert scores.run_table(scores.add_normalized_score(frame)).empty
    table = scores.summary_table(frame, reps=REPS).set_index("algo")
    assert table.loc["x", "scored"] == 0 and table.loc["x", "episodes"] == 4
    assert np.isnan(table.loc["x", "iqm"]) and np.isnan(table.loc["x", "score"]) and np.isnan(table.loc["x", "score_low"])
    assert table.loc["x", "mean_return"] == -5.0
    # A gain within MIN_GAIN counts as none.
    tiny = pd.concat([*_block(robot=-10.0, oracle=-10.0 + MIN_GAIN / 2), _episodes("x", [-5.0] * 4)], ignore_index=True)
    assert np.isnan(scores.summary_table(tiny, reps=REPS).set_index("algo").loc["x", "score"])


def test_episodes_where_the_oracle_gains_nothing_still_count_in_the_score():
    # The oracle gains nothing on two episodes: their per-episode ratio is undefined, but the run's
    # mean return is over every episode, so they count (x lost 10 on one of them).
    robot, oracle, x = [-10.0, -10.0, -100.0, -100.0], [-10.0, -10.0, 0.0, 0.0], [-20.0, -10.0, -50.0, -50.0]
    frame = pd.concat([*_varying_block(robot, oracle), _episodes("x", x)], ignore_index=True)
    scored = scores.add_normalized_score(frame)
    assert scored.loc[scored.algo == "x", "episode_score"].isna().tolist() == [True, True, False, False]
    row = scores.summary_table(frame, reps=REPS).set_index("algo").loc["x"]
    assert row["score"] == pytest.approx((-32.5 + 55.0) / (-5.0 + 55.0))
    assert row["scored"] == 4


def _ranks_agree(table: pd.DataFrame) -> None:
    """Within every block, score and mean return order the policies alike (ties alike too)."""
    for _, block in table.groupby(scores.BLOCK_KEYS):
        block = block[np.isfinite(block["score"])]
        score, ret = block["score"].to_numpy(), block["mean_return"].to_numpy()
        for i in range(len(block)):
            for j in range(len(block)):
                if abs(ret[i] - ret[j]) <= 1e-9:
                    assert score[i] == pytest.approx(score[j], abs=1e-12)
                else:
                    assert (score[i] > score[j]) == (ret[i] > ret[j]), (block["algo"].iloc[i], block["algo"].iloc[j])


def test_ranking_by_score_is_ranking_by_mean_return():
    rng = np.random.default_rng(3)
    robot = rng.uniform(-300.0, -10.0, size=8)
    oracle = robot + rng.exponential(30.0, size=8) * (rng.random(8) < 0.7)  # no gain on some episodes
    kw = {"protocol": "Q"}
    frame = [*_varying_block(robot, oracle, **kw)]
    for algo in ("a", "b", "c", "d", "e"):
        for seed in range(3):
            frame.append(_episodes(algo, robot + rng.normal(0.0, 40.0, size=8), seed=seed, **kw))
    frame = pd.concat(frame, ignore_index=True)
    table = scores.summary_table(frame, reps=REPS)
    _ranks_agree(table)
    # The IQM over runs is the IQM of the runs' mean returns, normalised by the same references.
    runs = scores.run_table(scores.add_normalized_score(frame))
    gain = oracle.mean() - robot.mean()
    for algo, mine in runs.groupby("algo"):
        iqm = table.set_index("algo").loc[algo, "iqm"]
        assert iqm == pytest.approx((interquartile_mean(mine["mean_return"]) - robot.mean()) / gain)


@pytest.fixture(scope="module")
def baseline_grid(tmp_path_factory):
    """Every registered policy that does not learn, on every env of the default grid, tiny protocol."""
    from offbench.evaluation import EvalProtocol
    from offbench.grid import DEFAULT_ENVS
    from offbench.pipeline import Cell, run_grid
    from offbench.registry import algo_registry
    from offbench.results import load_results

    protocol = EvalProtocol(num_traces=4, budget_fracs=(0.2, 1.0), trials=2)
    algos = [e.id for e in algo_registry.entries() if not e.learns]
    seeds = {"random": (0, 1)}
    root = tmp_path_factory.mktemp("baselines")
    cells = [Cell(env, a, seed=s, protocol=protocol) for env in DEFAULT_ENVS for a in algos for s in seeds.get(a, (0,))]
    outcomes = run_grid(cells, root)
    assert all(o.status == "ok" for o in outcomes), [o.error for o in outcomes]
    return load_results(root)


@pytest.mark.slow
def test_ranking_by_score_is_ranking_by_mean_return_on_the_default_grid(baseline_grid):
    table = scores.summary_table(baseline_grid.episodes, baseline_grid.runs, reps=REPS)
    from offbench.grid import DEFAULT_ENVS

    assert set(table["env_id"]) == set(DEFAULT_ENVS)
    assert table.groupby("env_id")["algo"].nunique().min() >= 10
    _ranks_agree(table)
    for _, block in table.groupby(scores.BLOCK_KEYS):
        refs = block.set_index("algo")
        assert (refs.loc["all-robot", "score"], refs.loc["oracle", "score"]) == (0.0, 1.0)


# ------------------------------------------------------------------------ summary
def test_summary_numbers_by_hand():
    seeds = {0: [-50.0, -50.0, -10.0, -90.0], 1: [-20.0, -20.0, -20.0, -20.0], 2: [-100.0, 0.0, -100.0, 0.0]}
    frame = pd.concat([*_block(), *[_episodes("x", r, seed=s) for s, r in seeds.items()]], ignore_index=True)
    frame.loc[frame.algo == "x", "accuracy"] = np.linspace(0, 1, 12)
    table = scores.summary_table(frame, reps=REPS)
    assert list(table.columns) == list(scores.SUMMARY_COLUMNS)
    assert list(table["algo"]) == ["oracle", "x", "all-robot"]  # best IQM first
    row = table.set_index("algo").loc["x"]
    per_run = np.array([(np.mean(r) + 100.0) / 100.0 for r in seeds.values()])  # 0.5, 0.8, 0.5
    assert (row["runs"], row["seeds"], row["seed_list"], row["episodes"], row["scored"]) == (3, 3, "0,1,2", 12, 12)
    assert row["score"] == pytest.approx(per_run.mean())
    assert row["iqm"] == pytest.approx(interquartile_mean(per_run))
    assert row["score_low"] <= row["score"] <= row["score_high"] and row["score_high"] - row["score_low"] > 0
    assert row["iqm_low"] <= row["iqm"] <= row["iqm_high"]
    assert row["mean_return"] == pytest.approx(np.mean([v for r in seeds.values() for v in r]))
    assert row["median_return"] == pytest.approx(np.median([v for r in seeds.values() for v in r]))
    assert row["accuracy"] == pytest.approx(0.5)
    assert row["loss_term"] == pytest.approx(row["mean_return"] / 2)
    # Intervals over runs: the deterministic references have one run, so a zero-width interval.
    oracle = table.set_index("algo").loc["oracle"]
    assert (oracle["iqm"], oracle["iqm_low"], oracle["iqm_high"]) == (1.0, 1.0, 1.0)


def test_summary_never_pools_env_options_or_protocols():
    frame = pd.concat([
        *_block("A"), _episodes("x", [-50.0] * 4, protocol="A"),
        *_block("B"), _episodes("x", [-10.0] * 4, protocol="B"),
        *_block("A", env_config='{"k":1}'), _episodes("x", [-90.0] * 4, protocol="A", env_config='{"k":1}'),
    ], ignore_index=True)
    table = scores.summary_table(frame, reps=REPS)
    x = table[table.algo == "x"].set_index(["env_config", "protocol"])["score"]
    assert x.to_dict() == pytest.approx({("", "A"): 0.5, ("", "B"): 0.9, ('{"k":1}', "A"): 0.1})
    assert len(table) == 9 and (table.groupby(scores.BLOCK_KEYS).size() == 3).all()


def test_summary_is_seeded():
    values = np.random.default_rng(0).uniform(-100.0, 0.0, size=(8, 4))
    frame = pd.concat([*_block(), *[_episodes("x", values[s], seed=s) for s in range(8)]], ignore_index=True)
    first = scores.summary_table(frame, seed=3, reps=REPS)
    pd.testing.assert_frame_equal(first, scores.summary_table(frame, seed=3, reps=REPS))
    other = scores.summary_table(frame, seed=4, reps=REPS)
    assert not np.allclose(first["score_low"], other["score_low"]) or not np.allclose(first["iqm_high"], other["iqm_high"])


def test_masked_actions_are_counted_and_missing_ones_are_unknown():
    frame = pd.concat([*_block(), _episodes("x", [-5.0] * 4, masked_actions=[0, 2, 0, 4]),
                       _episodes("y", [-5.0] * 4, masked_actions=0)], ignore_index=True)
    row = scores.summary_table(frame, reps=REPS).set_index("algo")
    assert row.loc["x", "masked_actions"] == 1.5 and row.loc["x", "masked_episodes"] == 2 and row.loc["x", "masked"]
    assert row.loc["y", "masked_actions"] == 0 and row.loc["y", "masked_episodes"] == 0 and not row.loc["y", "masked"]
    # The references' tables (older) lack the column: unknown, not zero.
    assert np.isnan(row.loc["oracle", "masked_actions"])


def test_training_budget_columns_and_old_runs():
    frame = pd.concat([*_block(), *[_episodes("learner", [-5.0] * 4, seed=s) for s in range(3)],
                       _episodes("old", [-5.0] * 4)], ignore_index=True)
    runs = {
        "E-v0P__learner__seed0": {"train": {"frames": 1000, "seconds": 10.0, "frames_per_s": 100.0, "time_limit_hit": False},
                                  "train_budget": {"name": "quick", "frames": 1000, "time_limit": 600}},
        "E-v0P__learner__seed1": {"train": {"frames": 500, "seconds": 600.0, "frames_per_s": 0.8, "time_limit_hit": True},
                                  "train_budget": {"name": "quick", "frames": 1000, "time_limit": 600}},
        "E-v0P__learner__seed2": {"train": {"frames": 1000, "seconds": 12.0}},  # written before the new keys
        "E-v0P__old__seed0": {"train": {"frames": 2000}},
        "E-v0P__oracle__seed0": {"status": "ok"},
    }
    table = scores.summary_table(frame, runs, reps=REPS).set_index("algo")
    learner = table.loc["learner"]
    assert bool(learner["learned"]) and learner["train_budget"] == "quick, unknown"
    assert learner["train_frames"] == pytest.approx(2500 / 3)
    assert (learner["time_limit_hit"], learner["time_limit_known"]) == (1, 2)
    old = table.loc["old"]
    assert bool(old["learned"]) and old["train_budget"] == "unknown" and old["time_limit_known"] == 0
    assert old["train_frames"] == 2000 and np.isnan(old["train_frames_per_s"])
    assert not bool(table.loc["oracle", "learned"]) and np.isnan(table.loc["oracle", "train_frames"])
    # Without run.json records nothing counts as learned, and nothing crashes.
    assert not scores.summary_table(frame, reps=REPS)["learned"].any()


def test_training_budget_of_one_run():
    assert scores.training_budget(None) == scores.TrainingBudget(learned=False)
    assert scores.training_budget({"status": "ok"}).learned is False
    budget = scores.training_budget({"train": {"frames": 7, "time_limit_hit": True}, "train_budget": {"name": "custom"}})
    assert (budget.learned, budget.name, budget.frames, budget.time_limit_hit) == (True, "custom", 7.0, True)


def test_overall_table_is_stratified_over_blocks():
    frame = pd.concat([
        *_block("A"), _episodes("x", [-50.0] * 4, protocol="A"), _episodes("x", [-40.0] * 4, protocol="A", seed=1),
        *_block("B"), _episodes("x", [-10.0] * 4, protocol="B"), _episodes("only-b", [-10.0] * 4, protocol="B"),
    ], ignore_index=True)
    runs = scores.run_table(scores.add_normalized_score(frame))
    assert set(runs["block"]) == {"E-v0, protocol A", "E-v0, protocol B"}
    overall = scores.overall_table(runs, reps=REPS).set_index("algo")
    assert "only-b" not in overall.index  # not in every block
    assert (overall.loc["x", "runs"], overall.loc["x", "strata"]) == (3, 2)
    assert overall.loc["x", "mean"] == pytest.approx(np.mean([0.5, 0.6, 0.9]))
    # Resampling within blocks: block B's single run is fixed, so the interval comes from block A alone.
    assert overall.loc["x", "mean_low"] == pytest.approx((0.5 + 0.5 + 0.9) / 3)
    assert overall.loc["x", "mean_high"] == pytest.approx((0.6 + 0.6 + 0.9) / 3)
    assert scores.overall_table(runs[runs.block == "E-v0, protocol A"], reps=REPS) is None


def test_block_label():
    assert scores.block_label("E-v0") == "E-v0"
    assert scores.block_label("E-v0", '{"a":1}', "4x[0.5]x1") == 'E-v0 {"a":1}, protocol 4x[0.5]x1'


@pytest.mark.slow
@pytest.mark.subprocess
def test_same_numbers_in_another_process_with_another_hash_seed(tmp_path):
    import os
    import subprocess
    import sys

    values = np.random.default_rng(1).uniform(-100.0, 0.0, size=(5, 4))
    frame = pd.concat([*_block(), *[_episodes(a, values[s], seed=s) for s in range(5) for a in ("x", "y")]],
                      ignore_index=True)
    frame.to_parquet(tmp_path / "episodes.parquet")
    script = ("import sys, pandas as pd; from offbench.scores import summary_table;"
              "summary_table(pd.read_parquet(sys.argv[1]), seed=7, reps=300).to_csv(sys.argv[2], index=False)")
    outputs = []
    for hash_seed in ("1", "4242"):
        out = tmp_path / f"summary{hash_seed}.csv"
        done = subprocess.run([sys.executable, "-c", script, str(tmp_path / "episodes.parquet"), str(out)],
                              env={**os.environ, "PYTHONHASHSEED": hash_seed}, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        outputs.append(out.read_text())
    assert outputs[0] == outputs[1]
    assert pd.read_csv(tmp_path / "summary1.csv")["iqm_low"].notna().all()
