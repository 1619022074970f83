"""The LIDAR envs end to end: specs, options, every registered policy, the oracle, the link."""

from __future__ import annotations

import inspect

import numpy as np
import pandas as pd
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import offbench
from offbench.baselines.heuristics import AllRobotPolicy
from offbench.baselines.link_policies import OnChangePolicy, PeriodicPolicy, StreamPolicy
from offbench.baselines.oracle import OraclePolicy
from offbench.envs.links import make_link, stream_figures
from offbench.evaluation import EvalProtocol, evaluate_policy
from offbench.options import OptionError
from offbench.pipeline import Cell, run_cell
from offbench.registry import algo_registry
from test_algorithms import tiny as tiny_learner

#: A tiny scenario: six drives of 60 scans, traces of 20 steps (three test traces).
TINY = {"drives": {"fit": 3, "train": 1, "val": 1, "test": 1}, "drive_steps": 60, "horizon": 20, "eval_stride": 20}
PROTOCOL = EvalProtocol(num_traces=3, budget_fracs=(0.2, 1.0), trials=1)
IDS = ("Lidar-v0", "Lidar-Shared-v0")


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    """A cache directory of this module's own (never the user's)."""
    directory = tmp_path_factory.mktemp("lidar-cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("OFFBENCH_CACHE_DIR", str(directory))
        yield directory


def make(env_id: str = "Lidar-v0", **kwargs):
    return offbench.make_env(env_id, **{**TINY, **kwargs})


@pytest.mark.parametrize("env_id", IDS)
def test_specs_hold_with_every_link(env_id):
    for network in (None, "instant", {"name": "constant", "mbps": 8.0, "loss": "gilbert-elliott"}):
        extra = {} if network is None else {"network": network}
        env = make(env_id, num_envs=4, seed=1, split="train", **extra)
        check_env_specs(env)
        assert env.bank.payload_bytes is not None
        pending = "cloud_pending" in env.observation_names
        assert pending == (network != "instant")
    described = make(env_id).describe()["link"]
    assert described["name"] == ("cellular" if env_id == "Lidar-Shared-v0" else "wifi")


@pytest.mark.slow
@pytest.mark.parametrize("algo", algo_registry.ids())
@pytest.mark.parametrize("env_id", IDS)
def test_every_registered_policy_runs_on_a_tiny_lidar_env(tmp_path, env_id, algo):
    entry = algo_registry.get(algo)
    options = tiny_learner(algo) if entry.learns else {}
    outcome = run_cell(Cell(env_id, algo, seed=0, env_options=TINY, algo_options=options, protocol=PROTOCOL), tmp_path)
    assert outcome.status == "ok", outcome.error
    episodes = pd.read_parquet(outcome.run_dir / "episodes.parquet")
    assert len(episodes) == PROTOCOL.episodes_per_trial
    assert (episodes["decisions"] == 20).all()
    assert (episodes["cloud_queries"] <= episodes["budget"]).all()
    # Every cloud query uploads a whole scan: about 430 KB.
    sent = episodes.loc[episodes["cloud_queries"] > 0]
    per_query = sent["bytes_sent"] / sent["cloud_queries"]
    assert ((per_query > 300_000) & (per_query < 500_000)).all()


@pytest.mark.parametrize("env_id", IDS)
def test_no_heuristic_beats_the_oracle_on_any_episode(env_id):
    env = make(env_id, num_envs=PROTOCOL.episodes_per_trial, privileged=True)
    oracle = evaluate_policy(env, OraclePolicy(env), PROTOCOL)["return"].to_numpy()
    plain = make(env_id, num_envs=PROTOCOL.episodes_per_trial)
    for policy in (StreamPolicy(plain), PeriodicPolicy(plain, 3), OnChangePolicy(plain, 0.05)):
        returns = evaluate_policy(plain, policy, PROTOCOL)["return"].to_numpy()
        assert (oracle >= returns - 1e-4).all(), type(policy).__name__


#: Enough test traces (12 of 40 steps from 3 drives of 16 s) for the label to change within episodes.
VARIED = {"drives": {"fit": 3, "train": 1, "val": 1, "test": 3}, "drive_steps": 160, "horizon": 40, "eval_stride": 40}


@pytest.mark.slow
def test_the_link_binds_the_oracle():
    """With the default reward the hindsight optimum depends clearly on the link: an instant link
    beats WiFi, which beats the shared cellular uplink, on the same traces."""
    protocol = EvalProtocol(num_traces=12, budget_fracs=(0.5, 1.0), trials=1)
    means = {}
    for network in ("instant", "wifi", "cellular"):
        env = offbench.make_env("Lidar-v0", network=network, num_envs=protocol.episodes_per_trial, privileged=True, **VARIED)
        means[network] = float(evaluate_policy(env, OraclePolicy(env), protocol)["return"].mean())
    plain = offbench.make_env("Lidar-v0", num_envs=protocol.episodes_per_trial, **VARIED)
    robot = float(evaluate_policy(plain, AllRobotPolicy(plain), protocol)["return"].mean())
    gap = means["instant"] - robot  # what hindsight gains over the robot alone
    assert means["instant"] - means["wifi"] > 0.05 * gap
    assert means["wifi"] - means["cellular"] > 0.05 * gap


def test_stream_sends_whenever_the_link_is_free():
    env = make(num_envs=3, seed=2, split="val")
    data = env.rollout(20, StreamPolicy(env), break_when_any_done=False)
    free = data["action_mask"][..., 3]
    assert torch.equal(data["action"] == 3, free)
    assert free.any() and not free.all()  # the link is busy part of the time


def test_periodic_and_on_change_send_only_when_due():
    env = make(num_envs=3, seed=2, split="val")
    data = env.rollout(20, PeriodicPolicy(env, 5), break_when_any_done=False)
    sends = (data["next", "info", "cloud_query"]).to(torch.int64)
    # Never more keyframes than due every 5 steps (1 at t = 0, then one per 5 steps).
    assert (sends.cumsum(-1) <= torch.arange(20) // 5 + 1).all()
    index = env.obs_index("cloud_dist")
    data = env.rollout(20, OnChangePolicy(env, 0.2), break_when_any_done=False)
    sent = data["action"] == 3
    has_cloud = data["action_mask"][..., 1]
    assert (data["observation"][..., index][sent & has_cloud] > 0.2).all()


def test_calibration_of_the_wifi_link():
    # Streaming this scenario's scans over wifi receives what the paper measured (16.4 Mbit/s,
    # 3.92 Hz), give or take 1.0 Mbit/s and 0.3 Hz. Payloads: the tiny drives' scans, 80 steps.
    bank = make(split="train").bank
    payload = bank.payload_bytes.reshape(-1)
    rows = torch.stack([payload.roll(-17 * i)[:80] for i in range(200)])
    link = make_link("wifi", step_seconds=0.1)
    figures = stream_figures(link, torch.arange(200, dtype=torch.int64) + 11, rows).summary()
    assert 15.4 <= figures["wire_mbps"] <= 17.4
    assert 3.6 <= figures["hz"] <= 4.2


@pytest.mark.parametrize(
    "options, message",
    [
        ({"network": "wify"}, "network"),
        ({"network": {"name": "markov", "stay": 2.0}}, "stay"),
        ({"drives": {"holdout": 2}}, "unknown split"),
        ({"horizon": 0}, "horizon"),
        ({"budget_fracs": [0.5, 0.5]}, "twice"),
        ({"traces": "lidar_{name}.parquet"}, "placeholder {name}"),
        ({"num_traces": 4}, "num_traces=4 but the test split has 3 traces"),
        ({"reward": "paper"}, "reward"),
        ({"traces": "/nonexistent/traces.parquet"}, "not found"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_bad_options_are_refused_in_one_line(options, message):
    with pytest.raises((OptionError, ValueError), match=message) as info:
        make(**options)
    assert "\n" not in str(info.value)


def test_num_traces_keeps_the_first_traces_of_the_split():
    full, first = make().bank, make(num_traces=2).bank
    assert first.num_traces == 2
    assert torch.equal(first.trace_ids, full.trace_ids[:2]) and torch.equal(first.label, full.label[:2])
    assert torch.equal(first.payload_bytes, full.payload_bytes[:2])


def test_declared_options_match_the_maker():
    for env_id in IDS:
        entry = offbench.registry.env_registry.get(env_id)
        params = set(inspect.signature(entry.make).parameters) - {"num_envs", "seed", "split", "privileged"}
        assert params == set(entry.options)


def test_traces_export_and_replay_give_the_same_returns(tmp_path):
    env = make(num_envs=PROTOCOL.episodes_per_trial)
    for split in ("val", "test"):
        make(split=split).bank.to_parquet(tmp_path / f"lidar_{split}.parquet")
    replay = offbench.make_env("Lidar-v0", num_envs=PROTOCOL.episodes_per_trial, traces=str(tmp_path / "lidar_{split}.parquet"))
    assert torch.equal(replay.bank.payload_bytes, env.bank.payload_bytes)
    a = evaluate_policy(env, StreamPolicy(env), PROTOCOL)
    b = evaluate_policy(replay, StreamPolicy(replay), PROTOCOL)
    np.testing.assert_allclose(a["return"].to_numpy(), b["return"].to_numpy())


def test_same_seed_same_training_episodes():
    a = make(num_envs=5, seed=4, split="train").rollout(30, StreamPolicy(make(num_envs=5)), break_when_any_done=False)
    b = make(num_envs=5, seed=4, split="train").rollout(30, StreamPolicy(make(num_envs=5)), break_when_any_done=False)
    assert torch.equal(a["next", "reward"], b["next", "reward"])
    assert torch.equal(a["observation"], b["observation"])
