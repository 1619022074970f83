"""Requests, pending answers and losses in the env core, over small links with known plans."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from offbench.envs.budget import FixedBudget
from offbench.envs.links.interface import LOST, InstantLink, LinkPlan, LinkPlanError
from offbench.envs.offload import OffloadEnv
from offbench.envs.synthetic import synthetic_bank
from offbench.envs.traces import TraceBank
from toy_links import ConstantDelayLink, RandomLink, ScriptedLink, uniform_from_key


def _step(env: OffloadEnv, actions) -> TensorDict:
    td = TensorDict({"action": torch.as_tensor(actions, dtype=torch.int64)}, batch_size=env.batch_size)
    return env.step(td)["next"]


def _env(link, protocol="paper", num_envs=1, horizon=6, budget_frac=1.0, **kwargs) -> OffloadEnv:
    bank = kwargs.pop("bank", None) or synthetic_bank(num_traces=4, horizon=horizon, num_classes=3, seed=2)
    return OffloadEnv(bank, num_envs=num_envs, protocol=protocol, link=link, budget_fracs=(budget_frac,), **kwargs)


LINKS = {
    "delay2": ConstantDelayLink(2),
    "delay1-busy": ConstantDelayLink(1, busy=1),
    "lost": ScriptedLink(delay=1, lost_at=(0, 3), timeout=3),
    "random": RandomLink(low=0, high=3, p_loss=0.2, timeout=2, p_busy=0.3),
}


@pytest.mark.parametrize("protocol", ["paper", "staged"])
@pytest.mark.parametrize("privileged", [False, True])
@pytest.mark.parametrize("link", sorted(LINKS))
def test_check_env_specs_with_delayed_links(protocol, privileged, link):
    env = _env(LINKS[link], protocol, num_envs=5, privileged=privileged)
    check_env_specs(env)
    rollout = env.rollout(60, break_when_any_done=False)
    obs = rollout["next", "observation"]
    assert all(env.observation_spec["observation"].is_in(obs[:, k]) for k in range(obs.shape[1]))
    assert env.observation_names[-2:] == ("cloud_pending", "pending_age")


def test_instant_link_keeps_the_observation_and_draws_no_key():
    bank = synthetic_bank(num_traces=20, horizon=6, seed=3)
    instant = OffloadEnv(bank, num_envs=8, seed=5)
    delayed = OffloadEnv(bank, num_envs=8, seed=5, link=ConstantDelayLink(1), privileged=True)
    assert "cloud_pending" not in instant.observation_names
    assert delayed.observation_names[:-2] == instant.observation_names
    a, b = instant.reset(), delayed.reset()
    # Link keys are drawn after rows and budgets: the same episodes, with a link on top.
    assert torch.equal(a["observation"], b["observation"][:, :-2])
    assert b["privileged", "link_key"].unique().numel() == 8
    # The instant link never draws from the generator: its episodes are the paper env's.
    c = OffloadEnv(bank, num_envs=8, seed=5, link=InstantLink())
    assert torch.equal(c.reset()["observation"], a["observation"])


def test_paper_protocol_with_a_delayed_answer():
    env = _env(ConstantDelayLink(2))
    label = env.bank.label
    td = env.reset()
    row = int(env._row[0])
    out = _step(env, [3])  # t=0: the answer of x_0 arrives at t=2; output is the (empty) cloud cache
    info = out["info"]
    assert info["cloud_query"].item() and not info["cloud_answer"].item() and not info["correct"].item()
    assert not info["masked"].item() and not info["lost"].item()
    assert out["action_mask"].tolist() == [[False, False, True, False]]  # the link is busy
    pending, age = env.obs_index("cloud_pending"), env.obs_index("pending_age")
    assert out["observation"][0, pending] == 1.0 and out["observation"][0, age] == pytest.approx(1 / 6)
    out = _step(env, [3])  # t=1: masked, executed as a robot query; the answer enters at t=2
    info = out["info"]
    assert info["masked"].item() and info["action"].item() == 2 and info["robot_query"].item()
    assert info["cloud_answer"].item() and info["cloud_answer_delay"].item() == 2.0
    assert out["action_mask"][0].tolist() == [True, True, True, True]
    assert out["observation"][0, pending] == 0.0 and out["observation"][0, age] == 0.0
    assert out["observation"][0, env.obs_index("cloud_age")] == pytest.approx(2 / 6)
    out = _step(env, [1])  # t=2: reuse the answer of x_0
    assert out["info", "correct"].item() == bool(label[row, 0] == label[row, 2])
    del td


def test_staged_protocol_with_a_delayed_answer():
    env = _env(ConstantDelayLink(1), protocol="staged")
    env.reset()
    out = _step(env, [3])  # t=0: sent, pending; the cloud cache stays empty within the step
    assert not out["info", "cloud_answer"].item() and not out["info", "scored"].item()
    assert out["action_mask"][0].tolist() == [False, False, True, False]
    out = _step(env, [1])  # reusing the empty cloud cache is masked: it outputs no prediction
    assert out["info", "masked"].item() and out["info", "scored"].item() and not out["info", "correct"].item()
    # The answer of x_0 entered at the start of t=1, in the transition that ended t=0.
    assert out["info", "cloud_answer"].item() and out["info", "cloud_answer_delay"].item() == 1.0
    assert out["action_mask"][0].tolist() == [False, True, True, True]


def test_a_lost_request_times_out_and_is_never_answered():
    env = _env(ScriptedLink(delay=1, lost_at=(0,), timeout=3), privileged=True)
    env.reset()
    pending = env.obs_index("cloud_pending")
    out = _step(env, [3])
    assert out["info", "lost"].item() and not out["info", "cloud_answer"].item()
    # The robot cannot tell a lost request from a slow one: it stays pending until the timeout.
    seen = [out["observation"][0, pending].item()]
    answers = []
    for _ in range(2):
        out = _step(env, [2])
        seen.append(out["observation"][0, pending].item())
        answers.append(out["info", "cloud_answer"].item())
        masks = out["action_mask"][0].tolist()
    assert seen == [1.0, 1.0, 0.0] and answers == [False, False]
    assert masks == [True, False, True, True]  # free again at t=3, the cloud cache still empty
    out = _step(env, [3])  # t=3: answered at t=4
    assert not out["info", "lost"].item()
    out = _step(env, [1])
    assert out["info", "cloud_answer"].item() is False and out["info", "correct"].item()


def test_masked_and_cloud_answer_with_the_instant_link():
    env = _env(None, protocol="paper")
    env.reset()
    out = _step(env, [0])  # reuse the empty robot cache: masked, executed as given
    assert out["info", "masked"].item() and out["info", "action"].item() == 0
    out = _step(env, [3])
    info = out["info"]
    assert info["cloud_answer"].item() and info["cloud_answer_delay"].item() == 0.0 and not info["masked"].item()
    assert not info["lost"].item()


def _bank_with_payload(payload: torch.Tensor, horizon: int | None = None) -> TraceBank:
    bank = synthetic_bank(num_traces=payload.shape[0], horizon=horizon or payload.shape[1], seed=4)
    fields = {f: getattr(bank, f) for f in ("label", "robot_pred", "robot_conf", "cloud_pred", "cloud_conf", "features")}
    return TraceBank(**fields, feature_names=bank.feature_names, num_classes=bank.num_classes, payload_bytes=payload)


class _RecordingLink(ConstantDelayLink):
    def plan(self, keys, payload_bytes):
        self.seen = (keys.clone(), payload_bytes.clone())
        return super().plan(keys, payload_bytes)


def test_payload_goes_to_the_link_and_to_bytes_sent(tmp_path):
    payload = torch.arange(2 * 5, dtype=torch.float64).reshape(2, 5) * 1000.0
    bank = _bank_with_payload(payload)
    link = _RecordingLink(1)
    env = OffloadEnv(bank, num_envs=2, link=link, budget_fracs=(1.0,))
    env.set_schedule(torch.tensor([1, 0]), torch.tensor([5, 5]), link_keys=torch.tensor([11, 12]))
    env.reset()
    assert torch.equal(link.seen[0], torch.tensor([11, 12]))
    assert torch.equal(link.seen[1], payload[[1, 0]])
    out = _step(env, [3, 2])
    assert out["info", "bytes_sent"].tolist() == [5000.0, 0.0]
    # The traces file carries the column; a bank without it uses the scenario's constant.
    again = TraceBank.from_parquet(bank.to_parquet(tmp_path / "t.parquet"))
    assert torch.equal(again.payload_bytes, payload)
    plain = synthetic_bank(num_traces=2, horizon=5, seed=4)
    env = OffloadEnv(plain, num_envs=1, payload_bytes=426_000.0, link=ConstantDelayLink(1))
    env.reset()
    assert _step(env, [3])["info", "bytes_sent"].item() == 426_000.0
    with pytest.raises(ValueError, match="per-step payload_bytes"):
        OffloadEnv(bank, payload_bytes=1.0)
    with pytest.raises(ValueError, match="non-negative"):
        OffloadEnv(plain, payload_bytes=-1.0)
    with pytest.raises(ValueError, match="payload_bytes has shape"):
        _bank_with_payload(payload[:, :2], horizon=5)
    with pytest.raises(ValueError, match="finite and non-negative"):
        _bank_with_payload(-payload)


def test_link_keys_schedule_privileged_key_and_episode_link():
    link = RandomLink(low=0, high=3, p_loss=0.3, timeout=2)
    env = _env(link, num_envs=3, privileged=True)
    env.set_schedule(torch.tensor([0, 1, 2]), torch.tensor([6, 6, 6]), link_keys=torch.tensor([7, 8, 9]))
    td = env.reset()
    assert td["privileged", "link_key"].tolist() == [7, 8, 9]
    plan = env.episode_link(td["privileged", "row"], td["privileged", "link_key"])
    expected = link.plan(torch.tensor([7, 8, 9]), torch.zeros(3, 6, dtype=torch.float64))
    assert torch.equal(plan.arrival, expected.arrival) and torch.equal(plan.free_at, expected.free_at)
    # Default schedule keys: the trace id, so every budget and trial of a trace sees one link.
    env.set_schedule(torch.tensor([2, 2, 0]), torch.tensor([1, 6, 6]))
    td = env.reset()
    assert td["privileged", "link_key"].tolist() == env.bank.trace_ids[[2, 2, 0]].tolist()
    # Training resets draw keys from the env's own generator: same seed, same keys.
    env.clear_schedule()
    k1 = _env(link, num_envs=4, privileged=True, seed=3).reset()["privileged", "link_key"]
    k2 = _env(link, num_envs=4, privileged=True, seed=3).reset()["privileged", "link_key"]
    assert torch.equal(k1, k2) and k1.unique().numel() == 4
    with pytest.raises(RuntimeError, match="privileged"):
        _env(link).episode_link(torch.tensor([0]), torch.tensor([0]))
    with pytest.raises(ValueError, match="link_keys"):
        env.set_schedule(torch.tensor([0]), torch.tensor([1]), link_keys=torch.tensor([0.5]))


def test_env_follows_the_plan_it_was_given():
    """Every cloud query's fate in the accounting matches the plan episode_link returns."""
    link = RandomLink(low=0, high=4, p_loss=0.15, timeout=3, p_busy=0.3)
    env = _env(link, num_envs=64, horizon=12, privileged=True, seed=1)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    plan = env.episode_link(td["privileged", "row"], td["privileged", "link_key"])
    sent_at = torch.full((64,), -1)
    expected_arrival = torch.full((64,), -1)
    for _ in range(12):
        mask = td["action_mask"]
        action = torch.where(mask, torch.rand(mask.shape, generator=gen), -1.0).argmax(-1)
        t = (12 - torch.round(td["observation"][:, env.obs_index("time_left")] * 12)).long()
        td = _step(env, action)
        info = td["info"]
        sent = info["cloud_query"]
        assert torch.equal(info["lost"], sent & (plan.arrival[torch.arange(64), t] == LOST))
        now = sent & (plan.arrival[torch.arange(64), t] == t)
        later = sent & (plan.arrival[torch.arange(64), t] > t)
        sent_at = torch.where(later, t, sent_at)
        expected_arrival = torch.where(later, plan.arrival[torch.arange(64), t], expected_arrival)
        arrives = (sent_at >= 0) & (expected_arrival == t + 1) & (t + 1 < 12)
        assert torch.equal(info["cloud_answer"], now | arrives)
        delay = torch.where(arrives, (expected_arrival - sent_at).float(), 0.0)
        assert torch.equal(info["cloud_answer_delay"], delay)
        # At most one request in flight: a query is only valid once the link is free again.
        sent_at = torch.where(arrives, -1, sent_at)
        assert not info["masked"].any()
    assert td["done"].all()


def test_link_plan_contract_errors():
    t = torch.arange(4).expand(2, 4)
    with pytest.raises(LinkPlanError, match="free_at"):
        LinkPlan(arrival=t.clone(), free_at=t.clone())
    with pytest.raises(LinkPlanError, match=">= t or LOST"):
        LinkPlan(arrival=t - 1, free_at=t + 1)
    with pytest.raises(LinkPlanError, match="one request in flight"):
        LinkPlan(arrival=t + 3, free_at=t + 1)
    with pytest.raises(LinkPlanError, match="integer"):
        LinkPlan(arrival=t.float(), free_at=t + 1)
    ok = LinkPlan(arrival=torch.where(t == 2, LOST, t + 1).to(torch.int32), free_at=(t + 2).to(torch.int32))
    assert ok.arrival.dtype == torch.int64 and ok.free_at.dtype == torch.int64
    instant = InstantLink().plan(torch.zeros(2, dtype=torch.int64), torch.zeros(2, 4, dtype=torch.float64))
    assert torch.equal(instant.arrival, t) and torch.equal(instant.free_at, t + 1)

    class _Short(ConstantDelayLink):
        def plan(self, keys, payload_bytes):
            return super().plan(keys, payload_bytes[:, :2])

    with pytest.raises(LinkPlanError, match="expected a LinkPlan"):
        _env(_Short(1)).reset()
    with pytest.raises(ValueError, match="Link"):
        _env("instant")


def test_budget_sits_on_top_of_the_link():
    env = _env(ConstantDelayLink(2), budget_frac=1 / 3)  # budget 2
    assert isinstance(env.budget_model, FixedBudget)
    env.reset()
    sent = [_step(env, [3])["info", "cloud_query"].item() for _ in range(6)]
    # One request every other step (the link is busy in between), two in all (the budget).
    assert sent == [True, False, True, False, False, False]


def test_uniform_from_key_is_a_pure_function():
    a = uniform_from_key(torch.tensor([1, 2, 3]), 50, 0)
    assert torch.equal(a, uniform_from_key(torch.tensor([1, 2, 3]), 50, 0))
    assert ((a >= 0) & (a < 1)).all() and 0.35 < float(a.mean()) < 0.65
    assert not torch.equal(a, uniform_from_key(torch.tensor([1, 2, 3]), 50, 1))
