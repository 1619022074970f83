"""Sharing one uplink among N robots: max-min fair shares against exogenous cross-traffic.

The robot of the episode shares the uplink with ``N - 1`` other robots. Their traffic is
exogenous: each is an on/off source (a two-state Markov chain per step, active a share ``active``
of the time, in spells of ``burst_steps`` steps on average) that, while active, demands
``demand_mbps`` (or everything it can get). It does not react to the robot's actions, so every
episode stays a single-agent MDP with an exact hindsight oracle; a multi-agent version, where the
robots' policies compete, is a different benchmark.

While the robot uploads it is greedy, and the uplink is split max-min fairly: the fair level
``s`` solves ``sum_i min(d_i, s) = C`` over all flows (the robot's demand is infinite), each flow
gets ``min(d_i, s)``, and so the robot gets ``s``. With equal greedy demands that is ``C / n``
for ``n`` active flows.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from offbench.envs.links.chains import two_state_chain
from offbench.envs.links.keyed import keyed_uniform, stream_id

__all__ = ["max_min_level", "max_min_shares", "CrossTraffic", "MAX_ROBOTS", "MAX_BURST_STEPS"]

#: Most robots on a shared uplink. The cross-traffic draws one number per other robot, step and
#: episode: planning a 1,200-episode evaluation of 80 steps on the cellular preset takes 0.6 GB
#: and 5 s more at 32 robots than at 4, 2.2 GB and 16 s at 64 (a million robots exhausts memory).
MAX_ROBOTS = 32
#: Longest mean active spell of another robot, steps (a billion: "always on" is ``active = 1``).
MAX_BURST_STEPS = 1e9

_STREAM_START = stream_id("sharing.on-off.start")
_STREAM_STEP = stream_id("sharing.on-off.step")


def max_min_level(capacity: torch.Tensor, demands: torch.Tensor) -> torch.Tensor:
    """The max-min fair level ``s`` with ``sum_i min(d_i, s) = C`` (water-filling).

    Args:
        capacity: ``[...]`` capacities ``C >= 0``.
        demands: ``[..., N]`` demands ``d_i >= 0`` (``inf`` = greedy).

    Returns:
        ``[...]`` float64 levels; ``inf`` where the demands sum to less than the capacity (every
        flow gets its whole demand and capacity is left over).
    """
    capacity = torch.as_tensor(capacity, dtype=torch.float64)
    d, _ = torch.sort(torch.as_tensor(demands, dtype=torch.float64), dim=-1)
    n = d.shape[-1]
    # If the k smallest demands are satisfied, the other n - k flows split what is left evenly;
    # the level is the first such split that does not exceed the next demand.
    # Sum of the smaller demands before each one (exclusive, so an infinite demand does not turn
    # its own entry into inf - inf).
    before = torch.cat([torch.zeros_like(d[..., :1]), torch.cumsum(d[..., :-1], dim=-1)], dim=-1)
    left = torch.arange(n, 0, -1, dtype=torch.float64)
    candidate = (capacity[..., None] - before) / left
    fits = candidate <= d  # an infinite demand always fits, so the first fit comes before any nan
    first = torch.argmax(fits.to(torch.int8), dim=-1, keepdim=True)
    level = torch.gather(candidate, -1, first).squeeze(-1)
    return torch.where(fits.any(dim=-1), level, math.inf)


def max_min_shares(capacity: torch.Tensor, demands: torch.Tensor) -> torch.Tensor:
    """Each flow's max-min fair share ``min(d_i, s)``.

    Args:
        capacity: ``[...]`` capacities.
        demands: ``[..., N]`` demands (``inf`` = greedy).

    Returns:
        ``[..., N]`` float64 shares; they sum to ``min(C, sum_i d_i)``.
    """
    level = max_min_level(capacity, demands)
    return torch.minimum(torch.as_tensor(demands, dtype=torch.float64), level[..., None])


class CrossTraffic:
    """The other robots on the uplink: ``robots - 1`` independent on/off sources.

    Each source is active with stationary probability ``active``; an active spell lasts
    ``burst_steps`` steps on average, so per step ``P(on -> off) = 1 / burst_steps`` and
    ``P(off -> on) = active / ((1 - active) * burst_steps)`` (which must not exceed 1:
    ``burst_steps >= active / (1 - active)``); ``active = 1`` is always on, ``0`` never.
    Sources start from the stationary law.
    ``burst_steps = 1 / (1 - active)`` makes the steps independent (each source streams with
    probability ``active`` at every step).

    Args:
        robots: robots on the uplink, the episode's included (``>= 1``).
        active: stationary share of steps a source is active, in [0, 1].
        burst_steps: mean length of an active spell in steps, ``>= 1``.
        demand_mbps: what an active source asks for, Mbit/s; None = greedy (all it can get).
    """

    def __init__(
        self,
        robots: int = 4,
        active: float = 0.5,
        burst_steps: float = 10.0,
        demand_mbps: float | None = None,
    ) -> None:
        if int(robots) != robots or not 1 <= robots <= MAX_ROBOTS:
            raise ValueError(f"shared robots must be an integer in [1, {MAX_ROBOTS}], got {robots!r}")
        if not (math.isfinite(active) and 0.0 <= active <= 1.0):
            raise ValueError(f"shared active must lie in [0, 1], got {active!r}")
        if not (math.isfinite(burst_steps) and 1.0 <= burst_steps <= MAX_BURST_STEPS):
            raise ValueError(f"shared burst_steps must be a number in [1, {MAX_BURST_STEPS:g}], got {burst_steps!r}")
        if active < 1.0 and active / (1.0 - active) > burst_steps * (1 + 1e-12):
            raise ValueError(
                f"shared burst_steps {burst_steps:g} is too short for active {active:g}: an idle source would "
                f"have to wake with probability > 1 (need burst_steps >= active / (1 - active) = "
                f"{active / (1.0 - active):g})"
            )
        if demand_mbps is not None and not (demand_mbps > 0 and not math.isnan(demand_mbps)):
            raise ValueError(f"shared demand_mbps must be a number > 0, got {demand_mbps!r}")
        self.robots = int(robots)
        self.active = float(active)
        self.burst_steps = float(burst_steps)
        self.demand_mbps = None if demand_mbps is None else float(demand_mbps)
        # active = 1 means always streaming: the spell never ends, whatever burst_steps says.
        self.p_off = 0.0 if self.active >= 1.0 else 1.0 / self.burst_steps
        self.p_on = 1.0 if self.active >= 1.0 else min(1.0, self.active / ((1.0 - self.active) * self.burst_steps))

    def active_sources(self, keys: torch.Tensor, steps: int) -> torch.Tensor:
        """Which other robots are active at each step.

        Returns:
            ``[E, S, robots - 1]`` bool.
        """
        others = self.robots - 1
        # Source i's uniform at step s is number s * others + i of the stream: independent of the
        # horizon, so a longer episode extends a shorter one.
        index = torch.arange(steps, dtype=torch.int64)[None, :] * others + torch.arange(others, dtype=torch.int64)[:, None]
        u = keyed_uniform(keys, _STREAM_STEP, index)  # [E, others, S]
        if steps == 0 or others == 0:
            return torch.zeros(len(keys), steps, others, dtype=torch.bool)
        start = keyed_uniform(keys, _STREAM_START, torch.arange(others, dtype=torch.int64)) < self.active
        return two_state_chain(start, u, self.p_on, self.p_off).transpose(1, 2)

    def robot_rates(self, keys: torch.Tensor, uplink_mbps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The episode robot's max-min share of the uplink at each step while it uploads.

        Args:
            keys: ``[E]`` episode keys.
            uplink_mbps: ``[E, S]`` capacity of the whole uplink.

        Returns:
            ``(share_mbps, active_others)``: ``[E, S]`` float64 and ``[E, S]`` int64.
        """
        on = self.active_sources(keys, uplink_mbps.shape[1])
        active_others = on.sum(dim=-1)
        if self.demand_mbps is None:
            # Equal greedy demands: the closed form of the water-filling.
            return uplink_mbps / (1 + active_others).to(torch.float64), active_others
        demand = torch.where(on, self.demand_mbps, 0.0).to(torch.float64)
        demands = torch.cat([demand, torch.full(demand.shape[:-1] + (1,), math.inf, dtype=torch.float64)], dim=-1)
        return max_min_level(uplink_mbps, demands), active_others

    def mean_share_greedy(self, capacity_mbps: float) -> float:
        """Long-run mean of the robot's share of a constant capacity with greedy sources.

        ``E[C / (1 + K)]`` with ``K ~ Binomial(robots - 1, active)`` active other robots.
        """
        others = self.robots - 1
        return sum(
            math.comb(others, k) * self.active**k * (1 - self.active) ** (others - k) * capacity_mbps / (1 + k)
            for k in range(others + 1)
        )

    def describe(self) -> dict[str, Any]:
        """Parameters, formulas and sources."""
        return {
            "model": "shared",
            "params": {
                "robots": self.robots,
                "active": self.active,
                "burst_steps": self.burst_steps,
                "demand_mbps": self.demand_mbps,
            },
            "p_on": self.p_on,
            "p_off": self.p_off,
            "formulas": [
                "robots - 1 exogenous on/off sources: P(on -> off) = 1 / burst_steps, "
                "P(off -> on) = active / ((1 - active) burst_steps), stationary P(on) = active",
                "max-min fair level s solves sum_i min(d_i, s) = C; the uploading robot (greedy) gets s",
                "equal greedy demands: s = C / (1 + K), K active other robots ~ Binomial(robots - 1, active)",
            ],
            "sources": [
                "max-min fairness (Bertsekas and Gallager, Data Networks, ch. 6, flow control)",
                "other robots as exogenous cross-traffic keep the episode a single-agent MDP with an exact oracle",
            ],
        }
