"""Learning algorithms: tiny real training runs, determinism, weights round trip, masks, LSTM state."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

import offbench
from offbench.algorithms.a2c_lstm import RecurrentActorCritic, wrap_env
from offbench.evaluation import EvalProtocol
from offbench.pipeline import Cell, reevaluate, resolve_algo_config, run_cell
from offbench.registry import algo_registry

LEARNERS = ["a2c-lstm", "ppo", "ppo-lstm", "dqn"]
TINY_PROTOCOL = EvalProtocol(num_traces=4, budget_fracs=(0.2, 1.0), trials=1)


def tiny(algo: str) -> dict:
    """Options that shrink an algorithm to a few small batches (a real, short training run)."""
    options = {"frames": 1280, "num_envs": 8, "rollout": 80, "time_limit": None}
    if algo == "dqn":
        options.update(rollout=16, init_random_frames=256, batch_size=32, buffer_size=5000)
    if algo.startswith("ppo"):
        options.update(epochs=2, minibatches=2)
    return options


def test_learners_are_registered_with_configs():
    for algo in LEARNERS:
        entry = algo_registry.get(algo)
        assert entry.learns
        config = resolve_algo_config(entry, {}, "Faces-v0")
        assert config["frames"] > 0 and config["time_limit"] == 600
    paper = resolve_algo_config(algo_registry.get("a2c-lstm"), {"preset": "paper"}, "Faces-v0")
    assert (paper["actor_lr"], paper["critic_lr"], paper["max_grad_norm"], paper["gamma"]) == (1e-4, 5e-5, 40.0, 0.99)
    with pytest.raises(ValueError, match="no preset 'fast'"):
        resolve_algo_config(algo_registry.get("a2c-lstm"), {"preset": "fast"}, "Faces-v0")


@pytest.mark.parametrize("algo", LEARNERS)
@pytest.mark.parametrize("env_id", ["Faces-v0", "Faces-Staged-v0"])
def test_tiny_training_run_and_weights_round_trip(tmp_path, algo, env_id):
    outcome = run_cell(Cell(env_id, algo, seed=0, algo_options=tiny(algo), protocol=TINY_PROTOCOL), tmp_path)
    assert outcome.status == "ok", outcome.error
    run = json.loads((outcome.run_dir / "run.json").read_text())
    assert run["train"]["frames"] >= 1280 and run["algo_config"]["num_envs"] == 8
    curve = pd.read_csv(outcome.run_dir / "train.csv")
    assert {"frames", "wall_time", "mean_return"} <= set(curve.columns) and curve["frames"].is_monotonic_increasing
    assert (outcome.run_dir / "policy.pt").exists()
    new, stored = reevaluate(outcome.run_dir)
    pd.testing.assert_frame_equal(new.reset_index(drop=True), stored.reset_index(drop=True))


@pytest.mark.parametrize("algo", ["a2c-lstm", "dqn"])
def test_training_is_reproducible(tmp_path, algo):
    tables, curves = [], []
    for name in ("a", "b"):
        out = run_cell(Cell("Faces-v0", algo, seed=7, algo_options=tiny(algo), protocol=TINY_PROTOCOL), tmp_path / name)
        assert out.status == "ok", out.error
        curves.append(pd.read_csv(out.run_dir / "train.csv").drop(columns=["wall_time"]))
        tables.append(pd.read_parquet(out.run_dir / "episodes.parquet"))
    pd.testing.assert_frame_equal(curves[0], curves[1])
    pd.testing.assert_frame_equal(tables[0], tables[1])


@pytest.mark.parametrize("algo", LEARNERS)
def test_learned_policies_never_take_masked_actions(algo):
    env = offbench.make_env("Faces-Staged-v0", num_envs=16, seed=3, split="train")
    entry = algo_registry.get(algo)
    ctx = offbench.BuildContext(env_id="Faces-Staged-v0", env=env, seed=0, config=resolve_algo_config(entry, {}, "Faces-Staged-v0"), make_env=None)
    policy = entry.build(ctx)
    played = entry.wrap_env(env, policy) if entry.wrap_env else env
    for exploration in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        with set_exploration_type(exploration), torch.no_grad():
            data = played.rollout(200, policy, break_when_any_done=False)
        taken = data["action_mask"].gather(-1, data["action"].unsqueeze(-1))
        assert taken.all(), f"{algo} took a masked action under {exploration}"


def test_recurrent_state_is_reset_between_episodes():
    env = offbench.make_env("Faces-v0", num_envs=2, seed=0, split="test")
    env.set_schedule(torch.tensor([3, 5, 3, 5]), torch.tensor([8, 8, 8, 8]))  # slot 0 plays trace 3 twice
    ctx = offbench.BuildContext(env_id="Faces-v0", env=env, seed=0, config={}, make_env=None)
    policy = RecurrentActorCritic(ctx.env)
    played = wrap_env(env, policy)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        data = played.rollout(2 * env.horizon, policy, break_when_any_done=False)
    first, second = data[:, 0], data[:, env.horizon]
    assert second["is_init"].all()
    assert torch.equal(first["observation"], second["observation"])
    # Same observation at the start of each episode and a fresh hidden state: the same logits.
    assert torch.allclose(first["logits"], second["logits"])
    assert torch.count_nonzero(data[:, env.horizon - 1]["actor_h"]) > 0


def test_learning_moves_the_score_on_an_easy_variant(tmp_path):
    """Long segments (one face per episode) make "ask the cloud once, then reuse" easy to learn."""
    easy = {"segment_mean": 200.0, "horizon": 20}
    protocol = EvalProtocol(num_traces=50, budget_fracs=(0.2, 1.0), trials=1)
    learned = run_cell(
        Cell("Faces-v0", "a2c-lstm", seed=0, env_options=easy, protocol=protocol,
             algo_options={"frames": 40_960, "num_envs": 32, "rollout": 20, "time_limit": None,
                           "actor_lr": 3e-3, "critic_lr": 3e-3}),
        tmp_path,
    )
    random = run_cell(Cell("Faces-v0", "random", seed=0, env_options=easy, protocol=protocol), tmp_path)
    assert learned.status == "ok" and random.status == "ok", (learned.error, random.error)
    a = pd.read_parquet(learned.run_dir / "episodes.parquet").sort_values("episode")["return"].to_numpy()
    b = pd.read_parquet(random.run_dir / "episodes.parquet").sort_values("episode")["return"].to_numpy()
    diff = a - b
    # Paired over identical episodes; five standard errors above zero cannot happen by chance.
    standard_error = diff.std(ddof=1) / np.sqrt(len(diff))
    assert diff.mean() > 5 * standard_error and diff.mean() > 10.0, (diff.mean(), standard_error)


def test_config_precedence_defaults_env_preset_user():
    from offbench.registry import AlgoEntry

    entry = AlgoEntry(
        id="demo-learner",
        description="",
        build=lambda ctx: None,
        defaults={"lr": 1.0, "frames": 10, "preset": "base"},
        env_defaults={"Faces-Staged-v0": {"lr": 2.0}},
        presets={"base": {}, "paper": {"lr": 3.0, "frames": 20}},
    )
    assert resolve_algo_config(entry, {}, "Faces-v0")["lr"] == 1.0
    assert resolve_algo_config(entry, {}, "Faces-Staged-v0")["lr"] == 2.0
    assert resolve_algo_config(entry, {"preset": "paper"}, "Faces-Staged-v0")["lr"] == 3.0
    assert resolve_algo_config(entry, {"preset": "paper", "lr": 4.0}, "Faces-v0") == {"lr": 4.0, "frames": 20, "preset": "paper"}
    with pytest.raises(ValueError, match="has no option"):
        resolve_algo_config(entry, {"learning_rate": 1.0}, "Faces-v0")
