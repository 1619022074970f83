"""The leaderboard statistics against values worked out by hand, and their determinism."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import scipy.stats

from offbench import paired, stat_tables, stats


# ------------------------------------------------------------------ interquartile mean
def test_iqm_of_one_to_eight_is_the_mean_of_the_middle_four():
    assert stats.interquartile_mean(np.arange(1, 9)) == pytest.approx(4.5)  # mean(3, 4, 5, 6)


def test_iqm_trims_fractionally_below_four_values():
    # Three values hold 1/3 each; [1/4, 3/4] keeps 1/12 of the first and last and all of the middle.
    # Weights 1/6, 2/3, 1/6: 1/6 + 4/3 + 10/6 = 19/6 (the plain mean would be 13/3).
    assert stats.interquartile_mean([1.0, 2.0, 10.0]) == pytest.approx(19 / 6)
    assert stats.interquartile_mean([7.0]) == 7.0
    assert stats.interquartile_mean([2.0, 4.0]) == pytest.approx(3.0)


@pytest.mark.parametrize("n", [4, 8, 12, 40])
def test_iqm_equals_scipy_trim_mean_when_n_is_a_multiple_of_four(n):
    values = np.random.default_rng(n).normal(size=n) ** 3
    assert stats.interquartile_mean(values) == pytest.approx(scipy.stats.trim_mean(values, 0.25))


def test_iqm_along_an_axis_and_order_invariance():
    matrix = np.array([[8, 1, 2, 7, 3, 6, 4, 5], [1, 1, 1, 1, 9, 9, 9, 9]], dtype=float)
    np.testing.assert_allclose(stats.interquartile_mean(matrix, axis=1), [4.5, 5.0])
    assert stats.interquartile_mean(matrix) == pytest.approx(stats.interquartile_mean(matrix.reshape(-1)[::-1]))


def test_iqm_rejects_empty_and_nan():
    with pytest.raises(ValueError, match="no values"):
        stats.interquartile_mean([])
    with pytest.raises(ValueError, match="finite"):
        stats.interquartile_mean([1.0, np.nan])


# --------------------------------------------------------------- stratified bootstrap
def test_single_stratum_of_equal_scores_has_zero_width_intervals():
    estimates = stats.aggregate_estimates(np.full(5, 0.7), seed=3)
    assert set(estimates) == {"iqm", "mean", "median"}
    for est in estimates.values():
        assert (est.point, est.low, est.high) == pytest.approx((0.7, 0.7, 0.7))
        assert est.width == pytest.approx(0.0)


def test_resampling_stays_within_each_stratum():
    # Env A scores 0 on every run, env B scores 1: every stratified resample has mean exactly 1/2,
    # where resampling the pooled runs would not.
    matrix = np.array([[0.0, 1.0]] * 4)  # runs x envs
    est = stats.aggregate_estimates(matrix, metrics=["mean"], reps=500, seed=0)["mean"]
    assert (est.point, est.low, est.high) == pytest.approx((0.5, 0.5, 0.5))
    ragged = stats.aggregate_estimates([[0.0, 0.0], [1.0, 1.0]], metrics=["mean"], reps=500, seed=0)["mean"]
    assert ragged.width == pytest.approx(0.0)


def test_bootstrap_of_two_values_takes_the_three_possible_means_binomially():
    samples = stats.bootstrap_samples([0.0, 1.0], stats.AGGREGATES["mean"], reps=8000, seed=1)
    assert samples.shape == (8000,)
    values, counts = np.unique(samples, return_counts=True)
    np.testing.assert_allclose(values, [0.0, 0.5, 1.0])
    np.testing.assert_allclose(counts / 8000, [0.25, 0.5, 0.25], atol=0.03)


def test_interval_holds_the_point_and_stays_within_the_data():
    scores = np.array([0.1, 0.4, 0.45, 0.5, 0.9, 0.95])
    for est in stats.aggregate_estimates(scores, reps=1000, seed=0).values():
        assert scores.min() <= est.low <= est.point <= est.high <= scores.max()
        assert est.width > 0


def test_chunked_bootstrap_gives_every_resample(monkeypatch):
    # Chunks are scipy's ``batch`` now: a tiny budget of values per chunk still gives every resample.
    monkeypatch.setattr(stats, "_CHUNK_ELEMENTS", 7)
    samples = stats.bootstrap_samples([[1.0, 2.0, 3.0], [4.0]], stats.AGGREGATES["mean"], reps=10, seed=0)
    assert samples.shape == (10,)
    assert ((samples >= 1.75) & (samples <= 3.25)).all()  # (x1 + x2 + x3 + 4) / 4 with each x in [1, 3]


def test_intervals_are_scipy_bootstrap_percentile_intervals():
    # One stratum: the interval is exactly scipy.stats.bootstrap's, drawn from the derived stream.
    x = np.random.default_rng(2).normal(size=9)
    est = stats.interval_estimate(x, stats.AGGREGATES["mean"], reps=700, seed=5)
    ref = scipy.stats.bootstrap(
        (x,), lambda a, axis=-1: a.mean(axis=-1), n_resamples=700, vectorized=True, axis=-1,
        method="percentile", rng=stats.derive_rng(5, "bootstrap"),
    )
    assert (est.low, est.high) == pytest.approx((ref.confidence_interval.low, ref.confidence_interval.high))
    assert est.point == pytest.approx(x.mean())


def test_a_stratum_of_one_run_is_the_same_in_every_resample():
    # scipy needs two observations per sample; a single run is held fixed instead. The pooled mean
    # of [0.5] and a resample of [0.1, 0.9] can only be (0.5 + 0.1 + 0.1)/3, (0.5 + 0.1 + 0.9)/3 or
    # (0.5 + 0.9 + 0.9)/3.
    samples = stats.bootstrap_samples([[0.5], [0.1, 0.9]], stats.AGGREGATES["mean"], reps=400, seed=0)
    np.testing.assert_allclose(np.unique(samples.round(12)), np.array([0.7, 1.5, 2.3]) / 3)
    lone = stats.aggregate_estimates([[0.4], [0.6]], reps=50, seed=0)["mean"]
    assert (lone.point, lone.low, lone.high) == pytest.approx((0.5, 0.5, 0.5))


def test_percentile_interval_and_bad_arguments():
    low, high = stats.percentile_interval(np.arange(101.0), 0.9)
    assert (low, high) == pytest.approx((5.0, 95.0))
    with pytest.raises(ValueError, match="confidence"):
        stats.percentile_interval(np.arange(3.0), 1.5)
    with pytest.raises(ValueError, match="finite"):
        stats.aggregate_estimates([1.0, np.inf])
    with pytest.raises(ValueError, match="unknown metric"):
        stats.aggregate_estimates([1.0], metrics=["mode"])
    with pytest.raises(ValueError, match="at least one value"):
        stats.aggregate_estimates([[1.0], []])


# ---------------------------------------------------------- probability of improvement
def test_probability_of_improvement_by_hand():
    low, high = [0.1, 0.2, 0.3], [0.6, 0.7, 0.8]
    assert stats.probability_of_improvement(low, high) == 0.0
    assert stats.probability_of_improvement(high, low) == 1.0
    assert stats.probability_of_improvement(low, low) == 0.5
    # 3 beats 1 and 2, loses to 3.5; 4 beats all three: 5 of 6 pairs.
    assert stats.probability_of_improvement([3.0, 4.0], [1.0, 2.0, 3.5]) == pytest.approx(5 / 6)
    # Ties count one half: (0 + 0 + .5 + .5 + 1 + 1) / 6.
    assert stats.probability_of_improvement([1.0, 2.0, 3.0], [2.0, 2.0]) == pytest.approx(0.5)
    # Paired: run i against run i only: 1 > 0, 2 == 2, 3 < 4.
    assert stats.probability_of_improvement([1.0, 2.0, 3.0], [0.0, 2.0, 4.0], paired=True) == pytest.approx(0.5)
    # Strata are averaged: X wins everything in env A and loses everything in env B.
    assert stats.probability_of_improvement([[1.0, 1.0], [0.0]], [[0.0], [1.0, 1.0]]) == pytest.approx(0.5)


def test_probability_of_improvement_is_complementary():
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=5).round(1), rng.normal(size=7).round(1)
    assert stats.probability_of_improvement(x, y) + stats.probability_of_improvement(y, x) == pytest.approx(1.0)


def test_probability_of_improvement_intervals():
    dominated = stats.probability_of_improvement_interval([0.1, 0.2], [0.5, 0.6], seed=0)
    assert (dominated.point, dominated.low, dominated.high) == (0.0, 0.0, 0.0)
    dominating = stats.probability_of_improvement_interval([0.5, 0.6], [0.1, 0.2], seed=0, paired=True)
    assert (dominating.point, dominating.low, dominating.high) == (1.0, 1.0, 1.0)
    identical = stats.probability_of_improvement_interval([0.3] * 3, [0.3] * 3, seed=0)
    assert (identical.point, identical.low, identical.high) == (0.5, 0.5, 0.5)
    mixed = stats.probability_of_improvement_interval([0.1, 0.5, 0.9], [0.2, 0.6], reps=1000, seed=0)
    assert mixed.low <= mixed.point <= mixed.high and mixed.width > 0
    with pytest.raises(ValueError, match="paired"):
        stats.probability_of_improvement([1.0, 2.0], [1.0], paired=True)


def _runs() -> pd.DataFrame:
    rows = []
    for env, shift in (("A", 0.0), ("B", 0.1)):
        for seed in range(3):
            rows += [
                {"env": env, "algo": "good", "seed": seed, "score": 0.8 + shift + 0.01 * seed},
                {"env": env, "algo": "bad", "seed": seed, "score": 0.1 + shift + 0.01 * seed},
                {"env": env, "algo": "twin", "seed": seed, "score": 0.1 + shift + 0.01 * seed},
            ]
    return pd.DataFrame(rows)


def test_improvement_matrix_covers_every_ordered_pair():
    matrix = stat_tables.improvement_matrix(_runs(), order=["good", "bad", "twin"], reps=200, seed=0)
    assert len(matrix) == 6
    value = {(r.x, r.y): r.point for r in matrix.itertuples()}
    assert value[("good", "bad")] == 1.0 and value[("bad", "good")] == 0.0
    assert value[("bad", "twin")] == pytest.approx(0.5)
    assert set(matrix["strata"]) == {2}


def test_aggregate_table_by_hand():
    table = stat_tables.aggregate_table(_runs(), by="algo", stratum="env", reps=300, seed=0).set_index("algo")
    assert table.loc["good", "runs"] == 6 and table.loc["good", "strata"] == 2
    # Six runs: 0.80 0.81 0.82 0.90 0.91 0.92; the IQM keeps 0.81 (half), 0.82, 0.90, 0.91 (half).
    assert table.loc["good", "iqm"] == pytest.approx((0.5 * 0.81 + 0.82 + 0.90 + 0.5 * 0.91) / 3)
    assert table.loc["good", "mean"] == pytest.approx(np.mean([0.80, 0.81, 0.82, 0.90, 0.91, 0.92]))
    assert table.loc["good", "iqm_low"] <= table.loc["good", "iqm"] <= table.loc["good", "iqm_high"]


def test_run_scores_ignores_unscored_episodes():
    episodes = pd.DataFrame({
        "run_id": ["r1"] * 3 + ["r2"] * 2 + ["r3"],
        "env": "A", "algo": ["x"] * 5 + ["y"], "seed": [0, 0, 0, 1, 1, 0],
        "score": [0.2, np.nan, 0.4, 1.0, 0.0, np.nan],
    })
    runs = stat_tables.run_scores(episodes).set_index("run_id")
    assert list(runs.index) == ["r1", "r2"]  # r3 has no scored episode
    assert runs.loc["r1", "score"] == pytest.approx(0.3) and runs.loc["r1", "episodes"] == 2
    assert runs.loc["r2", "score"] == pytest.approx(0.5)


# ------------------------------------------------------------ normalised mean return
def test_normalized_mean_by_hand_and_its_undefined_case():
    # Means: value -35, low -55, high -4.5: (20) / (50.5); the mean of per-episode ratios is -4.75.
    assert paired.normalized_mean([-20.0, -50.0], [-10.0, -100.0], [-9.0, 0.0]) == pytest.approx(20 / 50.5)
    np.testing.assert_array_equal(paired.normalize([1.0, 2.0, 3.0], [0.0, 0.0, 1.0], [2.0, 0.0, 1.0 + paired.MIN_GAIN / 2]),
                                  [0.5, np.nan, np.nan])
    assert np.isnan(paired.normalized_mean([1.0], [2.0], [2.0]))
    with pytest.raises(ValueError, match="paired"):
        paired.normalized_mean([1.0, 2.0], [0.0], [3.0, 3.0])
    with pytest.raises(ValueError, match="finite"):
        paired.normalized_mean([np.nan], [0.0], [1.0])


def test_normalized_mean_interval_resamples_an_episode_s_values_together():
    rng = np.random.default_rng(0)
    low = rng.uniform(-100.0, -50.0, size=20)
    high = low + rng.uniform(1.0, 50.0, size=20)
    # Every episode gets exactly half of the oracle's gain: every joint resample gives 1/2; values
    # resampled apart from their references would not.
    half = paired.normalized_mean_interval([(low + 0.5 * (high - low), low, high)], reps=300, seed=0)
    assert (half.point, half.low, half.high) == pytest.approx((0.5, 0.5, 0.5))
    value = low + rng.uniform(-0.5, 1.0, size=20) * (high - low)
    runs = [(value[:12], low[:12], high[:12]), (value[12:], low[12:], high[12:])]
    est = paired.normalized_mean_interval(runs, reps=500, seed=0)
    assert est.point == pytest.approx(paired.normalized_mean(value, low, high))
    assert est.low < est.point < est.high
    assert est == paired.normalized_mean_interval(runs, reps=500, seed=0)
    undefined = paired.normalized_mean_interval([([1.0, 2.0], [0.0, 0.0], [0.0, 0.0])], reps=50, seed=0)
    assert np.isnan([undefined.point, undefined.low, undefined.high]).all()


def test_normalized_run_scores_by_hand():
    episodes = pd.DataFrame({
        "run_id": ["r1"] * 2 + ["r2"] * 2 + ["r3"] * 2, "env": "A", "algo": ["x", "x", "y", "y", "z", "z"],
        "seed": 0, "return": [-20.0, -50.0, -10.0, -100.0, -5.0, -5.0],
        "robot_return": [-10.0, -100.0, -10.0, -100.0, -10.0, -10.0],
        "oracle_return": [-9.0, 0.0, -9.0, 0.0, -10.0, -10.0],
    })
    runs = stat_tables.normalized_run_scores(episodes).set_index("run_id")
    assert runs.loc["r1", "score"] == pytest.approx(20 / 50.5) and runs.loc["r2", "score"] == 0.0
    assert np.isnan(runs.loc["r3", "score"])  # the oracle gains nothing there
    assert runs.loc["r1", "mean_return"] == -35.0 and runs.loc["r1", "episodes"] == 2
    with pytest.raises(ValueError, match="oracle_return"):
        stat_tables.normalized_run_scores(episodes.drop(columns=["oracle_return"]))


# ------------------------------------------------- probability of improvement, paired episodes
def test_episode_improvement_by_hand():
    # Three episodes; X's one run beats Y on the first, ties the second, loses the third.
    assert paired.episode_improvement([3.0, 2.0, 0.0], [1.0, 2.0, 5.0]) == pytest.approx(0.5)
    # Two runs of X against one of Y, per episode: (1 + 1) / 2, (1 + 0) / 2 -> 3/4.
    x = np.array([[2.0, 3.0], [2.0, 0.0]])
    assert paired.episode_improvement(x, [1.0, 1.0]) == pytest.approx(0.75)
    assert paired.episode_improvement(x, [1.0, 1.0]) + paired.episode_improvement([1.0, 1.0], x) == pytest.approx(1.0)
    # Pairing matters: X is better on every episode, though Y's best episode beats X's worst.
    assert paired.episode_improvement([1.0, 10.0], [0.0, 9.0]) == 1.0
    with pytest.raises(ValueError, match="same episodes"):
        paired.episode_improvement([1.0, 2.0], [1.0])


def test_episode_improvement_intervals_resample_episodes_and_runs():
    dominating = paired.episode_improvement_interval([1.0, 10.0, 3.0], [0.0, 9.0, 2.0], reps=200, seed=0)
    assert (dominating.point, dominating.low, dominating.high) == (1.0, 1.0, 1.0)
    # One run of X always wins, the other always loses: the episodes say nothing, the runs all.
    x = np.array([[1.0, -1.0]] * 30)
    split = paired.episode_improvement_interval(x, np.zeros(30), reps=500, seed=0)
    assert split.point == 0.5 and split.low == 0.0 and split.high == 1.0
    rng = np.random.default_rng(1)
    mixed = paired.episode_improvement_interval(rng.normal(size=(40, 3)), rng.normal(size=(40, 1)), reps=500, seed=0)
    assert mixed.low < mixed.point < mixed.high


def test_episode_improvement_matrix_pairs_by_episode_keys():
    # Rows in different orders per policy: pairing is by (trace_id, budget_frac, trial), not position.
    keys = pd.DataFrame({"trace_id": [0, 1, 2, 3], "budget_frac": 0.5, "trial": 0})
    a = keys.assign(algo="a", run_id="a0", **{"return": [5.0, 1.0, 1.0, 1.0]})
    b = keys.assign(algo="b", run_id="b0", **{"return": [0.0, 2.0, 2.0, 0.0]}).iloc[::-1]
    c = keys.iloc[:2].assign(algo="c", run_id="c0", **{"return": [9.0, 9.0]})  # two episodes only
    matrix = stat_tables.episode_improvement_matrix(pd.concat([a, b, c]), order=["a", "b", "c"], reps=200, seed=0)
    value = {(r.x, r.y): (r.point, r.low, r.high, r.episodes) for r in matrix.itertuples()}
    assert len(matrix) == 6
    assert value[("a", "b")][0] == 0.5 and value[("a", "b")][3] == 4  # wins on traces 0 and 3
    assert value[("b", "a")][0] == 0.5
    assert value[("c", "a")][:3] == (1.0, 1.0, 1.0) and value[("c", "a")][3] == 2
    # Each unordered pair is estimated once, its interval mirrored.
    assert value[("b", "a")][1] == pytest.approx(1.0 - value[("a", "b")][2])


# ---------------------------------------------------------------- performance profiles
def test_run_score_profile_by_hand():
    profile = stat_tables.performance_profile([[0.2, 0.5, 0.9]], [0.0, 0.3, 0.5, 0.6, 1.0], reps=500, seed=0)
    np.testing.assert_allclose(profile["point"], [1.0, 2 / 3, 1 / 3, 1 / 3, 0.0])  # strictly above tau
    assert (profile["low"] <= profile["point"]).all() and (profile["point"] <= profile["high"]).all()
    # Every run is above 0 and none above 1, in every resample: no band there.
    assert profile["low"].iloc[0] == profile["high"].iloc[0] == 1.0
    assert profile["low"].iloc[-1] == profile["high"].iloc[-1] == 0.0


def test_episode_score_profile_and_equal_weight_strata():
    # One env, two runs: half of run 1's episodes and all of run 2's are above 0.5.
    one = stat_tables.performance_profile([[np.array([0.0, 1.0]), np.array([1.0, 1.0])]], [0.5], seed=0)
    assert one["point"].iloc[0] == pytest.approx(0.75)
    # Env A (1 run, above) and env B (3 runs, below) weigh the same: 1/2, not the pooled 1/4.
    two = stat_tables.performance_profile([[1.0], [0.0, 0.0, 0.0]], [0.5], seed=0)
    assert two["point"].iloc[0] == pytest.approx(0.5)
    assert two["low"].iloc[0] == two["high"].iloc[0] == 0.5


def test_performance_profiles_from_a_tidy_frame():
    episodes = pd.DataFrame({
        "run_id": ["a0", "a0", "a1", "a1", "b0", "b0"], "env": "E", "algo": ["a"] * 4 + ["b"] * 2,
        "score": [0.0, 1.0, 1.0, 1.0, 0.2, np.nan],
    })
    profiles = stat_tables.performance_profiles(episodes, [0.1, 0.5], reps=100, seed=0)
    point = {(r.algo, r.tau): r.point for r in profiles.itertuples()}
    assert point[("a", 0.5)] == pytest.approx(0.75)
    assert point[("b", 0.1)] == 1.0 and point[("b", 0.5)] == 0.0


# ------------------------------------------------------------------------ determinism
def test_same_seed_same_numbers():
    scores = np.random.default_rng(5).uniform(size=(6, 2))
    first = stats.aggregate_estimates(scores, reps=500, seed=11)
    assert first == stats.aggregate_estimates(scores, reps=500, seed=11)
    assert first != stats.aggregate_estimates(scores, reps=500, seed=12)
    x, y = scores[:, 0], scores[:, 1]
    assert stats.probability_of_improvement_interval(x, y, reps=300, seed=2) == \
        stats.probability_of_improvement_interval(x, y, reps=300, seed=2)
    profile = stat_tables.performance_profile([list(x)], [0.2, 0.5], reps=300, seed=4)
    pd.testing.assert_frame_equal(profile, stat_tables.performance_profile([list(x)], [0.2, 0.5], reps=300, seed=4))
    table = stat_tables.aggregate_table(_runs(), reps=200, seed=9)
    pd.testing.assert_frame_equal(table, stat_tables.aggregate_table(_runs(), reps=200, seed=9))


def test_generators_are_accepted_and_derived_streams_are_stable():
    scores = np.random.default_rng(1).uniform(size=8)
    a = stats.aggregate_estimates(scores, reps=200, seed=np.random.default_rng(3))
    b = stats.aggregate_estimates(scores, reps=200, seed=np.random.default_rng(3))
    assert a == b
    assert stats.derive_rng(0, "env", "ppo").integers(1 << 30) == stats.derive_rng(0, "env", "ppo").integers(1 << 30)
    assert stats.derive_rng(0, "env", "ppo").integers(1 << 30) != stats.derive_rng(0, "env", "dqn").integers(1 << 30)
