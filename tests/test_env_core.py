"""The env core: specs, dynamics invariants, conversion rules, resets, network interface."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from offbench.envs.offload import OffloadEnv, budget_from_fraction
from offbench.envs.rewards import REWARD_PRESETS, RewardModel, reward_preset
from offbench.envs.synthetic import synthetic_bank


def _step(env: OffloadEnv, actions) -> TensorDict:
    td = TensorDict({"action": torch.as_tensor(actions, dtype=torch.int64)}, batch_size=env.batch_size)
    return env.step(td)["next"]


def _env(protocol="paper", num_envs=1, budget_frac=0.5, **kwargs) -> OffloadEnv:
    bank = kwargs.pop("bank", None) or synthetic_bank(num_traces=4, horizon=6, num_classes=3, seed=1)
    env = OffloadEnv(bank, num_envs=num_envs, protocol=protocol, budget_fracs=(budget_frac,), **kwargs)
    return env


@pytest.mark.parametrize("protocol", ["paper", "staged"])
@pytest.mark.parametrize("privileged", [False, True])
def test_check_env_specs(protocol, privileged):
    env = _env(protocol, num_envs=5, privileged=privileged)
    check_env_specs(env)
    rollout = env.rollout(40, break_when_any_done=False)
    assert env.observation_spec["observation"].is_in(rollout["next", "observation"][:, -1])


def test_privileged_key_only_when_asked():
    env = _env(num_envs=2)
    td = env.reset()
    assert "privileged" not in td.keys()
    assert "privileged" not in env.observation_spec.keys()
    env_p = _env(num_envs=2, privileged=True)
    td = env_p.reset()
    assert td["privileged", "budget"].shape == (2,)
    trace = env_p.episode_trace(td["privileged", "row"])
    assert torch.equal(trace["label"], env_p.bank.label[td["privileged", "row"]])
    with pytest.raises(RuntimeError, match="privileged"):
        env.episode_trace(torch.tensor([0]))


def test_paper_dynamics_by_hand():
    bank = synthetic_bank(num_traces=1, horizon=4, num_classes=3, seed=3)
    env = OffloadEnv(bank, num_envs=1, protocol="paper", budget_fracs=(0.25,))  # budget 1
    reward = env.reward_model
    td = env.reset()
    assert td["action_mask"].tolist() == [[False, False, True, True]]
    label, rp = bank.label[0], bank.robot_pred[0]

    out = _step(env, [2])  # query robot at t=0
    loss = float(rp[0] != label[0])
    assert out["reward"].item() == pytest.approx(-reward.alpha * loss - reward.beta * reward.costs[2])
    assert out["info", "robot_query"].item() and out["info", "t"].item() == 0
    assert out["action_mask"].tolist() == [[True, False, True, True]]

    env_td = out
    out = _step(env, [3])  # cloud query at t=1, uses the whole budget
    assert out["info", "cloud_query"].item() and out["info", "correct"].item()
    assert out["reward"].item() == pytest.approx(-reward.beta * reward.costs[3])
    assert not out["action_mask"][0, 3]  # no budget left

    out = _step(env, [3])  # no budget: executed as a robot query
    assert out["info", "action"].item() == 2 and not out["info", "cloud_query"].item()

    out = _step(env, [1])  # reuse the cloud answer of t=1 at t=3
    assert out["info", "action"].item() == 1
    assert out["info", "correct"].item() == bool(label[1] == label[3])
    assert out["done"].item()
    del env_td


def test_staged_conversions_and_step_structure():
    bank = synthetic_bank(num_traces=1, horizon=3, num_classes=3, seed=5)
    env = OffloadEnv(bank, num_envs=1, protocol="staged", budget_fracs=(1.0,))
    env.reset()
    t_col = env.obs_index("time_left")
    out = _step(env, [2])
    assert out["info", "t"].item() == 0 and not out["info", "scored"].item()
    assert out["observation"][0, env.obs_index("robot_queried")] == 1.0
    assert not out["action_mask"][0, 2]  # already queried the robot in this step
    out = _step(env, [2])  # a repeated robot query ends the step as "reuse robot"
    assert out["info", "action"].item() == 0 and out["info", "scored"].item()
    assert out["observation"][0, t_col] == pytest.approx(2 / 3)
    out = _step(env, [3])
    out = _step(env, [3])  # repeated cloud query -> reuse cloud, scored, correct (perfect cloud)
    assert out["info", "action"].item() == 1 and out["info", "correct"].item()
    # A whole step of robot + cloud + reuse costs both queries once.
    rewards = [_step(env, [a])["reward"].item() for a in (2, 3, 0)]
    r = env.reward_model
    assert sum(rewards[:2]) == pytest.approx(-r.beta * (r.costs[2] + r.costs[3]))


@pytest.mark.parametrize("protocol", ["paper", "staged"])
def test_invariants_under_random_actions(protocol):
    bank = synthetic_bank(num_traces=16, horizon=10, num_classes=4, seed=2)
    env = OffloadEnv(bank, num_envs=64, protocol=protocol, seed=7)
    data = env.rollout(10 * 3 * 4, break_when_any_done=False)
    info = data["next", "info"]
    budget_left = data["next", "observation"][..., env.obs_index("budget_left")]
    assert (budget_left >= 0).all()
    # Rewards decompose exactly into the loss and cost terms.
    expected = -env.reward_model.alpha * info["loss"] - info["cost"]
    assert torch.allclose(data["next", "reward"].squeeze(-1), expected)
    # Per finished episode: T scored decisions, cloud queries within the budget.
    done = data["next", "done"].squeeze(-1)
    scored = info["scored"].long().cumsum(1)
    cloud = info["cloud_query"].long().cumsum(1)
    budget = torch.round(data["observation"][..., env.obs_index("budget_frac")] * env.horizon)
    starts = data["observation"][..., env.obs_index("time_left")] == 1.0
    for e in range(env.num_envs):
        ends = done[e].nonzero().squeeze(-1).tolist()
        prev = -1
        for end in ends:
            n_scored = scored[e, end] - (scored[e, prev] if prev >= 0 else 0)
            n_cloud = cloud[e, end] - (cloud[e, prev] if prev >= 0 else 0)
            assert n_scored == env.horizon
            assert n_cloud <= budget[e, end]
            length = end - prev
            assert env.horizon <= length <= (3 * env.horizon if protocol == "staged" else env.horizon)
            assert starts[e, prev + 1]
            prev = end
    # Masks say what is valid: a masked reuse means an empty cache.
    mask = data["action_mask"]
    assert (mask[..., 2] | (protocol == "staged")).all()


def test_same_seed_same_episodes_and_partial_reset():
    bank = synthetic_bank(num_traces=50, horizon=5, seed=4)
    def play(seed):
        torch.manual_seed(0)  # the random actions of rollout() come from the global generator
        return OffloadEnv(bank, num_envs=8, seed=seed).rollout(25, break_when_any_done=False)

    a, b, c = play(11), play(11), play(12)
    assert torch.equal(a["observation"], b["observation"])
    assert not torch.equal(a["observation"], c["observation"])
    env = OffloadEnv(bank, num_envs=3, seed=0)
    td = env.reset()
    before = td["observation"].clone()
    _step(env, [2, 2, 2])
    mask = torch.tensor([[True], [False], [False]])
    out = env.reset(TensorDict({"_reset": mask}, batch_size=[3]))
    assert out["observation"][0, env.obs_index("time_left")] == 1.0
    # Untouched slots keep their state (they stepped once), the reset slot starts afresh.
    out = _step(env, [0, 0, 0])
    assert out["info", "t"].tolist() == [0, 1, 1]
    assert out["info", "correct"][0].item() is False  # the reset slot's robot cache is empty
    del before


def test_schedule_plays_given_episodes():
    bank = synthetic_bank(num_traces=10, horizon=4, seed=0)
    env = OffloadEnv(bank, num_envs=2, privileged=True)
    env.set_schedule(torch.tensor([3, 7, 5]), torch.tensor([1, 2, 4]))
    td = env.reset()
    assert td["privileged", "trace_id"].tolist() == [3, 7]
    assert td["privileged", "budget"].tolist() == [1, 2]
    for _ in range(4):
        out = _step(env, [2, 2])
    td = env.reset(TensorDict({"_reset": torch.tensor([[True], [True]])}, batch_size=[2]))
    assert td["privileged", "trace_id"][0].item() == 5
    assert td["privileged", "budget"][0].item() == 4
    assert out["info", "episode"].tolist() == [0, 1]
    # Slot 1's schedule is done: it replays its last episode, which belongs to no schedule entry.
    assert td["privileged", "trace_id"][1].item() == 7 and td["privileged", "budget"][1].item() == 2
    out = _step(env, [2, 2])
    assert out["info", "episode"].tolist() == [2, -1]
    # A slot with no scheduled episode at all samples training episodes.
    env = OffloadEnv(bank, num_envs=3, privileged=True, seed=1)
    env.set_schedule(torch.tensor([3, 7]), torch.tensor([1, 2]))
    td = env.reset()
    assert td["privileged", "trace_id"][:2].tolist() == [3, 7]
    assert _step(env, [2, 2, 2])["info", "episode"].tolist() == [0, 1, -1]


def test_bad_inputs_raise_clear_errors():
    bank = synthetic_bank()
    with pytest.raises(ValueError, match="protocol"):
        OffloadEnv(bank, protocol="fancy")
    with pytest.raises(ValueError, match=r"outside \(0, 1\]"):
        OffloadEnv(bank, budget_fracs=(1.5,))
    with pytest.raises(ValueError, match="staged"):
        OffloadEnv(bank, protocol="paper", initial_cloud_label=True)
    with pytest.raises(ValueError, match="unknown reward preset 'paper-txt'; did you mean paper-text"):
        reward_preset("paper-txt")
    with pytest.raises(ValueError, match="outside"):
        budget_from_fraction(0.0, 80)


def test_reward_presets_match_reference():
    code, text = REWARD_PRESETS["paper-code"], REWARD_PRESETS["paper-text"]
    assert (code.alpha, code.beta, code.costs) == (10.0, 1.0, (0.0, 0.0, 1.0, 5.0))
    assert (text.alpha, text.beta, text.costs) == (1.0, 7.0, (0.0, 0.0, 0.4, 8.0))
    assert budget_from_fraction(0.1, 80) == 8 and budget_from_fraction(0.7, 80) == 56
    custom = reward_preset("paper-code", loss="cross-entropy")
    assert custom.loss == "cross-entropy" and custom.preset == "paper-code"
    with pytest.raises(ValueError, match="non-negative"):
        RewardModel(alpha=1, beta=1, costs=(0, 0, -1, 1))


def test_initial_cloud_label_quirk():
    bank = synthetic_bank(num_traces=2, horizon=4, seed=9)
    env = OffloadEnv(bank, num_envs=2, protocol="staged", initial_cloud_label=True)
    td = env.reset()
    assert td["action_mask"][:, 1].all()
    out = _step(env, [1, 1])  # reuse the free cloud answer: correct at t = 0
    assert out["info", "correct"].all()
