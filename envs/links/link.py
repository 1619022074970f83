"""A congested uplink: capacity process, optional loss overlay and sharing, turned into a plan.

How continuous time maps to steps: the decision of step ``t`` happens at time ``t * step_seconds``.
A request sent at step ``t`` puts ``overhead * payload`` bytes on the wire from that time on. The
capacity available to the robot (its max-min share when the uplink is shared) is constant within
each step; the upload ends at the first time ``u`` at which that capacity, integrated from the send
time, covers the wire bytes. The answer is ready at ``u + compute_seconds + downlink_seconds`` and
is in the cloud cache from the first decision step at or after that time:
``arrival = ceil(ready / step_seconds)``.

A delivered request frees the link when its answer arrives (``free_at = max(arrival, t + 1)``:
one request in flight). A lost one never arrives; the robot learns nothing until it times out,
``timeout_steps`` after the send, and not before its upload has left the robot:
``free_at = max(t + timeout_steps, ceil(u / step_seconds), t + 1)``.

Every arrival is the real step, also after the episode: capacity is drawn for ``2 T`` steps and,
for the episodes with an upload still unfinished, for four times as many until it finishes (draws
are keyed, so a longer horizon extends a shorter one). Only an upload unfinished after
:data:`MAX_HORIZON_FACTOR` ``* T`` steps is reported at that step (for the episode, it never
arrives).
"""

from __future__ import annotations

import math
from typing import Any

import torch

from offbench.envs.links.capacity import CapacityModel
from offbench.envs.links.interface import LOST, Link, LinkPlan
from offbench.envs.links.loss import GilbertElliott
from offbench.envs.links.sharing import CrossTraffic

__all__ = [
    "CongestedLink",
    "ARRIVAL_TOLERANCE",
    "MAX_HORIZON_FACTOR",
    "MAX_LATENCY_SECONDS",
    "MAX_OVERHEAD",
    "MAX_TIMEOUT_STEPS",
]

#: Slack (in steps) when rounding a ready time up to a decision step, so that float error in
#: ``0.1 * 3`` does not push an answer that is ready exactly at a decision to the next one.
ARRIVAL_TOLERANCE = 1e-9

#: Uploads are followed for at most this many times the episode's horizon.
MAX_HORIZON_FACTOR = 512

# Limits of the request parameters. Each keeps a derived quantity representable, and each is far
# beyond any sensible value (docs/network.md lists them with their reasons):
#: Largest ``compute_seconds`` and ``downlink_seconds``: an hour, longer than any episode. Their
#: sum in steps, ``(compute + downlink) / step_seconds``, stays below 2**53 at any step of a
#: microsecond or more, so the arrival step is an exact float64 and int64 (a latency of 1e300 s
#: would overflow the int64 conversion and make every answer arrive at once).
MAX_LATENCY_SECONDS = 3600.0
#: Largest ``timeout_steps``: a million steps, longer than any episode (a lost request then holds
#: the link to its end); ``t + timeout_steps`` stays far from int64's end (2**63 - 1 would wrap
#: around to a negative step, and the link would be free after one step).
MAX_TIMEOUT_STEPS = 1_000_000
#: Largest ``overhead`` (wire bytes per payload byte): a thousand, beyond any protocol's headers.
MAX_OVERHEAD = 1000.0


class CongestedLink(Link):
    """An uplink with a capacity process, an optional loss overlay and optional cross-traffic.

    Args:
        capacity: the capacity of the (whole) uplink.
        loss: the loss overlay, or None (no losses).
        sharing: the other robots on the uplink, or None (the robot has it to itself).
        overhead: wire bytes per payload byte (protocol headers, serialisation), ``>= 1``.
        compute_seconds: the cloud model's fixed compute time.
        downlink_seconds: latency of the answer on its way back.
        timeout_steps: steps after the send at which a lost request frees the link, ``>= 1``.
        step_seconds: seconds per time step.
        name: the name users selected it by.
        spec: the normalised spec it was built from (for :meth:`describe`).
    """

    def __init__(
        self,
        capacity: CapacityModel,
        *,
        loss: GilbertElliott | None = None,
        sharing: CrossTraffic | None = None,
        overhead: float = 1.23,
        compute_seconds: float = 0.02,
        downlink_seconds: float = 0.01,
        timeout_steps: int = 3,
        step_seconds: float = 0.1,
        name: str | None = None,
        spec: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(step_seconds)
        if not (math.isfinite(self.step_seconds) and self.step_seconds > 0):
            raise ValueError(f"step_seconds must be a finite number > 0, got {step_seconds!r}")
        if not (math.isfinite(overhead) and 1.0 <= overhead <= MAX_OVERHEAD):
            raise ValueError(f"overhead must be a number in [1, {MAX_OVERHEAD:g}], got {overhead!r}")
        for label, value in (("compute_seconds", compute_seconds), ("downlink_seconds", downlink_seconds)):
            if not (math.isfinite(value) and 0 <= value <= MAX_LATENCY_SECONDS):
                raise ValueError(f"{label} must be a number in [0, {MAX_LATENCY_SECONDS:g}], got {value!r}")
        if int(timeout_steps) != timeout_steps or not 1 <= timeout_steps <= MAX_TIMEOUT_STEPS:
            raise ValueError(f"timeout_steps must be an integer in [1, {MAX_TIMEOUT_STEPS}], got {timeout_steps!r}")
        self.capacity = capacity
        self.loss = loss
        self.sharing = sharing
        self.overhead = float(overhead)
        self.compute_seconds = float(compute_seconds)
        self.downlink_seconds = float(downlink_seconds)
        self.timeout_steps = int(timeout_steps)
        self.name = name or (capacity.name if sharing is None else "shared")
        self.spec = spec

    def available_mbps(self, keys: torch.Tensor, steps: int) -> dict[str, torch.Tensor]:
        """Capacity of the uplink and the robot's share of it at each step.

        Returns:
            ``{"capacity_mbps": [E, S], "share_mbps": [E, S]}`` float64, plus
            ``"active_others"`` ``[E, S]`` int64 when the uplink is shared.
        """
        uplink = self.capacity.rates_mbps(keys, steps, self.step_seconds)
        if self.sharing is None:
            return {"capacity_mbps": uplink, "share_mbps": uplink}
        share, others = self.sharing.robot_rates(keys, uplink)
        return {"capacity_mbps": uplink, "share_mbps": share, "active_others": others}

    def upload_end_steps(self, share_mbps: torch.Tensor, wire_bytes: torch.Tensor) -> torch.Tensor:
        """When an upload started at each step ends, in (fractional) steps.

        Args:
            share_mbps: ``[E, S]`` capacity available to the robot per step (``S >= T``).
            wire_bytes: ``[E, T]`` bytes on the wire of a request sent at each step.

        Returns:
            ``[E, T]`` float64 end times in steps (``inf`` if it does not end within ``S`` steps).
        """
        E, T = wire_bytes.shape
        per_step = share_mbps * (1e6 / 8.0 * self.step_seconds)  # bytes the robot can send per step
        carried = torch.cat([torch.zeros(E, 1, dtype=torch.float64), torch.cumsum(per_step, dim=1)], dim=1)
        start = carried[:, :T]
        target = start + wire_bytes
        # j: the first step boundary by which the target is carried; the upload ends inside step
        # j - 1, where the capacity is constant.
        j = torch.searchsorted(carried.contiguous(), target.contiguous())
        t = torch.arange(T, dtype=torch.int64).expand(E, T)
        inside = (j - 1).clamp(0, per_step.shape[1] - 1)
        rate = torch.gather(per_step, 1, inside)
        done = torch.gather(carried, 1, inside)
        end = inside.to(torch.float64) + (target - done) / torch.where(rate > 0, rate, 1.0)
        end = torch.where(j > per_step.shape[1], math.inf, end)
        # Nothing to send: the upload ends at once (searchsorted may point before t on flat steps).
        return torch.where(wire_bytes <= 0, t.to(torch.float64), torch.maximum(end, t.to(torch.float64)))

    def _upload_ends(
        self, keys: torch.Tensor, wire: torch.Tensor, share_mbps: torch.Tensor
    ) -> tuple[torch.Tensor, int]:
        """Upload end steps, following the unfinished ones over longer horizons."""
        T = wire.shape[1]
        end = self.upload_end_steps(share_mbps, wire)
        horizon = share_mbps.shape[1]
        limit = max(horizon, MAX_HORIZON_FACTOR * T)
        pending = ~torch.isfinite(end).all(dim=1)
        while bool(pending.any()) and horizon < limit:
            horizon = min(4 * horizon, limit)
            rows = pending.nonzero().squeeze(1)
            longer = self.available_mbps(keys[rows], horizon)["share_mbps"]
            end[rows] = self.upload_end_steps(longer, wire[rows])
            pending = ~torch.isfinite(end).all(dim=1)
        return end, horizon

    def plan(self, keys: torch.Tensor, payload_bytes: torch.Tensor) -> LinkPlan:
        """The plan of a batch of episodes (see the module docstring for the semantics).

        Args:
            keys: ``[E]`` int64 per-episode link keys.
            payload_bytes: ``[E, T]`` float64 payload of a request sent at each step.

        Returns:
            The :class:`LinkPlan`, with extras ``capacity_mbps``, ``share_mbps``, ``upload_seconds``
            and ``lost`` (and ``bad_state`` with a loss overlay, ``active_others`` when shared), all
            ``[E, T]``.

        Raises:
            ValueError: if the shapes disagree or a payload is negative or not finite.
        """
        keys = torch.as_tensor(keys, dtype=torch.int64)
        payload = torch.as_tensor(payload_bytes, dtype=torch.float64)
        if keys.ndim != 1 or payload.ndim != 2 or payload.shape[0] != keys.shape[0]:
            raise ValueError(
                f"plan needs keys [E] and payload_bytes [E, T], got {tuple(keys.shape)} and {tuple(payload.shape)}"
            )
        if not bool(torch.isfinite(payload).all()) or bool((payload < 0).any()):
            raise ValueError("payload_bytes must be finite and >= 0")
        E, T = payload.shape
        if T == 0:
            empty = torch.zeros(E, 0, dtype=torch.int64)
            return LinkPlan(arrival=empty, free_at=empty.clone())
        rates = self.available_mbps(keys, 2 * T)
        wire = payload * self.overhead
        end, horizon = self._upload_ends(keys, wire, rates["share_mbps"])
        latency_steps = (self.compute_seconds + self.downlink_seconds) / self.step_seconds
        t = torch.arange(T, dtype=torch.int64).expand(E, T)
        finite = torch.isfinite(end)
        ready = torch.where(finite, end + latency_steps, float(horizon))
        arrival = torch.maximum(torch.ceil(ready - ARRIVAL_TOLERANCE).to(torch.int64), t)
        upload_done = torch.where(finite, torch.ceil(end - ARRIVAL_TOLERANCE), float(horizon)).to(torch.int64)

        extras = {name: value[:, :T] for name, value in rates.items()}
        extras["upload_seconds"] = (end - t) * self.step_seconds
        if self.loss is not None:
            lost, bad = self.loss.lost(keys, T)
            extras["bad_state"] = bad
        else:
            lost = torch.zeros(E, T, dtype=torch.bool)
        extras["lost"] = lost
        free_delivered = torch.maximum(arrival, t + 1)
        free_lost = torch.maximum(torch.maximum(t + self.timeout_steps, upload_done), t + 1)
        return LinkPlan(
            arrival=torch.where(lost, LOST, arrival),
            free_at=torch.where(lost, free_lost, free_delivered),
            extras=extras,
        )

    def describe(self) -> dict[str, Any]:
        """Parameters, formulas and sources of the whole link (plain, JSON-serialisable)."""
        out = super().describe()
        out.update(
            {
                "spec": self.spec,
                "request": {
                    "overhead": self.overhead,
                    "compute_seconds": self.compute_seconds,
                    "downlink_seconds": self.downlink_seconds,
                    "timeout_steps": self.timeout_steps,
                },
                "capacity": self.capacity.describe(),
                "loss": None if self.loss is None else self.loss.describe(),
                "sharing": None if self.sharing is None else self.sharing.describe(),
                "formulas": [
                    "wire bytes = overhead * payload bytes",
                    "upload end u: integral of the robot's capacity from t * step_seconds to u = wire bytes",
                    "ready = u + compute_seconds + downlink_seconds; arrival = ceil(ready / step_seconds)",
                    "delivered: free_at = max(arrival, t + 1); lost: arrival = LOST, "
                    "free_at = max(t + timeout_steps, ceil(u / step_seconds), t + 1)",
                ],
                "sources": [
                    "overhead 1.2: the paper's LIDAR measurement (426 KB scans, 16.4 Mbit/s and 3.92 Hz received "
                    "= 523 KB per message on the wire; Chinchali et al., RSS 2019, sec. II-C)",
                ],
            }
        )
        return out
