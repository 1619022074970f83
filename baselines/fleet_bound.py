"""An upper bound on a fleet's hindsight optimum: each robot relaxed, priced per byte of the uplink.

The fleet's joint hindsight optimum couples every robot through the shared uplink and is out of
reach beyond tiny fleets. This module bounds it from above by a Lagrangian relaxation whose every
step keeps the bound valid (docs/dynamics.md, "A bound on the fleet's optimum", gives the argument):

1. **Each robot alone on the whole uplink.** A robot's upload is never served faster than the whole
   capacity, so in the fleet each of its requests ends its upload, arrives and frees its link no
   earlier than it would alone (:func:`alone_plans`: the capacity of the fleet's key, the robot's
   own loss channel).
2. **Answers may enter the cache late.** An earlier answer is not always worth more (a later one
   leaves the older answer in the cache for steps where the older one is right; see
   tests/test_fleet_bound.py), so in the relaxed problem a delivered answer enters the robot's
   cloud cache at any step the robot chooses from its arrival alone until it sends its next
   request, or never. Every fleet trajectory of the robot is then a trajectory of its relaxed
   problem with the same rewards (its real arrivals are among the allowed entry steps).
3. **A price per byte.** In the fleet, the answers that enter caches before ``T`` were uploaded
   before ``T``, so their wire bytes sum to at most ``C``, the bytes the uplink carries in the
   episode. For any price ``lambda >= 0``,
   ``OPT <= sum_i max_relaxed (R_i - lambda W_i) + lambda C``, with ``W_i`` the wire bytes of
   robot ``i``'s answers that entered its cache. :func:`fleet_bound` takes the smallest such value
   over a grid of prices (any price gives a valid bound, so no exact minimisation is needed).

The relaxed robot's problem is solved exactly by backward induction (:func:`relaxed_values`) over
the state (budget left, robot cache, cloud cache, pending request), for every budget at once.
Zero-one loss and the paper protocol only (the losses of a cache then depend on its class alone).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from offbench.envs.fleet.env import FleetEnv
from offbench.envs.fleet.link import FleetLink
from offbench.envs.links.link import ARRIVAL_TOLERANCE
from offbench.envs.rewards import RewardModel

__all__ = [
    "AlonePlans", "alone_plans", "RobotEpisodes", "robot_episodes", "relaxed_values", "relaxed_plans", "PlannedFleetPolicy", "fleet_bound", "FleetBound",
    "feasible_fleet_returns", "PRICE_GRID",
]

#: Fleets (distinct traces and link key) whose relaxed problems are solved at once.
BOUND_CHUNK = 8
#: Prices tried, as fractions of the price at which no answer is worth its bytes (plus zero).
PRICE_GRID = (0.0, *(2.0 ** -k for k in range(20, -1, -1)))


@dataclass(frozen=True)
class AlonePlans:
    """What each robot's requests would do alone on the whole uplink: ``[F, N, T]`` each.

    ``arrival`` is the step its answer is in the cache from (``T`` or later: never within the
    episode), ``free_at`` the step its link takes the next request, ``lost`` whether it is lost,
    ``wire`` its wire bytes.
    """

    arrival: torch.Tensor
    free_at: torch.Tensor
    lost: torch.Tensor
    wire: torch.Tensor


def alone_plans(link: FleetLink, fleet_keys: torch.Tensor, payload: torch.Tensor) -> AlonePlans:
    """Each robot's plan alone on the fleet's uplink (the capacity of the fleet's key, its own losses).

    Args:
        link: the fleet's link.
        fleet_keys: ``[F]`` the fleets' link keys.
        payload: ``[F, N, T]`` payload bytes of a request each robot would send at each step.
    """
    F, N, T = payload.shape
    per_step = link.bytes_per_step(fleet_keys, T)  # [F, T]
    share = per_step / (1e6 / 8.0 * link.step_seconds)  # back to Mbit/s for upload_end_steps
    wire = payload.to(torch.float64) * link.overhead
    end = link.single.upload_end_steps(
        share.repeat_interleave(N, dim=0), wire.reshape(F * N, T)
    ).reshape(F, N, T)
    t = torch.arange(T, dtype=torch.int64)
    finite = torch.isfinite(end)
    ready = torch.where(finite, end + link.latency_steps, float(T))
    arrival = torch.where(finite, torch.ceil(ready - ARRIVAL_TOLERANCE), float(T)).to(torch.int64)
    arrival = torch.maximum(arrival.clamp(max=T), t)
    upload_done = torch.where(finite, torch.ceil(end - ARRIVAL_TOLERANCE), float(T)).to(torch.int64).clamp(max=T)
    lost = link.lost(fleet_keys, N, T)
    free_delivered = torch.maximum(arrival, t + 1)
    free_lost = torch.maximum(torch.maximum(t + link.timeout_steps, upload_done), t + 1)
    return AlonePlans(arrival=arrival, free_at=torch.where(lost, free_lost, free_delivered), lost=lost, wire=wire)


@dataclass(frozen=True)
class RobotEpisodes:
    """Each robot-episode's relaxed problem: its trace and its plan alone, ``[E, T]`` each."""

    label: torch.Tensor
    robot_pred: torch.Tensor
    cloud_pred: torch.Tensor
    arrival: torch.Tensor
    free_at: torch.Tensor
    lost: torch.Tensor
    wire: torch.Tensor


def robot_episodes(env: FleetEnv, rows: torch.Tensor, link_keys: torch.Tensor) -> RobotEpisodes:
    """The relaxed problems of the robots of fleet episodes ``rows`` ``[F, N]``, robot-major per fleet."""
    F, N = rows.shape
    T = env.horizon
    plans = alone_plans(env.link, link_keys, env._payload.reshape(env.bank.num_traces, T)[rows])
    flat = rows.reshape(-1)
    return RobotEpisodes(
        label=env.bank.label[flat], robot_pred=env.bank.robot_pred[flat], cloud_pred=env.bank.cloud_pred[flat],
        **{name: getattr(plans, name).reshape(F * N, T) for name in ("arrival", "free_at", "lost", "wire")},
    )


#: Slots of the pending state that are not a request in flight: nothing pending, and a request
#: that stays pending to the end of the episode (its link never frees within ``T``).
_NONE, _STUCK = 0, 1


@dataclass
class _Layout:
    """The relaxed robot's pending slot, for a batch of robot-episodes ``[E, T]``.

    Slot 0: nothing pending; 1: a request pending to the end of the episode; ``2 + tau mod (D + 1)``:
    a request sent at ``tau`` in flight (not yet arrived, or lost and its link not yet free);
    ``D + 3 + k``: a delivered answer of class ``k`` the robot holds, to enter at a step of its
    choosing (or never). ``D`` is the longest time a request of the batch is in flight, so the one
    request in flight at a time was sent within the last ``D`` steps and its send step modulo
    ``D + 1`` names it; it keeps that slot while in flight. The slot has ``D + 3 + K`` values
    instead of one per send step.
    """

    D: int
    K: int
    stuck: torch.Tensor  # [E, T] a request sent then stays pending to the end
    now: torch.Tensor  # [E, T] its answer is delivered at its send step
    resolve: torch.Tensor  # [E, T] the step it stops being in flight (arrival, or a lost one's free step)

    @property
    def size(self) -> int:
        return self.D + 3 + self.K

    def flight(self, tau):
        return 2 + tau % (self.D + 1)

    def held(self, k):
        return self.D + 3 + k


def _layout(episodes: RobotEpisodes, num_classes: int) -> _Layout:
    T = episodes.label.shape[1]
    t = torch.arange(T)
    resolve = torch.where(episodes.lost, episodes.free_at, episodes.arrival)
    stuck = resolve >= T
    now = ~episodes.lost & (episodes.arrival == t)
    flight = ~stuck & ~now
    D = int((resolve - t)[flight].max()) if bool(flight.any()) else 1
    return _Layout(D=max(D, 1), K=num_classes, stuck=stuck, now=now, resolve=resolve)


def _most_sends(lay: _Layout) -> int:
    """The most requests any robot-episode of the batch can send in ``T`` steps (exact: the longest
    chain of sends, each at or after the step the previous one's link frees)."""
    E, T = lay.resolve.shape
    after = torch.where(lay.stuck, T, torch.maximum(lay.resolve, torch.arange(T) + 1)).clamp(max=T)
    most = torch.zeros(E, T + 1, dtype=torch.int64)
    rows = torch.arange(E)
    for t in range(T - 1, -1, -1):
        most[:, t] = torch.maximum(most[:, t + 1], 1 + most[rows, after[:, t]])
    return int(most[:, 0].max())


@dataclass
class _Decisions:
    """The optimal choices of each step (last step first), for :func:`_replay`; states are indexed
    ``[E, slot, b, robot cache, cloud cache]``."""

    act: list  # [E, P, B+1, K1, K1] the action (0-3)
    send: list  # [E, B+1, K1, K1] for a send answered at once: 0 drop, 1 hold, 2 enter
    arrive: list  # [E, D+1, B+1, K1, K1] for an answer arriving in flight slot s: 0 drop, 1 hold, 2 enter
    enter: list  # [E, K, B+1, K1, K1] a held answer of class k enters at the step's start


def _relaxed(episodes: RobotEpisodes, num_classes: int, reward: RewardModel, price, max_budget: int | None,
             record: bool) -> tuple[torch.Tensor, _Layout, _Decisions | None]:
    """Backward induction of the relaxed robot (see :func:`relaxed_values`)."""
    if reward.loss != "zero-one":
        raise ValueError(f"the fleet bound supports the zero-one loss only, not {reward.loss!r}")
    label, robot_pred, cloud_pred = episodes.label, episodes.robot_pred, episodes.cloud_pred
    lost, wire = episodes.lost, episodes.wire
    E, T = label.shape
    B_all = T if max_budget is None else int(max_budget)
    K1 = num_classes + 1
    lay = _layout(episodes, num_classes)
    D, P, H = lay.D, lay.size, lay.held(0)
    # Budgets above the most requests the robot could ever send are worth the same: solve up to it.
    B = min(B_all, _most_sends(lay))
    alpha = float(reward.alpha)
    pen = [float(x) for x in reward.action_penalty()]
    price = torch.as_tensor(price, dtype=torch.float64).expand(E).clone()
    neg = -math.inf
    values = torch.arange(K1)  # cache value v: 0 empty, 1 + k class k
    # loss[e, v, t] of outputting cache value v at step t (an empty cache is wrong).
    loss = ((values[None, :, None] - 1) != label[:, None, :]).to(torch.float64)
    r_now, c_now = robot_pred + 1, cloud_pred + 1
    charge = price[:, None] * wire.to(torch.float64)  # [E, T]: paid when an answer is taken
    rows = torch.arange(E)
    ages = torch.arange(1, D + 1)
    # Outputting an empty cache is not allowed: -inf (actions 0 and 1).
    empty = torch.where(values >= 1, 0.0, neg).to(torch.float64)
    V = torch.zeros(E, P, B + 1, K1, K1, dtype=torch.float64)
    decisions = _Decisions([], [], [], []) if record else None
    for t in range(T - 1, -1, -1):
        # V is the value at t + 1; a request in flight keeps its slot, so it is also the value of
        # keeping the slot through step t.
        lt = loss[:, :, t]  # [E, K1]
        out_c = -alpha * lt.view(E, 1, 1, 1, K1)
        # Actions 0 and 1 keep the slot and the caches: the better of the two caches.
        m0 = (-alpha * lt - pen[0] + empty).view(E, 1, 1, K1, 1)
        m1 = out_c - pen[1] + empty
        W = V + torch.maximum(m0, m1)
        # Action 2: the robot's answer now, into its cache.
        a2 = (-alpha * lt[rows, r_now[:, t]] - pen[2]).view(E, 1, 1, 1) + V[rows, :, :, r_now[:, t]]
        a2 = a2.unsqueeze(3)  # [E, P, B+1, 1, K1]
        if record:
            act = torch.where(a2 > W, 2, (m1 > m0).to(torch.int64).expand_as(W))
        W = torch.maximum(W, a2)
        # Action 3: a request at t, for budgets b >= 1 (reading V at b - 1), from nothing pending
        # or while holding an answer (which it replaces).
        Vb = V[:, :, :-1]
        c_new = c_now[:, t]
        target = torch.where(lay.stuck[:, t], _STUCK, torch.where(lay.now[:, t], _NONE, lay.flight(t)))  # [E]
        base = out_c[:, 0] - pen[3]  # [E, 1, 1, K1]: the cloud cache answers meanwhile
        keep = base + Vb[rows, target]  # [E, B, K1, K1]
        now = lay.now[:, t]
        if bool(now.any()):
            hold = base - charge[:, t].view(E, 1, 1, 1) + Vb[rows, H + cloud_pred[:, t]]
            enter = (-alpha * lt[rows, c_new] - pen[3] - charge[:, t]).view(E, 1, 1) + Vb[rows, _NONE, :, :, c_new]
            options = torch.stack(torch.broadcast_tensors(keep, hold, enter.unsqueeze(-1)), dim=-1)
            best3 = torch.where(now.view(E, 1, 1, 1), options.max(-1).values, keep)
            how = torch.where(now.view(E, 1, 1, 1), options.argmax(-1), 0)
        else:
            best3, how = keep, None
        if record:
            for s in (slice(_NONE, _NONE + 1), slice(H, P)):
                act[:, s, 1:] = torch.where(best3.unsqueeze(1) > W[:, s, 1:], 3, act[:, s, 1:])
            decisions.act.append(act.to(torch.int8))
            send = torch.zeros(E, B + 1, K1, K1, dtype=torch.int8)
            if how is not None:
                send[:, 1:] = how
            decisions.send.append(send)
        W[:, _NONE, 1:] = torch.maximum(W[:, _NONE, 1:], best3)
        W[:, H:, 1:] = torch.maximum(W[:, H:, 1:], best3.unsqueeze(1))
        # The slot at the start of step t: an answer in flight arrives (drop it, hold it or enter
        # it, paying its bytes for the last two), a lost request's link frees, a held answer enters.
        tau = (t - ages).clamp(min=0)  # [D] send steps of the requests that can be in flight
        resolved = (t - ages >= 0) & (lay.resolve[:, tau] == t)  # [E, D]
        arrives = resolved & ~lost[:, tau]
        frees = resolved & lost[:, tau]
        none = W[:, _NONE]  # [E, B+1, K1, K1]
        if record:
            arrive = torch.zeros(E, D + 1, B + 1, K1, K1, dtype=torch.int8)
        cols = frees.any(0).nonzero().squeeze(1)
        if cols.numel():
            slots = lay.flight(tau[cols])
            W[:, slots] = torch.where(frees[:, cols].view(E, -1, 1, 1, 1), none.unsqueeze(1), W[:, slots])
        cols = arrives.any(0).nonzero().squeeze(1)
        if cols.numel():
            tc = tau[cols]
            slots = lay.flight(tc)
            paid = charge[:, tc].view(E, -1, 1, 1, 1)
            entered = none[rows[:, None], :, :, c_now[:, tc]].unsqueeze(-1) - paid  # [E, A, B+1, K1, 1]
            taken = W[rows[:, None], H + cloud_pred[:, tc]] - paid  # [E, A, B+1, K1, K1]
            choices = torch.stack(torch.broadcast_tensors(none.unsqueeze(1), taken, entered), dim=-1)
            here = arrives[:, cols].view(E, -1, 1, 1, 1)
            W[:, slots] = torch.where(here, choices.max(-1).values, W[:, slots])
            if record:
                arrive[:, slots - 2] = torch.where(here, choices.argmax(-1), 0).to(torch.int8)
        enter_held = none[..., 1:].permute(0, 3, 1, 2).unsqueeze(-1)  # [E, K, B+1, K1, 1]: cache k + 1
        if record:
            decisions.arrive.append(arrive)
            decisions.enter.append(enter_held > W[:, H:])
        W[:, H:] = torch.maximum(W[:, H:], enter_held)
        V = W
    value = V[:, _NONE, :, 0, 0]
    if B < B_all:
        value = value[:, torch.arange(B_all + 1).clamp(max=B)]
    return value, lay, decisions


def relaxed_values(
    episodes: RobotEpisodes,
    num_classes: int,
    reward: RewardModel,
    price: torch.Tensor | float = 0.0,
    max_budget: int | None = None,
) -> torch.Tensor:
    """``[E, B + 1]``: the relaxed robot's best ``R - price * W`` with ``b`` cloud queries, ``b = 0..B``.

    Solved exactly by backward induction over (budget left, robot cache, cloud cache, pending
    slot). The pending slot is nothing, a request in flight by its age (up to the longest time a
    request of the batch is in flight), a request pending to the episode's end, or a delivered
    answer held by its class: the robot takes (and pays for) an answer when it arrives and enters it
    then or at any later step before its next request, which is the relaxation's "enter late" with
    the same values (an answer taken and never entered is never better than one dropped).

    Args:
        episodes: the robot-episodes (traces and plans alone, :func:`robot_episodes`).
        num_classes: ``K``.
        reward: the reward model (zero-one loss).
        price: price per wire byte of an answer taken, a number or ``[E]``.
        max_budget: ``B`` (default ``T``).

    Raises:
        ValueError: for a loss other than zero-one.
    """
    return _relaxed(episodes, num_classes, reward, price, max_budget, record=False)[0]


def _replay(episodes: RobotEpisodes, lay: _Layout, decisions: _Decisions, index: torch.Tensor,
            budgets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """An optimal relaxed trajectory of robot-episode ``index[j]`` with budget ``budgets[j]``: its
    actions ``[J, T]`` and the wire bytes of the answers it takes ``[J]``."""
    act, send, arrive, enter = (list(reversed(x)) for x in (decisions.act, decisions.send, decisions.arrive,
                                                               decisions.enter))
    T = len(act)
    H = lay.held(0)
    robot_pred, cloud_pred = episodes.robot_pred[index], episodes.cloud_pred[index]
    wire = episodes.wire[index].to(torch.float64)
    lost, resolve, stuck, now = (x[index] for x in (episodes.lost, lay.resolve, lay.stuck, lay.now))
    J = index.shape[0]
    j = torch.arange(J)
    # The DP solved budgets up to the most sends possible; a larger budget plays as that one.
    b = budgets.to(torch.int64).clamp(max=act[0].shape[2] - 1)
    r, c, p, tau = (torch.zeros(J, dtype=torch.int64) for _ in range(4))
    taken = torch.zeros(J, dtype=torch.float64)
    actions = torch.zeros(J, T, dtype=torch.int64)
    for t in range(T):
        # The start of step t.
        in_flight = (p >= 2) & (p < H)
        resolved = in_flight & (resolve[j, tau] == t)
        arrived = resolved & ~lost[j, tau]
        choice = arrive[t][index, (p - 2).clamp(0, lay.D), b, r, c].long()
        take = arrived & (choice > 0)
        taken = taken + torch.where(take, wire[j, tau], 0.0)
        c = torch.where(arrived & (choice == 2), cloud_pred[j, tau] + 1, c)
        p = torch.where(resolved, torch.where(arrived & (choice == 1), H + cloud_pred[j, tau], _NONE), p)
        holding = p >= H
        k = (p - H).clamp(0, lay.K - 1)
        go = holding & enter[t][index, k, b, r, c]
        c = torch.where(go, k + 1, c)
        p = torch.where(go, _NONE, p)
        # The step's action.
        a = act[t][index, p, b, r, c].long()
        actions[:, t] = a
        r = torch.where(a == 2, robot_pred[:, t] + 1, r)
        sent = a == 3
        how = send[t][index, b, r, c].long()
        answered = sent & now[:, t]
        taken = taken + torch.where(answered & (how > 0), wire[:, t], 0.0)
        new_p = torch.where(stuck[:, t], _STUCK, lay.flight(t))
        new_p = torch.where(answered, torch.where(how == 1, H + cloud_pred[:, t], _NONE), new_p)
        c = torch.where(answered & (how == 2), cloud_pred[:, t] + 1, c)
        p = torch.where(sent, new_p, p)
        tau = torch.where(sent, t, tau)
        b = torch.where(sent, b - 1, b)
    return actions, taken


def relaxed_plans(
    episodes: RobotEpisodes,
    num_classes: int,
    reward: RewardModel,
    budgets: torch.Tensor,
    price: torch.Tensor | float = 0.0,
) -> torch.Tensor:
    """``[E, T]`` the actions of an optimal relaxed trajectory of each robot-episode with ``budgets`` ``[E]``.

    The arguments are those of :func:`relaxed_values`. Replayed through the real fleet
    (:class:`PlannedFleetPolicy`), the plans are a feasible fleet policy: a lower bound on the
    fleet's optimum.
    """
    budgets = torch.as_tensor(budgets, dtype=torch.int64)
    _, lay, decisions = _relaxed(episodes, num_classes, reward, price, int(budgets.max()), record=True)
    return _replay(episodes, lay, decisions, torch.arange(budgets.shape[0]), budgets)[0]


class PlannedFleetPolicy(torch.nn.Module):
    """Plays fixed per-robot plans ``[F, N, T]`` in a fleet env scheduled with those ``F`` episodes.

    The real uplink is slower than each robot's plan alone, so a planned action can be invalid when
    its turn comes (the link still busy, an answer not yet in the cache): it is then replaced by a
    robot query, which is always valid. The fleet's return under this policy is a lower bound on
    its hindsight optimum.
    """

    def __init__(self, plans: torch.Tensor) -> None:
        super().__init__()
        self.plans = plans

    def forward(self, tensordict):
        from offbench.envs.fleet.env import FLEET_GROUP

        episode = tensordict.get("episode").clamp(min=0)
        t = tensordict.get("t").clamp(max=self.plans.shape[-1] - 1)
        planned = self.plans[episode, :, t]  # [E, N]
        mask = tensordict.get((FLEET_GROUP, "action_mask"))
        valid = mask.gather(-1, planned.unsqueeze(-1)).squeeze(-1)
        tensordict.set((FLEET_GROUP, "action"), torch.where(valid, planned, 2))
        return tensordict


@dataclass(frozen=True)
class FleetBound:
    """The bound of each fleet episode (``[F]``), the price that gave it, and the price-0 bound.

    ``plans`` (``[F, N, T]``, when asked for) are the robots' optimal relaxed actions at price 0,
    the feasible plan; ``taken`` (``[F, N]``) the wire bytes of the answers those plans take.
    """

    bound: torch.Tensor
    price: torch.Tensor
    decoupled: torch.Tensor
    plans: torch.Tensor | None = None
    taken: torch.Tensor | None = None


def _fleet_episodes(rows, budgets, link_keys) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fleet episodes as int64 tensors: rows ``[F, N]``, budgets ``[F, N]`` (from ``[F]`` too), keys ``[F]``."""
    rows = torch.as_tensor(rows, dtype=torch.int64)
    budgets = torch.as_tensor(budgets, dtype=torch.int64)
    budgets = budgets[:, None].expand(rows.shape) if budgets.ndim == 1 else budgets
    return rows, budgets, torch.as_tensor(link_keys, dtype=torch.int64)


def _robot_subset(episodes: RobotEpisodes, index: torch.Tensor) -> RobotEpisodes:
    """The robot-episodes ``index`` of ``episodes``."""
    return RobotEpisodes(**{name: getattr(episodes, name)[index] for name in RobotEpisodes.__dataclass_fields__})


def fleet_bound(env: FleetEnv, rows: torch.Tensor, budgets: torch.Tensor, link_keys: torch.Tensor,
                prices: tuple[float, ...] = PRICE_GRID, plans: bool = False) -> FleetBound:
    """Upper bounds on the hindsight optimum of fleet episodes (the sum of the robots' returns).

    Args:
        env: the fleet env (its bank, link, reward and horizon).
        rows: ``[F, N]`` bank rows of each robot.
        budgets: ``[F, N]`` (or ``[F]``) cloud queries allowed.
        link_keys: ``[F]`` the fleets' link keys.
        prices: fractions of ``alpha * T / (smallest wire bytes)`` to try (0 included: the
            decoupled relaxation), in increasing order. With 0 among them, a fleet episode whose
            price-0 plans take at most ``C`` bytes in all has its exact minimum over every price
            at 0 (the bound's slope there is ``C`` minus those bytes, and it is convex), so no
            other price is solved for it; any other fleet's search stops at the first price that
            improves none of its episodes, which by convexity leaves the minimum over the grid
            unchanged.
        plans: also return the price-0 plans (the feasible plan) and the bytes they take.
    """
    rows, budgets, keys = _fleet_episodes(rows, budgets, link_keys)
    F, N = rows.shape
    T = env.horizon
    # Episodes that differ only in their budgets share one solve (the DP covers every budget).
    fleets, which = torch.unique(torch.cat([rows, keys[:, None]], dim=1), dim=0, return_inverse=True)
    if fleets.shape[0] > BOUND_CHUNK:
        # A few fleets at a time: each fleet's bound depends on its own inputs only, and the DP's
        # tensors of many fleets at once outgrow the caches (slower per fleet, not only bigger).
        parts = [torch.isin(which, torch.arange(i, min(i + BOUND_CHUNK, fleets.shape[0])))
                 for i in range(0, fleets.shape[0], BOUND_CHUNK)]
        out = [fleet_bound(env, rows[m], budgets[m], keys[m], prices, plans) for m in parts]
        bound, price, decoupled = (torch.empty(F, dtype=torch.float64) for _ in range(3))
        plan = torch.empty(F, N, T, dtype=torch.int64) if plans else None
        taken = torch.empty(F, N, dtype=torch.float64) if plans else None
        for m, part in zip(parts, out):
            bound[m], price[m], decoupled[m] = part.bound, part.price, part.decoupled
            if plans:
                plan[m], taken[m] = part.plans, part.taken
        return FleetBound(bound=bound, price=price, decoupled=decoupled, plans=plan, taken=taken)
    U = fleets.shape[0]
    u_rows, u_keys = fleets[:, :N], fleets[:, N]
    episodes = robot_episodes(env, u_rows, u_keys)
    capacity = env.link.bytes_per_step(u_keys, T).sum(1)  # [U]
    # Each fleet's price scale, from its own requests only: its bound never depends on the batch.
    top = float(env.reward_model.alpha) * T / episodes.wire.reshape(U, -1).min(1).values.clamp(min=1.0)  # [U]
    best = torch.full((F,), math.inf, dtype=torch.float64)
    best_price = torch.zeros(F, dtype=torch.float64)
    decoupled = None
    grid = sorted(float(p) for p in prices)
    active = torch.ones(U, dtype=torch.bool)
    plan = taken = None
    if grid and grid[0] == 0.0:
        grid = grid[1:]
        K = env.bank.num_classes
        values, lay, decisions = _relaxed(episodes, K, env.reward_model, 0.0, int(budgets.max()), record=True)
        robot = (which[:, None] * N + torch.arange(N)).reshape(-1)  # [F * N] robot-episodes of each episode
        actions, bytes_taken = _replay(episodes, lay, decisions, robot, budgets.reshape(-1))
        del decisions
        best = values[robot, budgets.reshape(-1)].reshape(F, N).sum(1)
        decoupled = best.clone()
        taken = bytes_taken.reshape(F, N)
        plan = actions.reshape(F, N, T) if plans else None
        # Exact at price 0 where the plans fit in the uplink's bytes: the bound's slope at 0 is
        # C minus the bytes an optimal price-0 plan takes, and the bound is convex in the price.
        settled = taken.sum(1) <= capacity[which]
        active = torch.zeros(U, dtype=torch.bool).index_fill_(0, which[~settled], True)
    # The bound as a function of the price is convex (a maximum of affine functions of the price,
    # plus price * C), so over increasing prices it decreases, then only increases: a fleet whose
    # episodes all failed to improve at one price has its minimum over the grid already.
    for fraction in grid:
        live = active.nonzero().squeeze(1)
        if live.numel() == 0:
            break
        position = torch.full((U,), -1, dtype=torch.int64)
        position[live] = torch.arange(live.numel())
        price = fraction * top[live]  # [L]
        robots = (live[:, None] * N + torch.arange(N)).reshape(-1)
        values = relaxed_values(
            _robot_subset(episodes, robots), env.bank.num_classes, env.reward_model, price.repeat_interleave(N),
            int(budgets.max()),
        ).reshape(live.numel(), N, -1)
        mine_f = active[which]  # [F]: the episodes of the fleets still searched
        at = position[which[mine_f]]
        mine = values[at].gather(2, budgets[mine_f].unsqueeze(-1)).squeeze(-1).sum(1) + (price * capacity[live])[at]
        if fraction == 0.0:
            decoupled = torch.full((F,), math.inf, dtype=torch.float64)
            decoupled[mine_f] = mine
        better = torch.zeros(F, dtype=torch.bool)
        better[mine_f] = mine < best[mine_f]
        best[better] = mine[better[mine_f]]
        best_price[better] = price[at][better[mine_f]]
        active = torch.zeros(U, dtype=torch.bool).index_fill_(0, which[better], True) & active
    return FleetBound(bound=best, price=best_price, decoupled=decoupled if decoupled is not None else best,
                      plans=plan, taken=taken if plans else None)


def feasible_fleet_returns(env: FleetEnv, rows: torch.Tensor, budgets: torch.Tensor, link_keys: torch.Tensor,
                           price: float = 0.0) -> torch.Tensor:
    """``[F]`` fleet returns of each robot's relaxed plan (at ``price``) replayed through the real fleet.

    A valid fleet policy, so each is at most the fleet's hindsight optimum.
    """
    rows, budgets, keys = _fleet_episodes(rows, budgets, link_keys)
    F, N = rows.shape
    T = env.horizon
    if price == 0.0:
        actions = fleet_bound(env, rows, budgets, keys, prices=(0.0,), plans=True).plans
    else:
        actions = relaxed_plans(
            robot_episodes(env, rows, keys), env.bank.num_classes, env.reward_model, budgets.reshape(-1), price,
        ).reshape(F, N, T)
    from offbench.baselines.fleet import fleet_returns

    return fleet_returns(env, PlannedFleetPolicy(actions), rows, budgets, keys).sum(1)
