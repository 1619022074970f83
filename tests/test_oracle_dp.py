"""The hindsight oracle against an independent reference simulator of docs/dynamics.md.

The reference simulator plays one episode one raw action at a time, conversion rules included,
and says which actions the mask allows; a brute force over every valid raw action sequence gives
the true optimum of short episodes (the optimum over the action space every policy has).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import pytest
import torch

import offbench.baselines.oracle_dp as oracle_dp
from offbench.baselines.oracle_dp import solve_oracle
from offbench.envs.links.interface import LOST, LinkPlan
from offbench.envs.rewards import LOSSES, NO_PREDICTION, REWARD_PRESETS, RewardModel

CUSTOM = RewardModel(alpha=3.0, beta=0.5, costs=(0.3, 0.7, 1.1, 2.9))
REWARDS = {**REWARD_PRESETS, "custom": CUSTOM}
LOSS_NAMES = ("zero-one", "cross-entropy")


@functools.cache
def _loss(loss_name: str, pred: int, conf: float, label: int, num_classes: int) -> float:
    # Same dtypes as the env's caches: int64 predictions, float32 confidences.
    out = LOSSES[loss_name](
        torch.tensor([pred]), torch.tensor([conf], dtype=torch.float32), torch.tensor([label]), num_classes
    )
    return float(out[0])


@dataclasses.dataclass(frozen=True)
class Trace:
    """One episode's trace as plain tuples."""

    label: tuple[int, ...]
    robot_pred: tuple[int, ...]
    robot_conf: tuple[float, ...]
    cloud_pred: tuple[int, ...]
    cloud_conf: tuple[float, ...]


@dataclasses.dataclass(frozen=True)
class State:
    """The reference simulator's state: step, caches as (pred, conf) or None, budget, step flags,
    the step the link takes a request again and the step of the request whose answer is awaited."""

    t: int = 0
    robot: tuple[int, float] | None = None
    cloud: tuple[int, float] | None = None
    budget_left: int = 0
    robot_queried: bool = False
    cloud_queried: bool = False
    link_free: int = 0
    pending: int | None = None


@dataclasses.dataclass(frozen=True)
class Plan:
    """One episode's link plan as plain tuples (see ``LinkPlan``)."""

    arrival: tuple[int, ...]
    free_at: tuple[int, ...]

    @classmethod
    def instant(cls, horizon: int) -> Plan:
        return cls(tuple(range(horizon)), tuple(range(1, horizon + 1)))


class Reference:
    """Plain-Python episode dynamics of docs/dynamics.md: fixed budget, a link plan (default the
    instant link: answers arrive at once)."""

    def __init__(
        self,
        trace: Trace,
        budget: int,
        reward: RewardModel,
        num_classes: int,
        protocol: str,
        initial_cloud_label: bool = False,
        plan: Plan | None = None,
    ) -> None:
        self.trace = trace
        self.budget = budget
        self.reward = reward
        self.num_classes = num_classes
        self.protocol = protocol
        self.initial_cloud_label = initial_cloud_label
        self.horizon = len(trace.label)
        self.plan = plan or Plan.instant(self.horizon)

    def reset(self) -> State:
        cloud = (self.trace.label[0], 1.0) if self.initial_cloud_label else None
        return State(cloud=cloud, budget_left=self.budget)

    def done(self, state: State) -> bool:
        return state.t >= self.horizon

    def valid(self, state: State) -> tuple[bool, bool, bool, bool]:
        """The action mask of docs/dynamics.md: what a policy may choose in ``state``."""
        staged = self.protocol == "staged"
        robot_free = not (staged and state.robot_queried)
        cloud_free = self._can_send(state) and not (staged and state.cloud_queried)
        return (state.robot is not None, state.cloud is not None, robot_free, cloud_free)

    def _can_send(self, state: State) -> bool:
        return state.budget_left > 0 and state.t >= state.link_free

    def _output(self, cache: tuple[int, float] | None, t: int) -> float:
        pred, conf = cache if cache is not None else (NO_PREDICTION, 0.0)
        return _loss(self.reward.loss, pred, conf, self.trace.label[t], self.num_classes)

    def _send(self, state: State) -> State:
        """A request at step ``t``: budget, link, and the answer at once or awaited."""
        t, tr = state.t, self.trace
        arrival = self.plan.arrival[t]
        cloud, pending = state.cloud, state.pending
        if arrival == t:
            cloud = (tr.cloud_pred[t], tr.cloud_conf[t])
        elif arrival != LOST:
            pending = t
        return dataclasses.replace(
            state, cloud=cloud, pending=pending, budget_left=state.budget_left - 1, link_free=self.plan.free_at[t]
        )

    def _next_step(self, state: State) -> State:
        """End the time step; the awaited answer enters the cloud cache at the start of its step."""
        t = state.t + 1
        cloud, pending = state.cloud, state.pending
        if pending is not None and self.plan.arrival[pending] <= t:
            if t < self.horizon:
                cloud = (self.trace.cloud_pred[pending], self.trace.cloud_conf[pending])
            pending = None
        return dataclasses.replace(state, t=t, cloud=cloud, pending=pending, robot_queried=False, cloud_queried=False)

    def step(self, state: State, action: int) -> tuple[State, float, int]:
        """One decision: the next state, the reward and the executed action."""
        tr, t, beta = self.trace, state.t, self.reward.beta
        if action == 3 and not self._can_send(state):
            action = 2
        if self.protocol == "staged":
            if action == 2 and state.robot_queried:
                action = 0
            elif action == 3 and state.cloud_queried:
                action = 1
        cost = beta * self.reward.costs[action]
        if self.protocol == "paper":
            if action == 2:
                state = dataclasses.replace(state, robot=(tr.robot_pred[t], tr.robot_conf[t]))
            elif action == 3:
                state = self._send(state)
            out = state.robot if action in (0, 2) else state.cloud
            rew = -self.reward.alpha * self._output(out, t) - cost
            return self._next_step(state), rew, action
        if action == 2:
            nxt = dataclasses.replace(state, robot=(tr.robot_pred[t], tr.robot_conf[t]), robot_queried=True)
            return nxt, -cost, action
        if action == 3:
            return dataclasses.replace(self._send(state), cloud_queried=True), -cost, action
        out = state.robot if action == 0 else state.cloud
        rew = -self.reward.alpha * self._output(out, t) - cost
        return self._next_step(state), rew, action

    def option(self, state: State, executed: int) -> int | None:
        """The oracle's option index of a decision that ends a step (``None`` if it does not).

        Paper: the executed action. Staged: ``2 * q + o`` with ``q`` = robot queried + 2 * cloud
        queried in this step and ``o`` the reuse action that ends it.
        """
        if self.protocol == "paper":
            return executed
        if executed >= 2:
            return None
        return 2 * (int(state.robot_queried) + 2 * int(state.cloud_queried)) + executed

    def all_plans(self, state: State | None = None) -> list[tuple[float, tuple[int, ...]]]:
        """Brute force: return and per-step options of every valid action sequence from ``state``."""
        state = self.reset() if state is None else state
        if self.done(state):
            return [(0.0, ())]
        plans = []
        for action in self.valid_actions(state):
            nxt, rew, executed = self.step(state, action)
            opt = self.option(state, executed)
            head = () if opt is None else (opt,)
            plans += [(rew + ret, head + opts) for ret, opts in self.all_plans(nxt)]
        return plans

    def valid_actions(self, state: State) -> list[int]:
        """The actions the mask allows in ``state``."""
        return [a for a, ok in enumerate(self.valid(state)) if ok]

    def optimum(self) -> float:
        """Exact optimum by memoised search over the simulator's own states (longer episodes)."""

        @functools.cache
        def best(state: State) -> float:
            if self.done(state):
                return 0.0
            values = []
            for action in self.valid_actions(state):
                nxt, rew, _ = self.step(state, action)
                values.append(rew + best(nxt))
            return max(values)

        return best(self.reset())

    def replay(self, actions: list[int]) -> tuple[float, bool, tuple[int, ...]]:
        """Return of a plan (``-1`` padding ignored), whether every action ran as given, options.

        Every action of the plan must be valid (the mask allows it) when it is taken.
        """
        state, total, as_given, options = self.reset(), 0.0, True, ()
        plan = [a for a in actions if a >= 0]
        for action in plan:
            assert not self.done(state), "plan is longer than the episode"
            assert self.valid(state)[action], f"the plan takes the masked action {action} in {state}"
            nxt, rew, executed = self.step(state, action)
            opt = self.option(state, executed)
            options += () if opt is None else (opt,)
            state = nxt
            total += rew
            as_given &= executed == action
        assert self.done(state), "plan ends before the episode does"
        return total, as_given, options


def random_traces(n: int, horizon: int, num_classes: int, seed: int, continuous: bool) -> list[Trace]:
    """Random short traces; few classes and few confidence values so that answers coincide."""
    gen = torch.Generator().manual_seed(seed)
    traces = []
    for _ in range(n):
        label = torch.randint(num_classes, (horizon,), generator=gen)
        robot_ok = torch.rand(horizon, generator=gen) < 0.6
        robot_pred = torch.where(robot_ok, label, torch.randint(num_classes, (horizon,), generator=gen))
        cloud_ok = torch.rand(horizon, generator=gen) < 0.9
        cloud_pred = torch.where(cloud_ok, label, torch.randint(num_classes, (horizon,), generator=gen))
        if continuous:
            robot_conf = torch.rand(horizon, generator=gen)
            cloud_conf = 0.5 + 0.5 * torch.rand(horizon, generator=gen)
        else:
            levels = torch.tensor([0.37, 0.8, 1.0])
            robot_conf = levels[torch.randint(3, (horizon,), generator=gen)]
            cloud_conf = levels[torch.randint(1, 3, (horizon,), generator=gen)]
        traces.append(
            Trace(
                tuple(label.tolist()),
                tuple(robot_pred.tolist()),
                tuple(robot_conf.to(torch.float32).tolist()),
                tuple(cloud_pred.tolist()),
                tuple(cloud_conf.to(torch.float32).tolist()),
            )
        )
    return traces


def random_plans(horizon: int, n: int, seed: int, kind: str) -> list[Plan]:
    """Random link plans: ``"delays"`` (0-3 steps, sometimes busy one more step), ``"losses"``
    (answers at once or lost, timeout 1-3 steps) or ``"both"``."""
    gen = torch.Generator().manual_seed(seed)
    plans = []
    for _ in range(n):
        t = torch.arange(horizon)
        delay = torch.randint(0, 4, (horizon,), generator=gen) if kind != "losses" else torch.zeros(horizon, dtype=torch.int64)
        busy = (torch.rand(horizon, generator=gen) < 0.3).long() if kind != "losses" else torch.zeros(horizon, dtype=torch.int64)
        lost = torch.rand(horizon, generator=gen) < (0.3 if kind != "delays" else 0.0)
        timeout = torch.randint(1, 4, (horizon,), generator=gen)
        arrival = torch.where(lost, LOST, t + delay)
        free_at = torch.where(lost, t + timeout, torch.maximum(t + delay + busy, t + 1))
        plans.append(Plan(tuple(arrival.tolist()), tuple(free_at.tolist())))
    return plans


def solve(
    traces: list[Trace],
    budgets: list[int],
    reward: RewardModel,
    num_classes: int,
    protocol: str,
    init: bool = False,
    plans: list[Plan] | None = None,
):
    """solve_oracle on plain-Python traces (and link plans; default: the instant link)."""
    link = None
    if plans is not None:
        link = LinkPlan(
            arrival=torch.tensor([p.arrival for p in plans], dtype=torch.int64),
            free_at=torch.tensor([p.free_at for p in plans], dtype=torch.int64),
        )
    return solve_oracle(
        torch.tensor([tr.label for tr in traces], dtype=torch.int64),
        torch.tensor([tr.robot_pred for tr in traces], dtype=torch.int64),
        torch.tensor([tr.robot_conf for tr in traces], dtype=torch.float32),
        torch.tensor([tr.cloud_pred for tr in traces], dtype=torch.int64),
        torch.tensor([tr.cloud_conf for tr in traces], dtype=torch.float32),
        torch.tensor(budgets, dtype=torch.int64),
        reward=reward,
        num_classes=num_classes,
        protocol=protocol,
        initial_cloud_label=init,
        link=link,
    )


def _check_against_brute_force(
    traces: list[Trace],
    reward: RewardModel,
    num_classes: int,
    protocol: str,
    init: bool,
    plans: list[Plan] | None = None,
) -> None:
    """Value, replay and tie rule of every trace (over its link plan) at budgets 0, 1, T // 2, T + 2."""
    episodes, budgets, links = [], [], []
    for k, tr in enumerate(traces):
        horizon = len(tr.label)
        for budget in sorted({0, 1, horizon // 2, horizon + 2}):
            episodes.append(tr)
            budgets.append(budget)
            links.append(plans[k] if plans is not None else Plan.instant(horizon))
    sol = solve(episodes, budgets, reward, num_classes, protocol, init, links if plans is not None else None)
    width = len(episodes[0].label) * (3 if protocol == "staged" else 1)
    assert sol.value.dtype == torch.float64 and sol.value.shape == (len(episodes),)
    assert sol.actions.dtype == torch.int64 and sol.actions.shape == (len(episodes), width)
    for i, (tr, budget) in enumerate(zip(episodes, budgets)):
        ref = Reference(tr, budget, reward, num_classes, protocol, init, links[i])
        value = float(sol.value[i])
        plans = ref.all_plans()
        best = max(ret for ret, _ in plans)
        assert value == pytest.approx(best, abs=1e-9), (i, budget, tr)
        replayed, as_given, options = ref.replay(sol.actions[i].tolist())
        assert replayed == pytest.approx(value, abs=1e-9)
        assert as_given, "the plan relies on a conversion rule"
        # Tie rule: the lexicographically first optimal sequence of options.
        assert options == min(opts for ret, opts in plans if ret >= best - 1e-9)
        plan = sol.actions[i].tolist()
        # Padding only at the end.
        n_valid = sum(a >= 0 for a in plan)
        assert all(a >= 0 for a in plan[:n_valid]) and all(a == -1 for a in plan[n_valid:])


@pytest.mark.parametrize("loss", LOSS_NAMES)
@pytest.mark.parametrize("reward_name", sorted(REWARDS))
def test_paper_matches_brute_force(loss: str, reward_name: str) -> None:
    reward = dataclasses.replace(REWARDS[reward_name], loss=loss)
    seed = 7 + LOSS_NAMES.index(loss) * 10 + sorted(REWARDS).index(reward_name)
    traces = []
    for horizon in (1, 2, 4, 5, 6):
        traces += random_traces(3, horizon, 3, seed + 100 * horizon, continuous=horizon % 2 == 0)
    for tr in traces:
        _check_against_brute_force([tr], reward, 3, "paper", False)


@pytest.mark.parametrize("init", [False, True])
@pytest.mark.parametrize("loss", LOSS_NAMES)
@pytest.mark.parametrize("reward_name", sorted(REWARDS))
def test_staged_matches_brute_force(loss: str, reward_name: str, init: bool) -> None:
    reward = dataclasses.replace(REWARDS[reward_name], loss=loss)
    seed = 1000 + LOSS_NAMES.index(loss) * 10 + sorted(REWARDS).index(reward_name) + 50 * init
    for horizon in (1, 2, 3):
        traces = random_traces(3, horizon, 3, seed + 100 * horizon, continuous=horizon == 2)
        _check_against_brute_force(traces, reward, 3, "staged", init)


@pytest.mark.parametrize("kind", ["delays", "losses", "both"])
@pytest.mark.parametrize("loss", LOSS_NAMES)
@pytest.mark.parametrize("reward_name", sorted(REWARDS))
def test_paper_with_a_link_matches_brute_force(kind: str, loss: str, reward_name: str) -> None:
    reward = dataclasses.replace(REWARDS[reward_name], loss=loss)
    seed = 3000 + LOSS_NAMES.index(loss) * 10 + sorted(REWARDS).index(reward_name) + 100 * len(kind)
    for horizon in (2, 4, 6):
        traces = random_traces(3, horizon, 3, seed + horizon, continuous=horizon == 4)
        _check_against_brute_force(traces, reward, 3, "paper", False, random_plans(horizon, 3, seed + horizon, kind))


@pytest.mark.parametrize("init", [False, True])
@pytest.mark.parametrize("kind", ["delays", "losses", "both"])
@pytest.mark.parametrize("loss", LOSS_NAMES)
@pytest.mark.parametrize("reward_name", sorted(REWARDS))
def test_staged_with_a_link_matches_brute_force(kind: str, loss: str, reward_name: str, init: bool) -> None:
    reward = dataclasses.replace(REWARDS[reward_name], loss=loss)
    seed = 4000 + LOSS_NAMES.index(loss) * 10 + sorted(REWARDS).index(reward_name) + 100 * len(kind) + 7 * init
    for horizon in (2, 3):
        traces = random_traces(3, horizon, 3, seed + horizon, continuous=horizon == 2)
        _check_against_brute_force(traces, reward, 3, "staged", init, random_plans(horizon, 3, seed + horizon, kind))


@pytest.mark.slow
@pytest.mark.parametrize("protocol,init", [("paper", False), ("staged", False), ("staged", True)])
@pytest.mark.parametrize("kind", ["instant", "both"])
def test_longer_episodes_with_a_link_match_memoised_search(protocol: str, init: bool, kind: str) -> None:
    reward = REWARD_PRESETS["paper-code"]
    horizon = 14
    traces = random_traces(3, horizon, 4, 91 + len(protocol) + init, continuous=False)
    plans = random_plans(horizon, 3, 5, "both") if kind == "both" else [Plan.instant(horizon)] * 3
    budgets = [0, 2, 5, 16]
    episodes = [tr for tr in traces for _ in budgets]
    links = [p for p in plans for _ in budgets]
    sol = solve(episodes, budgets * len(traces), reward, 4, protocol, init, links)
    for i, (tr, budget) in enumerate(zip(episodes, budgets * len(traces))):
        ref = Reference(tr, budget, reward, 4, protocol, init, links[i])
        assert float(sol.value[i]) == pytest.approx(ref.optimum(), abs=1e-9)
        replayed, as_given, _ = ref.replay(sol.actions[i].tolist())
        assert as_given and replayed == pytest.approx(float(sol.value[i]), abs=1e-9)


def test_an_instant_plan_is_the_instant_link() -> None:
    """An explicit instant plan (or a delay of 0) gives exactly the plans and values of no plan."""
    episodes, budgets = _random_batch(21, 5, 12, continuous=True)
    for protocol in ("paper", "staged"):
        plain = solve(episodes, budgets, CUSTOM, 5, protocol)
        instant = solve(episodes, budgets, CUSTOM, 5, protocol, plans=[Plan.instant(12)] * len(episodes))
        assert torch.equal(plain.value, instant.value) and torch.equal(plain.actions, instant.actions)


def test_delays_and_losses_cost_something() -> None:
    """A slower, lossier link can only lower the optimum, and the budget's reduction holds."""
    episodes, budgets = _random_batch(8, 6, 12, continuous=False)
    for protocol in ("paper", "staged"):
        fast = solve(episodes, budgets, REWARD_PRESETS["paper-code"], 5, protocol)
        for kind in ("delays", "losses", "both"):
            plans = random_plans(12, len(episodes), 17, kind)
            slow = solve(episodes, budgets, REWARD_PRESETS["paper-code"], 5, protocol, plans=plans)
            assert (slow.value <= fast.value + 1e-9).all()
            assert (slow.value < fast.value - 1e-9).any()


@pytest.mark.slow
@pytest.mark.parametrize("protocol,init", [("paper", False), ("staged", False), ("staged", True)])
@pytest.mark.parametrize("loss", LOSS_NAMES)
def test_longer_episodes_match_memoised_search(protocol: str, init: bool, loss: str) -> None:
    reward = dataclasses.replace(CUSTOM if loss == "zero-one" else REWARD_PRESETS["paper-code"], loss=loss)
    horizon = 12
    traces = random_traces(2, horizon, 4, 77 + len(protocol) + init, continuous=loss == "cross-entropy")
    budgets = [0, 3, 7, 14]
    episodes = [tr for tr in traces for _ in budgets]
    sol = solve(episodes, budgets * len(traces), reward, 4, protocol, init)
    for i, (tr, budget) in enumerate(zip(episodes, budgets * len(traces))):
        ref = Reference(tr, budget, reward, 4, protocol, init)
        assert float(sol.value[i]) == pytest.approx(ref.optimum(), abs=1e-9)
        replayed, as_given, _ = ref.replay(sol.actions[i].tolist())
        assert as_given and replayed == pytest.approx(float(sol.value[i]), abs=1e-9)


def test_reference_conversion_rules() -> None:
    """The reference simulator itself follows the documented conversions."""
    tr = Trace((0, 1), (0, 1), (0.8, 0.8), (0, 1), (1.0, 1.0))
    reward = REWARD_PRESETS["paper-code"]
    paper = Reference(tr, 0, reward, 3, "paper")
    _, _, executed = paper.step(paper.reset(), 3)
    assert executed == 2
    staged = Reference(tr, 1, reward, 3, "staged")
    s = staged.reset()
    s, _, executed = staged.step(s, 3)
    assert executed == 3 and s.budget_left == 0 and s.t == 0
    s, _, executed = staged.step(s, 3)  # no budget left: becomes a robot query first
    assert executed == 2 and s.t == 0
    s, _, executed = staged.step(s, 2)  # repeated robot query: a robot reuse that ends the step
    assert executed == 0 and s.t == 1
    # An empty cache outputs no prediction.
    s2, rew, _ = staged.step(staged.reset(), 0)
    assert rew == -reward.alpha * 1.0 and s2.t == 1


def _random_batch(seed: int, n_traces: int, horizon: int, continuous: bool) -> tuple[list[Trace], list[int]]:
    traces = random_traces(n_traces, horizon, 5, seed, continuous)
    gen = torch.Generator().manual_seed(seed + 1)
    episodes, budgets = [], []
    for _ in range(3 * n_traces):
        # Repeated traces with different and equal budgets exercise the deduplication.
        episodes.append(traces[int(torch.randint(n_traces, (1,), generator=gen))])
        budgets.append(int(torch.randint(horizon + 3, (1,), generator=gen)))
    return episodes, budgets


@pytest.mark.parametrize("protocol,init", [("paper", False), ("staged", False), ("staged", True)])
@pytest.mark.parametrize("loss", LOSS_NAMES)
@pytest.mark.parametrize("linked", [False, True])
def test_batching_does_not_change_results(protocol: str, init: bool, loss: str, linked: bool, monkeypatch) -> None:
    reward = dataclasses.replace(CUSTOM, loss=loss)
    episodes, budgets = _random_batch(5 + len(protocol) + init, 6, 12, continuous=loss == "cross-entropy")
    # Two plans per trace, so that some episodes share a trace but not a link.
    plans = random_plans(12, 2, 31, "both") if linked else [Plan.instant(12)] * 2
    links = [plans[i % 2] for i in range(len(episodes))]
    together = solve(episodes, budgets, reward, 5, protocol, init, links)
    for i, (tr, budget) in enumerate(zip(episodes, budgets)):
        alone = solve([tr], [budget], reward, 5, protocol, init, [links[i]])
        assert torch.equal(alone.value, together.value[i : i + 1])
        assert torch.equal(alone.actions, together.actions[i : i + 1])
    # Forcing one trace per DP group and tiny blocks of cache tables must not change anything.
    monkeypatch.setattr(oracle_dp, "_MAX_CHUNK_STATES", 1)
    monkeypatch.setattr(oracle_dp, "_TABLE_BLOCK", 2)
    chunked = solve(episodes, budgets, reward, 5, protocol, init, links)
    assert torch.equal(chunked.value, together.value)
    assert torch.equal(chunked.actions, together.actions)
    # And the longer episodes still replay to their value.
    for i in range(0, len(episodes), 5):
        ref = Reference(episodes[i], budgets[i], reward, 5, protocol, init, links[i])
        replayed, as_given, _ = ref.replay(together.actions[i].tolist())
        assert as_given and replayed == pytest.approx(float(together.value[i]), abs=1e-9)


def test_budget_above_horizon_equals_horizon() -> None:
    episodes, _ = _random_batch(3, 4, 10, continuous=True)
    reward = REWARD_PRESETS["paper-text"]
    for protocol in ("paper", "staged"):
        high = solve(episodes, [10 + 7] * len(episodes), reward, 5, protocol)
        exact = solve(episodes, [10] * len(episodes), reward, 5, protocol)
        assert torch.equal(high.value, exact.value) and torch.equal(high.actions, exact.actions)


# Always-correct robot, labels in three segments of distinct classes.
_LABELS = (0, 0, 1, 1, 1, 2)


def _correct_robot_trace(confs: tuple[float, ...]) -> Trace:
    return Trace(_LABELS, _LABELS, confs, _LABELS, (1.0,) * len(_LABELS))


@pytest.mark.parametrize("robot_cost", [0.0, 1.0])
def test_hand_computed_zero_one(robot_cost: float) -> None:
    reward = RewardModel(alpha=10.0, beta=1.0, costs=(0.0, 0.0, robot_cost, 5.0))
    tr = _correct_robot_trace((0.8,) * 6)
    # One robot query per segment (a wrong output costs 10, a cloud query 5), reuse in between;
    # with free queries reuse still wins the tie.
    expected = -3 * robot_cost
    paper = solve([tr], [2], reward, 3, "paper")
    assert float(paper.value[0]) == expected
    assert paper.actions[0].tolist() == [2, 0, 2, 0, 0, 2]
    staged = solve([tr], [2], reward, 3, "staged")
    assert float(staged.value[0]) == expected
    assert staged.actions[0].tolist() == [2, 0, 0, 2, 0, 0, 0, 2, 0] + [-1] * 9


def test_hand_computed_cross_entropy() -> None:
    reward = RewardModel(alpha=2.0, beta=1.0, costs=(0.0, 0.0, 0.0, 5.0), loss="cross-entropy")
    confs = (0.6, 0.9, 0.7, 0.95, 0.5, 0.8)
    tr = _correct_robot_trace(confs)
    # Free robot queries and no budget: each step outputs the most confident robot answer of its
    # segment so far (re-querying replaces the cache, reusing keeps it).
    expected, best = 0.0, 0.0
    for t, conf in enumerate(torch.tensor(confs, dtype=torch.float32).tolist()):
        best = conf if t == 0 or _LABELS[t] != _LABELS[t - 1] else max(best, conf)
        expected += reward.alpha * math.log(best)
    for protocol, plan in (("paper", [2, 2, 2, 2, 0, 2]), ("staged", [2, 0, 2, 0, 2, 0, 2, 0, 0, 2, 0])):
        sol = solve([tr], [0], reward, 3, protocol)
        assert float(sol.value[0]) == pytest.approx(expected, abs=1e-5)
        assert [a for a in sol.actions[0].tolist() if a >= 0] == plan


def test_initial_cloud_label_is_free() -> None:
    # The cloud cache starts with y_0 at no cost: a constant label needs no query at all.
    tr = Trace((1, 1, 1), (0, 0, 0), (0.8,) * 3, (1, 1, 1), (1.0,) * 3)
    reward = REWARD_PRESETS["paper-code"]
    with_label = solve([tr], [3], reward, 3, "staged", init=True)
    assert float(with_label.value[0]) == 0.0
    assert with_label.actions[0].tolist()[:3] == [1, 1, 1]
    without = solve([tr], [3], reward, 3, "staged", init=False)
    assert float(without.value[0]) == -5.0


def test_invalid_arguments() -> None:
    tr = _correct_robot_trace((0.8,) * 6)
    reward = REWARD_PRESETS["paper-code"]
    with pytest.raises(ValueError, match="protocol"):
        solve([tr], [1], reward, 3, "nope")
    with pytest.raises(ValueError, match="staged"):
        solve([tr], [1], reward, 3, "paper", init=True)
    with pytest.raises(ValueError, match="non-negative"):
        solve([tr], [-1], reward, 3, "paper")
