"""The ``calibrated`` heuristic: fitted on train only, tuned on val only, calibrated, valid on every
scenario, deterministic, reading only what a robot knows, and better than the robot alone."""

from __future__ import annotations

import json

import pandas as pd
import pytest
import torch
from tensordict import TensorDict

import offbench
from offbench.baselines.calibrated import (
    CALIBRATED,
    MULTIPLIERS,
    SLACKS,
    TARGETS,
    _training_rows,
    delay_law,
    future_weights,
    label_persistence,
    visited_rows,
)
from offbench.baselines.heuristics import AllRobotPolicy
from offbench.contract import BuildContext
from offbench.evaluation import EvalProtocol, play_schedule
from offbench.pipeline import Cell, run_cell
from offbench.registry import algo_registry, env_registry

LIDAR_TINY = {"drives": {"fit": 3, "train": 1, "val": 1, "test": 1}, "drive_steps": 60, "horizon": 20, "eval_stride": 20}
FACES_SMALL = {"num_traces": 40, "horizon": 40}
#: Each built-in scenario with its smallest options (Video-v0's bank is fixed).
SMALL = {
    "Faces-v0": FACES_SMALL,
    "Faces-Staged-v0": FACES_SMALL,
    "Video-v0": {},
    "Lidar-v0": LIDAR_TINY,
    "Lidar-Shared-v0": LIDAR_TINY,
}
BUILTIN = sorted(e.id for e in env_registry.entries() if env_registry.source(e.id).builtin)
PROTOCOL = EvalProtocol(num_traces=3, budget_fracs=(0.2, 1.0), trials=1)


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    """A cache directory of this module's own for the LIDAR banks (never the user's)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("OFFBENCH_CACHE_DIR", str(tmp_path_factory.mktemp("calibrated-cache")))
        yield


def _context(env_id: str, config: dict | None = None, **options) -> tuple[BuildContext, list[str]]:
    """A build context whose ``make_env`` records every split asked for."""
    asked: list[str] = []

    def make_env(split: str = "val", **kwargs):
        asked.append(split)
        assert split in ("train", "val")
        return offbench.make_env(env_id, split=split, **{**options, **kwargs})

    config = {**CALIBRATED.defaults, **(config or {})}
    env = offbench.make_env(env_id, **options)
    ctx = BuildContext(env_id=env_id, env=env, seed=0, config=config, make_env=make_env,
                       protocol=PROTOCOL, entry=CALIBRATED)
    return ctx, asked


def test_it_is_registered_and_declares_train_and_val():
    entry = algo_registry.get("calibrated")
    assert entry is CALIBRATED and entry.used_splits == ("train", "val") and not entry.privileged
    assert entry.sweep_size(entry.defaults) == len(MULTIPLIERS) * len(SLACKS)
    assert entry.sweep_size({"cost_multiplier": 2.0, "pace_slack": None}) == len(SLACKS)
    assert entry.sweep_size({"cost_multiplier": 2.0, "pace_slack": 1.0}) == 0


@pytest.mark.parametrize("env_id", BUILTIN)
def test_it_builds_and_plays_on_every_scenario(env_id, tmp_path):
    assert {"Faces-v0", "Faces-Staged-v0", "Lidar-v0", "Lidar-Shared-v0", "Video-v0"} <= set(BUILTIN)
    outcome = run_cell(Cell(env_id, "calibrated", env_options=SMALL.get(env_id, {}), protocol=PROTOCOL), tmp_path)
    assert outcome.status == "ok", outcome.error
    table = pd.read_parquet(outcome.run_dir / "episodes.parquet")
    assert len(table) == PROTOCOL.episodes_per_trial
    assert (table["masked_actions"] == 0).all() and (table["cloud_queries"] <= table["budget"]).all()
    tuning = json.loads((outcome.run_dir / "run.json").read_text())["policy"]["tuning"]
    assert tuning["parameters"]["cost_multiplier"] in MULTIPLIERS and tuning["parameters"]["pace_slack"] in SLACKS
    assert len(tuning["validation_returns"]) == len(MULTIPLIERS) * len(SLACKS)
    assert tuning["fit"]["rows"] > 0 and set(tuning["fit"]["error_rates"]) == set(TARGETS)


def test_the_fit_reads_train_only_and_the_sweep_val_only():
    ctx, asked = _context("Faces-v0", **FACES_SMALL)
    CALIBRATED.build(ctx)
    # The fit (train) comes first and is done when the sweep (val) starts; test is never asked.
    first_val = asked.index("val")
    assert set(asked[:first_val]) == {"train"} and set(asked[first_val:]) == {"val"}
    fixed, asked = _context("Faces-v0", {"cost_multiplier": 2.0, "pace_slack": 1.0}, **FACES_SMALL)
    policy = CALIBRATED.build(fixed)
    assert set(asked) == {"train"} and policy.tuning["parameters"] == {"cost_multiplier": 2.0, "pace_slack": 1.0}


def test_the_error_models_are_calibrated_on_held_out_validation_rows():
    ctx, _ = _context("Faces-v0", {"cost_multiplier": 2.0, "pace_slack": 2.0}, **FACES_SMALL)
    policy = CALIBRATED.build(ctx)
    models = policy.models
    val = offbench.make_env("Faces-v0", split="val", num_envs=2 * 40, **FACES_SMALL)
    rows, budgets = torch.arange(40).repeat(2), torch.tensor([4, 40]).repeat_interleave(40)
    # Drawn situations, and those the policy meets when it plays the validation traces.
    for obs, wrong in (_training_rows(val.bank, val.horizon, rows=50_000, seed=1), visited_rows(val, policy, rows, budgets)):
        p = models.probabilities(obs.__getitem__)
        for i, target in enumerate(TARGETS):
            y = wrong[target].to(torch.float32)
            if y.min() == y.max():
                # The ground-truth cloud is never wrong: the model says so.
                assert float(p[:, i].max()) < 1e-6, target
                continue
            brier = float(((p[:, i] - y) ** 2).mean())
            constant = float(((models.base_rates[target] - y) ** 2).mean())
            assert brier < 0.97 * constant, (target, brier, constant)
            # Calibrated in the large: the mean prediction is the held-out error rate.
            assert abs(float(p[:, i].mean()) - float(y.mean())) < 0.05, (target, float(p[:, i].mean()), float(y.mean()))


def test_the_value_of_an_answer_follows_the_link_and_the_labels():
    instant = offbench.make_env("Faces-v0", split="train", **FACES_SMALL)
    assert torch.equal(delay_law(instant), torch.ones(instant.horizon, dtype=torch.float64))
    q = label_persistence(instant.bank)
    assert 0.5 < q < 1.0
    w = future_weights(delay_law(instant), q)
    h = torch.arange(instant.horizon + 1, dtype=torch.float64)
    geometric = torch.where(h >= 1, q * (1 - q ** (h - 1).clamp_min(0)) / (1 - q), 0.0)
    assert torch.allclose(w.double(), geometric, atol=1e-5)
    lossy = offbench.make_env("Lidar-Shared-v0", split="train", **LIDAR_TINY)
    law = delay_law(lossy)
    # The cellular link answers late and loses some requests: the law rises but never reaches 1.
    assert float(law[0]) < 0.5 and bool((law[1:] >= law[:-1]).all()) and float(law[-1]) < 1.0
    at_once = future_weights(torch.ones(lossy.horizon, dtype=torch.float64), q)
    assert bool((future_weights(law, q) <= at_once + 1e-6).all()) and float(future_weights(law, q)[-1]) < float(at_once[-1])


def test_it_reads_only_the_observation_and_the_mask():
    ctx, _ = _context("Lidar-Shared-v0", {"cost_multiplier": 1.0, "pace_slack": 2.0}, **LIDAR_TINY)
    policy = CALIBRATED.build(ctx)
    assert list(policy.in_keys) == ["observation", "action_mask"]
    env = offbench.make_env("Lidar-Shared-v0", num_envs=6, **LIDAR_TINY)
    assert "privileged" not in env.observation_spec.keys()
    td = env.reset()
    for _ in range(12):
        bare = TensorDict({k: td[k].clone() for k in ("observation", "action_mask")}, batch_size=td.batch_size)
        action = policy(td)["action"]
        assert torch.equal(policy(bare)["action"], action)
        td = env.step(td)["next"]


def test_it_is_deterministic(tmp_path):
    tables = []
    for name in ("a", "b"):
        outcome = run_cell(Cell("Lidar-Shared-v0", "calibrated", env_options=LIDAR_TINY, protocol=PROTOCOL), tmp_path / name)
        assert outcome.status == "ok", outcome.error
        tables.append(pd.read_parquet(outcome.run_dir / "episodes.parquet"))
    pd.testing.assert_frame_equal(tables[0], tables[1])


def test_staged_it_asks_the_robot_first_and_the_cloud_only_when_worth_it():
    ctx, _ = _context("Faces-Staged-v0", {"cost_multiplier": 1.0, "pace_slack": 16.0}, **FACES_SMALL)
    policy = CALIBRATED.build(ctx)
    env = offbench.make_env("Faces-Staged-v0", num_envs=8, **FACES_SMALL)
    env.set_schedule(torch.arange(8), torch.full((8,), env.horizon))
    rollout = env.rollout(3 * env.horizon, policy, break_when_any_done=False)
    info = rollout["next", "info"]
    robot, cloud, step = info["robot_query"], info["cloud_query"], info["t"]
    # A cloud query right after a robot query of the same step: the cloud decided on its answer.
    after_robot = cloud[:, 1:] & robot[:, :-1] & (step[:, 1:] == step[:, :-1])
    assert bool(after_robot.any())
    # ... and steps that ended on the robot's answer without the cloud.
    assert bool((info["scored"] & (info["action"] == 0)).any())


def test_tuned_on_val_it_beats_the_robot_alone_on_val():
    ctx, _ = _context("Faces-v0", **FACES_SMALL)
    policy = CALIBRATED.build(ctx)
    val = offbench.make_env("Faces-v0", split="val", **FACES_SMALL)
    protocol = EvalProtocol(num_traces=val.bank.num_traces, trials=1)
    rows, _, budgets = protocol.trial_schedule(val.horizon)
    returns = {}
    for name, make in (("calibrated", lambda env: policy), ("all-robot", AllRobotPolicy)):
        env = offbench.make_env("Faces-v0", split="val", num_envs=rows.numel(), **FACES_SMALL)
        returns[name] = play_schedule(env, make(env), rows, budgets)["return"]
    assert (returns["calibrated"] >= returns["all-robot"] - 1e-4).mean() > 0.8
    assert returns["calibrated"].mean() > returns["all-robot"].mean() + 0.25 * abs(returns["all-robot"].mean())
