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


def relaxed_values(
    episodes: RobotEpisodes,
    num_classes: int,
    reward: RewardModel,
    price: torch.Tensor | float = 0.0,
    max_budget: int | None = None,
    decisions: list | None = None,
) -> torch.Tensor:
    """``[E, B + 1]``: the relaxed robot's best ``R - price * W`` with ``b`` cloud queries, ``b = 0..B``.

    Args:
        episodes: the robot-episodes (traces and plans alone, :func:`robot_episodes`).
        num_classes: ``K``.
        reward: the reward model (zero-one loss).
        price: price per wire byte of an answer entered, a number or ``[E]``.
        max_budget: ``B`` (default ``T``).
        decisions: a list to append each step's optimal choices to (last step first), for
            :func:`relaxed_plans`: ``act`` (the action), ``now`` (a cloud query's answer, ready at
            once, enters now) and ``enter`` (an arrived answer enters at the step's start).

    Raises:
        ValueError: for a loss other than zero-one.
    """
    if reward.loss != "zero-one":
        raise ValueError(f"the fleet bound supports the zero-one loss only, not {reward.loss!r}")
    label, robot_pred, cloud_pred = episodes.label, episodes.robot_pred, episodes.cloud_pred
    arrival, free_at, lost, wire = episodes.arrival, episodes.free_at, episodes.lost, episodes.wire
    E, T = label.shape
    B = T if max_budget is None else int(max_budget)
    K1 = num_classes + 1
    P = T + 1  # pending: 0 none, 1 + tau a request sent at step tau
    alpha = float(reward.alpha)
    pen = [float(x) for x in reward.action_penalty()]
    price = torch.as_tensor(price, dtype=torch.float64).expand(E).clone()
    neg = -math.inf
    values = torch.arange(K1)  # cache value v: 0 empty, 1 + k class k
    # loss[e, v, t] of outputting cache value v at step t (an empty cache is wrong).
    loss = ((values[None, :, None] - 1) != label[:, None, :]).to(torch.float64)
    r_now = robot_pred + 1
    c_now = cloud_pred + 1
    charge = price[:, None] * wire.to(torch.float64)  # [E, T]
    V = torch.zeros(E, B + 1, K1, K1, P, dtype=torch.float64)
    taus = torch.arange(T)
    b_ok = (torch.arange(B + 1) >= 1).view(1, B + 1, 1, 1, 1)
    r_ok = (values >= 1).view(1, 1, K1, 1, 1)
    c_ok = (values >= 1).view(1, 1, 1, K1, 1)
    rows = torch.arange(E)
    for t in range(T - 1, -1, -1):
        Vn = V
        lt = loss[:, :, t]  # [E, K1]
        a0 = torch.where(r_ok, -alpha * lt.view(E, 1, K1, 1, 1) - pen[0] + Vn, neg)
        a1 = torch.where(c_ok, -alpha * lt.view(E, 1, 1, K1, 1) - pen[1] + Vn, neg)
        r_idx = r_now[:, t].view(E, 1, 1, 1, 1).expand(E, B + 1, 1, K1, P)
        a2 = -alpha * lt[rows, r_now[:, t]].view(E, 1, 1, 1, 1) - pen[2] + Vn.gather(2, r_idx)
        # a3: a new request; whatever was pending is replaced. Values for budget b use Vn at b - 1.
        shifted = torch.cat([torch.full_like(Vn[:, :1], neg), Vn[:, :-1]], dim=1)  # [E, B+1, K1, K1, P]
        keep = -alpha * lt.view(E, 1, 1, K1) - pen[3] + shifted[..., 1 + t]  # [E, B+1, K1, K1]
        now = (~lost[:, t]) & (arrival[:, t] == t)
        c_new = c_now[:, t]
        enter = (-alpha * lt[rows, c_new] - pen[3] - charge[:, t]).view(E, 1, 1) + shifted[rows, :, :, c_new, 0]
        best3 = torch.where(now.view(E, 1, 1, 1), torch.maximum(keep, enter.unsqueeze(-1)), keep)
        # The link takes a request with nothing pending, or once the pending one's link is free.
        sent = taus < t
        free_p = torch.cat([torch.ones(E, 1, dtype=torch.bool), sent & (t >= free_at)], dim=1)  # [E, P]
        a3 = torch.where(b_ok & free_p.view(E, 1, 1, 1, P), best3.unsqueeze(-1), neg)
        W = torch.maximum(torch.maximum(a0, a1), torch.maximum(a2, a3))
        if decisions is not None:
            act = torch.stack(torch.broadcast_tensors(a0, a1, a2, a3), dim=-1).argmax(-1).to(torch.int8)
            enter_now = now.view(E, 1, 1, 1) & (enter.unsqueeze(-1) > keep)
        # Entry, at the start of step t: a delivered answer that has arrived may enter (or wait).
        arrived = sent & ~lost & (arrival <= t)  # [E, T]
        c_idx = c_now.view(E, 1, 1, 1, T).expand(E, B + 1, K1, 1, T)
        entered = W[..., :1].expand(E, B + 1, K1, K1, T).gather(3, c_idx)
        entered = entered.expand(E, B + 1, K1, K1, T) - charge.view(E, 1, 1, 1, T)
        pending = W[..., 1:]
        if decisions is not None:
            decisions.append({"act": act, "now": enter_now, "enter": arrived.view(E, 1, 1, 1, T) & (entered > pending)})
        pending = torch.where(arrived.view(E, 1, 1, 1, T), torch.maximum(pending, entered), pending)
        # A lost request stops being pending once its link is free again.
        timed_out = sent & lost & (t >= free_at)
        pending = torch.where(timed_out.view(E, 1, 1, 1, T), W[..., :1], pending)
        V = torch.cat([W[..., :1], pending], dim=-1)
    return V[:, :, 0, 0, 0]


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
    decisions: list = []
    budgets = torch.as_tensor(budgets, dtype=torch.int64)
    relaxed_values(episodes, num_classes, reward, price, int(budgets.max()), decisions=decisions)
    decisions.reverse()
    E, T = episodes.label.shape
    robot_pred, cloud_pred, free_at, lost = episodes.robot_pred, episodes.cloud_pred, episodes.free_at, episodes.lost
    e = torch.arange(E)
    b, r, c, p = budgets.clone(), torch.zeros(E, dtype=torch.int64), torch.zeros(E, dtype=torch.int64), torch.zeros(E, dtype=torch.int64)
    actions = torch.zeros(E, T, dtype=torch.int64)
    for t, step in enumerate(decisions):
        tau = (p - 1).clamp(min=0)
        pending = p > 0
        enter = pending & step["enter"][e, b, r, c, tau]
        c = torch.where(enter, cloud_pred[e, tau] + 1, c)
        p = torch.where(enter, 0, p)
        p = torch.where(pending & lost[e, tau] & (t >= free_at[e, tau]), 0, p)
        a = step["act"][e, b, r, c, p].long()
        now = step["now"][e, b, r, c]
        actions[:, t] = a
        r = torch.where(a == 2, robot_pred[:, t] + 1, r)
        c = torch.where((a == 3) & now, cloud_pred[:, t] + 1, c)
        p = torch.where(a == 3, torch.where(now, 0, 1 + t), p)
        b = torch.where(a == 3, b - 1, b)
    return actions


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
    """The bound of each fleet episode (``[F]``), the price that gave it, and the price-0 bound."""

    bound: torch.Tensor
    price: torch.Tensor
    decoupled: torch.Tensor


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
                prices: tuple[float, ...] = PRICE_GRID) -> FleetBound:
    """Upper bounds on the hindsight optimum of fleet episodes (the sum of the robots' returns).

    Args:
        env: the fleet env (its bank, link, reward and horizon).
        rows: ``[F, N]`` bank rows of each robot.
        budgets: ``[F, N]`` (or ``[F]``) cloud queries allowed.
        link_keys: ``[F]`` the fleets' link keys.
        prices: fractions of ``alpha * T / (smallest wire bytes)`` to try (0 included: the
            decoupled relaxation), in increasing order; a fleet's search stops at the first price
            that improves none of its episodes, which by convexity leaves the minimum over the
            grid unchanged.
    """
    rows, budgets, keys = _fleet_episodes(rows, budgets, link_keys)
    F, N = rows.shape
    # Episodes that differ only in their budgets share one solve (the DP covers every budget).
    fleets, which = torch.unique(torch.cat([rows, keys[:, None]], dim=1), dim=0, return_inverse=True)
    if fleets.shape[0] > BOUND_CHUNK:
        # A few fleets at a time: each fleet's bound depends on its own inputs only, and the DP's
        # tensors of many fleets at once outgrow the caches (slower per fleet, not only bigger).
        parts = [torch.isin(which, torch.arange(i, min(i + BOUND_CHUNK, fleets.shape[0])))
                 for i in range(0, fleets.shape[0], BOUND_CHUNK)]
        out = [fleet_bound(env, rows[m], budgets[m], keys[m], prices) for m in parts]
        bound, price, decoupled = (torch.empty(F, dtype=torch.float64) for _ in range(3))
        for m, part in zip(parts, out):
            bound[m], price[m], decoupled[m] = part.bound, part.price, part.decoupled
        return FleetBound(bound=bound, price=price, decoupled=decoupled)
    T = env.horizon
    U = fleets.shape[0]
    u_rows, u_keys = fleets[:, :N], fleets[:, N]
    episodes = robot_episodes(env, u_rows, u_keys)
    capacity = env.link.bytes_per_step(u_keys, T).sum(1)  # [U]
    # Each fleet's price scale, from its own requests only: its bound never depends on the batch.
    top = float(env.reward_model.alpha) * T / episodes.wire.reshape(U, -1).min(1).values.clamp(min=1.0)  # [U]
    best = torch.full((F,), math.inf, dtype=torch.float64)
    best_price = torch.zeros(F, dtype=torch.float64)
    decoupled = None
    # The bound as a function of the price is convex (a maximum of affine functions of the price,
    # plus price * C), so over increasing prices it decreases, then only increases: a fleet whose
    # episodes all failed to improve at one price has its minimum over the grid already.
    active = torch.ones(U, dtype=torch.bool)
    for fraction in sorted(float(p) for p in prices):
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
    return FleetBound(bound=best, price=best_price, decoupled=decoupled if decoupled is not None else best)


def feasible_fleet_returns(env: FleetEnv, rows: torch.Tensor, budgets: torch.Tensor, link_keys: torch.Tensor,
                           price: float = 0.0) -> torch.Tensor:
    """``[F]`` fleet returns of each robot's relaxed plan (at ``price``) replayed through the real fleet.

    A valid fleet policy, so each is at most the fleet's hindsight optimum.
    """
    rows, budgets, keys = _fleet_episodes(rows, budgets, link_keys)
    F, N = rows.shape
    T = env.horizon
    actions = relaxed_plans(
        robot_episodes(env, rows, keys), env.bank.num_classes, env.reward_model, budgets.reshape(-1), price,
    ).reshape(F, N, T)
    from offbench.baselines.fleet import fleet_returns

    return fleet_returns(env, PlannedFleetPolicy(actions), rows, budgets, keys).sum(1)
