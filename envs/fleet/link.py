"""One uplink shared by a fleet's own requests: capacity, losses, and max-min fair uploads.

Unlike :class:`~offbench.envs.links.link.CongestedLink`, whose other robots are exogenous, every
robot of a fleet decides, so when an answer arrives depends on what the others send: the link
cannot be planned at reset. :class:`FleetLink` advances the uploads in flight one step at a time.

Within step ``t`` (time ``[t, t + 1)`` in steps) the uplink carries ``B = C_t * step_seconds *
1e6 / 8`` bytes, ``C_t`` the capacity process's rate of the step (one process per fleet, keyed by
the fleet's link key). The uploads in flight share it max-min fairly; every one of them is greedy,
so they share it equally, and one that ends hands its share to the others at once (processor
sharing). With ``r_i`` the bytes upload ``i`` has left at the start of the step:

* each upload is served ``min(r_i, x)`` bytes in the step, where the level ``x`` solves
  ``sum_i min(r_i, x) = B`` (water-filling; ``x = inf`` when ``sum_i r_i <= B``);
* an upload with ``r_i <= x`` ends inside the step, at ``t + sum_j min(r_j, r_i) / B``: until it
  ends every upload still in flight has been served as much as it, and the link is never idle.

Uploads start only at decision times (step boundaries), so within a step the set in flight only
shrinks and the two formulas are exact. A request sent at step ``t`` puts
``overhead * payload_bytes`` on the wire from time ``t``; its answer is ready
``compute_seconds + downlink_seconds`` after its upload ends and enters the cloud cache at the
first decision step at or after that time, ``arrival = ceil(ready - 1e-9)`` (the tolerance of
:data:`~offbench.envs.links.link.ARRIVAL_TOLERANCE`). A request is lost with the loss overlay's
probability of its send step (Gilbert-Elliott, one channel per robot, keyed by the robot's key);
a lost request still uploads (its bytes share the link) and frees its robot's link at
``max(t + timeout_steps, ceil(upload end), t + 1)``; a delivered one at its arrival. These are
the rules of the single-robot link, so a fleet of one robot replays ``CongestedLink`` exactly
(tested).
"""

from __future__ import annotations

import math
from typing import Any

import torch

from offbench.envs.links.capacity import CapacityModel
from offbench.envs.links.keyed import keyed_bits, stream_id
from offbench.envs.links.link import ARRIVAL_TOLERANCE, CongestedLink
from offbench.envs.links.loss import GilbertElliott
from offbench.envs.links.sharing import max_min_level
from offbench.envs.links.spec import make_link

__all__ = ["FleetLink", "share_step", "robot_keys", "MAX_FLEET_ROBOTS"]

#: Most robots in a fleet (the finish-time formula is O(N^2) per fleet and step).
MAX_FLEET_ROBOTS = 16

_STREAM_ROBOT = stream_id("fleet.robot-key")


def robot_keys(fleet_keys: torch.Tensor, robots: int) -> torch.Tensor:
    """``[E, N]`` int64 keys of each robot's own randomness (its loss channel) from the fleet's keys."""
    return keyed_bits(torch.as_tensor(fleet_keys, dtype=torch.int64), _STREAM_ROBOT, torch.arange(robots))


def share_step(remaining: torch.Tensor, bytes_per_step: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Advance the uploads in flight over one step of equal (max-min fair) sharing.

    Args:
        remaining: ``[E, N]`` float64 bytes each upload has left (0 = no upload in flight).
        bytes_per_step: ``[E]`` float64 bytes the uplink carries in the step, ``>= 0``.

    Returns:
        ``(left, ends, offset)``: ``[E, N]`` bytes left after the step, bool uploads that end
        inside it, and float64 when they end, in steps after the step's start (``inf`` where none).
    """
    active = remaining > 0
    level = max_min_level(bytes_per_step, remaining)
    served = torch.minimum(remaining, level[:, None])
    ends = active & (remaining <= level[:, None])
    # Upload i ends once every upload has been served min(r_j, r_i): sum_j min(r_j, r_i) / B.
    cover = torch.minimum(remaining[:, None, :], remaining[:, :, None]).sum(-1)
    rate = torch.where(bytes_per_step > 0, bytes_per_step, 1.0)[:, None]
    offset = torch.where(ends, cover / rate, math.inf)
    left = torch.where(ends, 0.0, remaining - served)
    return left, ends, offset


class FleetLink:
    """The fleet's uplink: a capacity process per fleet, a loss channel per robot, request costs.

    Args:
        capacity: the capacity of the whole uplink.
        loss: the loss overlay (one independent channel per robot), or None.
        overhead: wire bytes per payload byte, ``>= 1``.
        compute_seconds: the cloud model's compute time.
        downlink_seconds: latency of the answer on its way back.
        timeout_steps: steps after the send at which a lost request frees its robot's link.
        step_seconds: seconds per time step.
        name: the name users selected it by.
        spec: the normalised spec it was built from.
    """

    instant = False

    def __init__(
        self,
        capacity: CapacityModel,
        *,
        loss: GilbertElliott | None = None,
        overhead: float = 1.23,
        compute_seconds: float = 0.02,
        downlink_seconds: float = 0.05,
        timeout_steps: int = 5,
        step_seconds: float = 0.1,
        name: str = "fleet",
        spec: dict[str, Any] | None = None,
    ) -> None:
        # The single-robot link validates the same request parameters; build one to reuse it.
        self.single = CongestedLink(
            capacity, loss=loss, overhead=overhead, compute_seconds=compute_seconds,
            downlink_seconds=downlink_seconds, timeout_steps=timeout_steps, step_seconds=step_seconds,
            name=name, spec=spec,
        )
        self.capacity = capacity
        self.loss = loss
        self.overhead = self.single.overhead
        self.timeout_steps = self.single.timeout_steps
        self.step_seconds = self.single.step_seconds
        self.latency_steps = (self.single.compute_seconds + self.single.downlink_seconds) / self.step_seconds
        self.name = name
        self.spec = spec

    @classmethod
    def from_spec(cls, spec: Any = "cellular", step_seconds: float = 0.1) -> FleetLink:
        """The fleet link of a link spec (a preset name or a table, as ``network`` takes).

        A ``shared`` spec's ``uplink`` is the fleet's capacity and its cross-traffic parameters
        (``robots``, ``active``, ...) are dropped: the fleet's own robots are the traffic.

        Raises:
            ValueError: for the instant link, which has no capacity to share.
        """
        link = make_link(spec, step_seconds)
        if not isinstance(link, CongestedLink):
            raise ValueError("a fleet needs a congested link (a capacity to share), not the instant link")
        return cls(
            link.capacity, loss=link.loss, overhead=link.overhead, compute_seconds=link.compute_seconds,
            downlink_seconds=link.downlink_seconds, timeout_steps=link.timeout_steps,
            step_seconds=link.step_seconds, name=link.name, spec=link.spec,
        )

    def bytes_per_step(self, fleet_keys: torch.Tensor, steps: int) -> torch.Tensor:
        """``[E, S]`` float64 bytes the whole uplink carries in each step."""
        rates = self.capacity.rates_mbps(torch.as_tensor(fleet_keys, dtype=torch.int64), steps, self.step_seconds)
        return rates * (1e6 / 8.0 * self.step_seconds)

    def lost(self, fleet_keys: torch.Tensor, robots: int, steps: int) -> torch.Tensor:
        """``[E, N, S]`` bool: a request robot ``i`` sends at step ``s`` is lost."""
        E = len(fleet_keys)
        if self.loss is None:
            return torch.zeros(E, robots, steps, dtype=torch.bool)
        keys = robot_keys(fleet_keys, robots).reshape(-1)
        lost, _ = self.loss.lost(keys, steps)
        return lost.reshape(E, robots, steps)

    def arrival_step(self, ready: torch.Tensor, sent: torch.Tensor) -> torch.Tensor:
        """The decision step an answer ready at (fractional) step ``ready`` enters the cache."""
        return torch.maximum(torch.ceil(ready - ARRIVAL_TOLERANCE).to(torch.int64), sent)

    def describe(self) -> dict[str, Any]:
        """Parameters and formulas (plain, JSON-serialisable)."""
        out = self.single.describe()
        out["name"] = self.name
        out["sharing"] = {
            "model": "fleet",
            "formulas": [
                "the fleet's uploads in flight share the step's B bytes max-min fairly (all greedy: equally)",
                "served min(r_i, x) with sum_i min(r_i, x) = B; upload i ends at t + sum_j min(r_j, r_i) / B",
                "one loss channel per robot, keyed by the robot's key",
            ],
        }
        return out
