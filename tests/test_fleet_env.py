"""The fleet env: specs, the shared uplink's sharing rule, and a fleet of one replaying the single-robot env."""

from __future__ import annotations

import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from offbench.envs.fleet import FLEET_GROUP, FleetEnv, FleetLink, robot_keys, share_step
from offbench.envs.links.link import CongestedLink
from offbench.envs.links.loss import GilbertElliott
from offbench.envs.links.spec import make_link
from offbench.envs.offload import OffloadEnv
from offbench.envs.synthetic import synthetic_bank

#: A Markov uplink of 2-40 Mbit/s: a 60 KB request takes from a fraction of a step to several steps.
SLOW = {"name": "markov", "levels": [2.0, 8.0, 40.0], "stay": 0.8, "sigma": 0.3, "jump": "uniform",
        "overhead": 1.23, "compute_seconds": 0.02, "downlink_seconds": 0.05, "timeout_steps": 4, "loss": None}
PAYLOAD = 60_000.0


def _bank(num_traces: int = 12, horizon: int = 24):
    return synthetic_bank(num_traces, horizon, seed=3)


# ----------------------------------------------------------------------------- the sharing rule
def _processor_sharing(remaining: list[float], capacity: float) -> tuple[list[float], list[float]]:
    """Event by event: equal shares among the uploads in flight, over one step of ``capacity`` bytes."""
    left = list(remaining)
    finish = [math.inf] * len(left)
    now = 0.0
    while True:
        active = [i for i, r in enumerate(left) if r > 0 and finish[i] == math.inf]
        if not active or capacity <= 0:
            break
        rate = capacity / len(active)
        smallest = min(left[i] for i in active)
        dt = smallest / rate
        if now + dt > 1.0 + 1e-12:
            for i in active:
                left[i] -= rate * (1.0 - now)
            break
        now += dt
        for i in active:
            left[i] -= rate * dt
            if left[i] <= 1e-9 * max(1.0, smallest):
                left[i], finish[i] = 0.0, now
    return left, finish


@pytest.mark.parametrize("seed", range(20))
def test_share_step_is_processor_sharing(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    n = 1 + seed % 6
    remaining = torch.rand(1, n, generator=g, dtype=torch.float64) * 100.0
    remaining[torch.rand(1, n, generator=g) < 0.3] = 0.0  # some robots have nothing in flight
    capacity = torch.rand(1, generator=g, dtype=torch.float64) * 150.0
    left, ends, offset = share_step(remaining, capacity)
    want_left, want_finish = _processor_sharing(remaining[0].tolist(), float(capacity))
    for i in range(n):
        if remaining[0, i] == 0:
            assert not ends[0, i]
            continue
        assert bool(ends[0, i]) == (want_finish[i] < math.inf)
        if ends[0, i]:
            assert float(offset[0, i]) == pytest.approx(want_finish[i], rel=1e-9, abs=1e-12)
            assert float(left[0, i]) == 0.0
        else:
            assert float(left[0, i]) == pytest.approx(want_left[i], rel=1e-9, abs=1e-9)
    # The link is work-conserving: it serves all it can.
    served = float((remaining - left).sum())
    assert served == pytest.approx(min(float(capacity), float(remaining.sum())), rel=1e-12)


def test_share_step_equal_uploads_end_together_and_zero_capacity_serves_nothing() -> None:
    left, ends, offset = share_step(torch.tensor([[10.0, 10.0, 10.0, 0.0]], dtype=torch.float64), torch.tensor([60.0]))
    assert ends.tolist() == [[True, True, True, False]]
    assert offset[0, :3].tolist() == pytest.approx([0.5, 0.5, 0.5])
    left, ends, _ = share_step(torch.tensor([[10.0, 5.0]], dtype=torch.float64), torch.tensor([0.0], dtype=torch.float64))
    assert left.tolist() == [[10.0, 5.0]] and not bool(ends.any())


# ----------------------------------------------------------------------------- the env
def test_specs_follow_torchrl_multi_agent_layout() -> None:
    env = FleetEnv(_bank(), robots=3, num_envs=4, payload_bytes=PAYLOAD, link=FleetLink.from_spec(SLOW))
    check_env_specs(env)
    td = env.reset()
    assert td[FLEET_GROUP, "observation"].shape == (4, 3, len(env.observation_names))
    assert td[FLEET_GROUP, "action_mask"].shape == (4, 3, 4)
    assert td["state"].shape == (4, 3 * len(env.observation_names))
    assert env.full_action_spec[FLEET_GROUP, "action"].shape == (4, 3)
    assert env.full_reward_spec[FLEET_GROUP, "reward"].shape == (4, 3, 1)
    assert env.full_done_spec["done"].shape == (4, 1)


def test_bad_arguments_are_refused_with_the_reason() -> None:
    bank = _bank()
    with pytest.raises(ValueError, match="robots must be an integer in"):
        FleetEnv(bank, robots=0, payload_bytes=PAYLOAD)
    with pytest.raises(ValueError, match="robots must be an integer in"):
        FleetEnv(bank, robots=17, payload_bytes=PAYLOAD)
    with pytest.raises(ValueError, match="need a size"):
        FleetEnv(bank, robots=2)
    with pytest.raises(ValueError, match="not the instant link"):
        FleetLink.from_spec("instant")
    env = FleetEnv(bank, robots=2, payload_bytes=PAYLOAD)
    with pytest.raises(ValueError, match=r"rows must be \[episodes, 2\]"):
        env.set_schedule(torch.zeros(3, dtype=torch.int64), torch.zeros(3, dtype=torch.int64))


def _scripted_actions(episodes: int, horizon: int, seed: int) -> torch.Tensor:
    # Many cloud queries, so that the link is busy: 0/1/2/3 with weights 1/1/1/3.
    g = torch.Generator().manual_seed(seed)
    choice = torch.multinomial(torch.tensor([1.0, 1.0, 1.0, 3.0]), episodes * horizon, replacement=True, generator=g)
    return choice.reshape(episodes, horizon)


def _valid(action: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    ok = mask.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    return torch.where(ok, action, 2)


class _LossPattern(GilbertElliott):
    """Loses the requests sent at steps 1, 4, 7, ... whatever the key (so that two envs can share it)."""

    def lost(self, keys: torch.Tensor, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
        bad = (torch.arange(steps) % 3 == 1).expand(len(keys), steps)
        return bad.clone(), bad.clone()


def _links(lossy: bool) -> tuple[CongestedLink, FleetLink]:
    base = make_link(SLOW, 0.1)
    loss = _LossPattern() if lossy else None
    common = dict(loss=loss, overhead=base.overhead, compute_seconds=base.compute_seconds,
                  downlink_seconds=base.downlink_seconds, timeout_steps=base.timeout_steps, step_seconds=0.1)
    return CongestedLink(base.capacity, **common), FleetLink(base.capacity, **common)


@pytest.mark.parametrize("lossy", [False, True], ids=["delivered", "lost"])
def test_a_fleet_of_one_replays_the_single_robot_env_exactly(lossy: bool) -> None:
    bank = _bank()
    E, T = 12, bank.horizon
    rows = torch.arange(E) % bank.num_traces
    budgets = torch.tensor([2, 5, 12, 24] * 3)
    keys = torch.arange(E, dtype=torch.int64) * 7919 + 11
    single_link, fleet_link = _links(lossy)
    single = OffloadEnv(bank, num_envs=E, link=single_link, payload_bytes=PAYLOAD)
    fleet = FleetEnv(bank, robots=1, num_envs=E, link=fleet_link, payload_bytes=PAYLOAD)
    single.set_schedule(rows, budgets, link_keys=keys)
    fleet.set_schedule(rows[:, None], budgets, link_keys=keys)
    a, b = single.reset(), fleet.reset()
    plan = _scripted_actions(E, T, seed=5)
    width = len(single.observation_names)
    assert fleet.observation_names[:width] == single.observation_names
    delays, lost = [], 0
    for t in range(T):
        obs_a, obs_b = a["observation"], b[FLEET_GROUP, "observation"][:, 0]
        torch.testing.assert_close(obs_b[:, :width], obs_a, rtol=0, atol=0)
        assert torch.equal(b[FLEET_GROUP, "action_mask"][:, 0], a["action_mask"])
        action = _valid(plan[:, t], a["action_mask"])
        a = single.step(a.set("action", action))["next"]
        b = fleet.step(b.set((FLEET_GROUP, "action"), action[:, None]))["next"]
        assert torch.equal(b[FLEET_GROUP, "reward"][:, 0], a["reward"])
        assert torch.equal(b[FLEET_GROUP, "info", "cloud_answer"][:, 0], a["info", "cloud_answer"])
        assert torch.equal(b[FLEET_GROUP, "info", "cloud_answer_delay"][:, 0], a["info", "cloud_answer_delay"])
        assert torch.equal(b[FLEET_GROUP, "info", "lost"][:, 0], a["info", "lost"])
        delays.append(a["info", "cloud_answer_delay"][a["info", "cloud_answer"]])
        lost += int(a["info", "lost"].sum())
    assert bool(b["done"].all())
    assert (lost > 0) == lossy
    # The case is not trivial: answers came back after one step and after several.
    seen = torch.cat(delays)
    assert {1, 2} <= set(seen.long().tolist()) and float(seen.max()) >= 3


def test_losses_are_one_channel_per_robot() -> None:
    spec = {**SLOW, "loss": {"name": "gilbert-elliott", "p": 0.3, "r": 0.3, "loss_good": 0.0, "loss_bad": 1.0}}
    link = FleetLink.from_spec(spec)
    keys = torch.tensor([1, 2, 3], dtype=torch.int64)
    lost = link.lost(keys, robots=4, steps=50)
    assert lost.shape == (3, 4, 50)
    # Robot i's channel is the single-robot overlay under robot i's key.
    want, _ = link.loss.lost(robot_keys(keys, 4).reshape(-1), 50)
    assert torch.equal(lost, want.reshape(3, 4, 50))
    assert not torch.equal(lost[:, 0], lost[:, 1])  # independent channels, not one copied


def _stream_everything(env: FleetEnv, episodes: int) -> torch.Tensor:
    """Every robot asks the cloud whenever its link takes a request; the mean answer delay."""
    rows = torch.arange(episodes * env.robots).reshape(episodes, env.robots) % env.bank.num_traces
    env.set_schedule(rows, torch.full((episodes,), env.horizon), link_keys=torch.arange(episodes, dtype=torch.int64))
    td = env.reset()
    delays = []
    for _ in range(env.horizon):
        mask = td[FLEET_GROUP, "action_mask"]
        action = torch.where(mask[..., 3], 3, 2)
        td = env.step(td.set((FLEET_GROUP, "action"), action))["next"]
        info = td[FLEET_GROUP, "info"]
        delays.append(info["cloud_answer_delay"][info["cloud_answer"]])
    return torch.cat(delays).mean()


def test_robots_slow_each_other_down() -> None:
    bank = _bank(16, 24)
    link = FleetLink.from_spec({**SLOW, "levels": [4.0, 8.0]})
    alone = _stream_everything(FleetEnv(bank, robots=1, num_envs=8, link=link, payload_bytes=PAYLOAD), 8)
    four = _stream_everything(FleetEnv(bank, robots=4, num_envs=8, link=link, payload_bytes=PAYLOAD), 8)
    assert float(four) > 1.5 * float(alone)


def test_same_schedule_same_returns_and_robot_features() -> None:
    bank = _bank()
    link = FleetLink.from_spec(SLOW)

    def play() -> torch.Tensor:
        env = FleetEnv(bank, robots=3, num_envs=4, link=link, payload_bytes=PAYLOAD, seed=9)
        td = env.reset()
        index = td[FLEET_GROUP, "observation"][..., env.obs_index("robot_index")]
        assert index[0].tolist() == [0.0, 0.5, 1.0]
        total = torch.zeros(4, 3)
        for t in range(bank.horizon):
            action = _valid(_scripted_actions(12, bank.horizon, 1)[:, t].reshape(4, 3), td[FLEET_GROUP, "action_mask"])
            td = env.step(td.set((FLEET_GROUP, "action"), action))["next"]
            total += td[FLEET_GROUP, "reward"].squeeze(-1)
            others = td[FLEET_GROUP, "observation"][..., env.obs_index("others_uploading")]
            assert bool(((others >= 0) & (others <= 1)).all())
        return total

    assert torch.equal(play(), play())


#: Tiny LIDAR drives (as tests/test_lidar_env.py's): the fleet helper on real scans, built in seconds.
TINY_LIDAR = {"drives": {"fit": 3, "train": 1, "val": 1, "test": 1}, "drive_steps": 60, "horizon": 20, "eval_stride": 20}


def test_the_lidar_fleet_uses_the_shared_scenario_traces_and_the_cellular_uplink() -> None:
    from offbench.envs.fleet import LIDAR_FLEET_ID, make_lidar_fleet
    from offbench.envs.lidar.scenario import make_lidar

    fleet = make_lidar_fleet(3, num_envs=2, split="test", **TINY_LIDAR)
    single = make_lidar(split="test", env_id="Lidar-Shared-v0", **TINY_LIDAR)
    assert fleet.env_id == LIDAR_FLEET_ID and fleet.robots == 3 and fleet.horizon == 20
    assert torch.equal(fleet.bank.payload_bytes, single.bank.payload_bytes)
    assert fleet.link.name == "cellular" and fleet.link.loss is not None
    assert fleet.link.timeout_steps == single.link.timeout_steps and fleet.link.overhead == single.link.overhead
    check_env_specs(fleet)
    with pytest.raises(ValueError, match="2 to 16 robots"):
        make_lidar_fleet(1, **TINY_LIDAR)
