"""Capacity processes: how many Mbit/s the uplink carries during each time step of an episode.

A capacity model turns episode keys into a ``[E, S]`` float64 tensor of rates (Mbit/s, 10**6
bits per second), constant within each step of ``step_seconds``. Draws are keyed
(:mod:`.keyed`): step ``s`` of episode ``e`` depends only on the key and ``s``, so a longer horizon
extends a shorter one and an episode's capacity does not depend on the rest of the batch.

* :class:`ConstantCapacity`: one level, always.
* :class:`MarkovCapacity`: Markov-modulated bandwidth with lognormal noise, the synthetic
  generator of adaptive-bitrate (ABR) work in the style of Pensieve (Mao, Netravali and Alizadeh,
  SIGCOMM 2017).
* :class:`TraceCapacity`: trace-driven from a Mahimahi-format file (:mod:`.mahimahi`), each
  episode starting at a keyed random offset in the looping trace.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from offbench.envs.links.keyed import keyed_normal, keyed_uniform, stream_id
from offbench.envs.links.mahimahi import MAHIMAHI_PACKET_BYTES, read_mahimahi

__all__ = ["CapacityModel", "ConstantCapacity", "MarkovCapacity", "TraceCapacity", "JUMPS", "MAX_MBPS", "MAX_SIGMA",
           "MAX_SCALE"]

#: How a Markov capacity leaves its level: to any other level, or to an adjacent one.
JUMPS = ("uniform", "neighbour")

# Limits of the capacity parameters (docs/network.md lists them with their reasons):
#: Largest capacity, Mbit/s (a constant ``mbps``, a Markov level, a shared ``demand_mbps``): a
#: Tbit/s, ten thousand times a fast radio uplink. The bytes per step and their sums over the
#: followed horizon stay finite (1e308 Mbit/s overflows them to inf, and inf - inf is NaN).
MAX_MBPS = 1e6
#: Largest Markov ``sigma``: beyond 10 almost every step carries nothing (the median step gets
#: exp(-sigma**2 / 2) = 2e-22 of its level); ``sigma**2`` itself overflows a float from 1.3e154.
MAX_SIGMA = 10.0
#: Largest trace ``scale``: a million times the recorded rates, which keeps them finite.
MAX_SCALE = 1e6

_STREAM_START = stream_id("capacity.markov.start")
_STREAM_STAY = stream_id("capacity.markov.stay")
_STREAM_JUMP = stream_id("capacity.markov.jump")
_STREAM_NOISE = stream_id("capacity.markov.noise")
_STREAM_OFFSET = stream_id("capacity.trace.offset")


class CapacityModel(ABC):
    """A capacity process over the time steps of an episode."""

    #: The name users select it by.
    name: str = "capacity"

    @abstractmethod
    def rates_mbps(self, keys: torch.Tensor, steps: int, step_seconds: float) -> torch.Tensor:
        """Capacity during each step.

        Args:
            keys: ``[E]`` int64 episode keys.
            steps: number of steps ``S`` to draw.
            step_seconds: duration of one step.

        Returns:
            ``[E, S]`` float64 Mbit/s, ``>= 0``; step ``s`` covers ``[s, s + 1) * step_seconds``.
        """

    @abstractmethod
    def mean_mbps(self) -> float:
        """The long-run mean capacity (Mbit/s)."""

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """Parameters, formulas and sources of the defaults (plain, JSON-serialisable)."""


class ConstantCapacity(CapacityModel):
    """The same capacity at every step (a Markov capacity with one level and no noise).

    Args:
        mbps: the capacity, Mbit/s (> 0).
    """

    name = "constant"

    def __init__(self, mbps: float) -> None:
        if not (math.isfinite(mbps) and 0 < mbps <= MAX_MBPS):
            raise ValueError(f"capacity mbps must be a number in (0, {MAX_MBPS:g}], got {mbps!r}")
        self.mbps = float(mbps)

    def rates_mbps(self, keys: torch.Tensor, steps: int, step_seconds: float) -> torch.Tensor:
        return torch.full((len(keys), steps), self.mbps, dtype=torch.float64)

    def mean_mbps(self) -> float:
        return self.mbps

    def describe(self) -> dict[str, Any]:
        return {
            "model": self.name,
            "params": {"mbps": self.mbps},
            "mean_mbps": self.mbps,
            "formulas": ["c_s = mbps for every step s (a Markov capacity with one level and sigma 0)"],
            "sources": [
                "default 20 Mbit/s: within the 5-100 Mbit/s WiFi often attains (Chinchali et al., RSS 2019, sec. II-C)"
            ],
        }


class MarkovCapacity(CapacityModel):
    """Markov-modulated bandwidth with mean-one lognormal noise.

    A hidden level ``L_s`` (one of ``levels``) stays with probability ``stay`` per step and
    otherwise jumps (``jump="uniform"``: to one of the other levels, uniformly; ``"neighbour"``:
    to an adjacent level, up or down with probability 1/2, always inward at the ends). The first
    level is drawn from the chain's stationary law (uniform for ``"uniform"``; for
    ``"neighbour"`` the two end levels have half the weight of the others), so the capacity
    process is stationary from step 0. The capacity is
    ``c_s = L_s * exp(sigma * z_s - sigma**2 / 2)`` with ``z_s`` standard normal, independent per
    step, so the noise keeps the mean: ``E[c_s | L_s] = L_s``.

    Args:
        levels: bandwidth levels, Mbit/s (each > 0).
        stay: probability of keeping the level for one more step, in [0, 1].
        sigma: lognormal noise (standard deviation of ``log c``), ``>= 0``.
        jump: ``"uniform"`` or ``"neighbour"``.
    """

    name = "markov"

    def __init__(
        self,
        levels: Sequence[float] = (2.0, 5.0, 10.0, 20.0, 40.0),
        stay: float = 0.95,
        sigma: float = 0.15,
        jump: str = "uniform",
    ) -> None:
        levels = tuple(float(v) for v in levels)
        if not levels or not all(math.isfinite(v) and 0 < v <= MAX_MBPS for v in levels):
            raise ValueError(f"markov levels must be numbers in (0, {MAX_MBPS:g}], got {levels!r}")
        if not 0.0 <= stay <= 1.0:
            raise ValueError(f"markov stay must lie in [0, 1], got {stay!r}")
        if not (math.isfinite(sigma) and 0 <= sigma <= MAX_SIGMA):
            raise ValueError(f"markov sigma must be a number in [0, {MAX_SIGMA:g}], got {sigma!r}")
        if jump not in JUMPS:
            raise ValueError(f"markov jump must be one of {', '.join(JUMPS)}, got {jump!r}")
        self.levels = levels
        self.stay = float(stay)
        self.sigma = float(sigma)
        self.jump = jump

    def level_indices(self, keys: torch.Tensor, steps: int) -> torch.Tensor:
        """The hidden level of each step.

        Returns:
            ``[E, S]`` int64 indices into ``levels``.
        """
        n = len(self.levels)
        index = torch.arange(steps, dtype=torch.int64)
        cdf = torch.cumsum(torch.tensor(self.stationary_law(), dtype=torch.float64), 0)
        start_u = keyed_uniform(keys, _STREAM_START, torch.zeros((), dtype=torch.int64))
        state = torch.searchsorted(cdf, start_u, right=True).clamp_(max=n - 1)
        if n == 1 or steps == 0:
            return state[:, None].expand(len(keys), steps).clone()
        moves = keyed_uniform(keys, _STREAM_STAY, index) >= self.stay
        moves[:, 0] = False  # step 0 holds the starting level
        jump_u = keyed_uniform(keys, _STREAM_JUMP, index)
        if self.jump == "uniform":
            # Moving by 1..n-1 places modulo n reaches each other level with probability 1/(n-1),
            # and the moves add up, so the whole path is one cumulative sum.
            shift = 1 + torch.floor(jump_u * (n - 1)).to(torch.int64).clamp_(max=n - 2)
            total = torch.cumsum(torch.where(moves, shift, 0), dim=1)
            return (state[:, None] + total) % n
        out = torch.empty(len(keys), steps, dtype=torch.int64)
        out[:, 0] = state
        up = jump_u < 0.5
        for s in range(1, steps):
            step = torch.where(up[:, s], 1, -1)
            step = torch.where(state == 0, 1, torch.where(state == n - 1, -1, step))
            state = torch.where(moves[:, s], state + step, state)
            out[:, s] = state
        return out

    def rates_mbps(self, keys: torch.Tensor, steps: int, step_seconds: float) -> torch.Tensor:
        levels = torch.tensor(self.levels, dtype=torch.float64)
        rates = levels[self.level_indices(keys, steps)]
        if self.sigma > 0:
            z = keyed_normal(keys, _STREAM_NOISE, torch.arange(steps, dtype=torch.int64))
            rates = rates * torch.exp(self.sigma * z - 0.5 * self.sigma**2)
        return rates

    def stationary_law(self) -> list[float]:
        """The long-run share of steps spent in each level.

        The uniform jump is symmetric, so every level gets 1/n. The neighbour jump is a reflecting
        walk: detailed balance gives the end levels half the weight of the inner ones.
        """
        n = len(self.levels)
        if self.jump == "uniform" or n <= 2:
            return [1.0 / n] * n
        weights = [0.5] + [1.0] * (n - 2) + [0.5]
        return [w / (n - 1) for w in weights]

    def mean_mbps(self) -> float:
        return sum(w * v for w, v in zip(self.stationary_law(), self.levels))

    def describe(self) -> dict[str, Any]:
        return {
            "model": self.name,
            "params": {"levels": list(self.levels), "stay": self.stay, "sigma": self.sigma, "jump": self.jump},
            "mean_mbps": self.mean_mbps(),
            "stationary_law": self.stationary_law(),
            "mean_dwell_steps": math.inf if self.stay == 1.0 else 1.0 / (1.0 - self.stay),
            "formulas": [
                "P(L_{s+1} = L_s) = stay; otherwise a jump "
                "(uniform: to any other level; neighbour: to an adjacent one)",
                "c_s = L_s * exp(sigma * z_s - sigma^2 / 2), z_s ~ N(0, 1) iid, so E[c_s | L_s] = L_s",
                "mean dwell in a level = 1 / (1 - stay) steps",
            ],
            "sources": [
                "Markov-modulated bandwidth with per-state noise: the synthetic trace generator of "
                "Pensieve-style ABR work (Mao, Netravali, Alizadeh, SIGCOMM 2017)",
                "robot uplink defaults (levels 2-40 Mbit/s, stay 0.95 per 100 ms, sigma 0.15): typical "
                "WiFi (5-100 Mbit/s) and cellular (1-10 Mbit/s) uplinks, Chinchali et al., RSS 2019, sec. II-C",
            ],
        }


class TraceCapacity(CapacityModel):
    """Capacity replayed from a Mahimahi trace (one line per 1,500-byte delivery opportunity).

    The trace loops with the period of its last timestamp (as Mahimahi replays it). Each episode
    starts at a keyed random offset, a whole millisecond in ``[0, period)``; the capacity of a
    step is the opportunities that fall in it times 1,500 bytes, spread evenly over the step.

    Args:
        path: the trace file.
        scale: multiplies every rate (to replay a trace at a different speed), > 0.
    """

    name = "trace"

    def __init__(self, path: str | Path, scale: float = 1.0) -> None:
        if not (math.isfinite(scale) and 0 < scale <= MAX_SCALE):
            raise ValueError(f"trace scale must be a number in (0, {MAX_SCALE:g}], got {scale!r}")
        self.path = Path(path)
        self.scale = float(scale)
        timestamps = read_mahimahi(self.path)
        self.period_ms = int(timestamps[-1])
        # The opportunities' phases in the period, sorted: an opportunity at the period itself is
        # the first of the next loop (phase 0), as in Mahimahi. Counting by search keeps memory to
        # the trace's lines, whatever its period.
        self._phases = torch.sort(timestamps % self.period_ms).values
        self.opportunities = int(timestamps.numel())

    def _count_before(self, ms: torch.Tensor) -> torch.Tensor:
        """Opportunities at whole milliseconds ``< ms`` of the looped trace (``ms`` int64 >= 0)."""
        loops, phase = torch.div(ms, self.period_ms, rounding_mode="floor"), ms % self.period_ms
        return loops * self.opportunities + torch.searchsorted(self._phases, phase.contiguous(), right=False)

    def offsets_ms(self, keys: torch.Tensor) -> torch.Tensor:
        """Where each episode starts in the looped trace.

        Returns:
            ``[E]`` int64 whole milliseconds in ``[0, period)``.
        """
        u = keyed_uniform(keys, _STREAM_OFFSET, torch.zeros((), dtype=torch.int64))
        return torch.floor(u * self.period_ms).to(torch.int64).clamp_(max=self.period_ms - 1)

    def rates_mbps(self, keys: torch.Tensor, steps: int, step_seconds: float) -> torch.Tensor:
        offset = self.offsets_ms(keys)
        edges_ms = torch.arange(steps + 1, dtype=torch.float64) * (step_seconds * 1000.0)
        # Step boundaries fall on whole milliseconds when step_seconds is a multiple of 1 ms; the
        # small tolerance keeps 0.1 * 3 * 1000 = 300.00000000000006 at 300.
        edges = torch.ceil(edges_ms - 1e-6).to(torch.int64)
        counts = self._count_before(offset[:, None] + edges[None, :])
        packets = (counts[:, 1:] - counts[:, :-1]).to(torch.float64)
        return packets * (MAHIMAHI_PACKET_BYTES * 8 / 1e6 / step_seconds) * self.scale

    def mean_mbps(self) -> float:
        return self.opportunities * MAHIMAHI_PACKET_BYTES * 8 / 1e6 / (self.period_ms / 1000.0) * self.scale

    def describe(self) -> dict[str, Any]:
        return {
            "model": self.name,
            "params": {"path": str(self.path), "scale": self.scale},
            "period_ms": self.period_ms,
            "opportunities": self.opportunities,
            "mean_mbps": self.mean_mbps(),
            "formulas": [
                "c_s = 1500 B * 8 * #(opportunities in step s) / step_seconds * scale",
                "the trace loops every last-timestamp ms; an episode starts at a keyed offset in [0, period)",
            ],
            "sources": [
                "Mahimahi trace format (Netravali et al., USENIX ATC 2015): one line per 1,500-byte "
                "delivery opportunity, the time in ms; no real traces ship with offbench",
            ],
        }
