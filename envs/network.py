"""Network models: when the cloud can be asked, and when its answer arrives.

A cloud query is a *request*. The network model accepts it or not and says after how many time
steps the answer arrives (0 = at once, :data:`LOST` = never); the env fills the cloud cache when the
answer arrives. The paper's model, :class:`FixedBudget`, accepts ``N_budget`` requests per episode
and answers each at once. Congested links (a capacity process, a loss overlay, a FIFO queue, a fair
share among robots) implement the same interface and return real delays.

All state is batched over ``num_envs`` and kept as tensors; no Python loop over envs.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import torch

__all__ = ["NetworkModel", "FixedBudget", "LOST", "LinkPlan", "Link", "InstantLink"]

#: Delay value meaning "this answer never arrives".
LOST = -1


@dataclass(frozen=True)
class LinkPlan:
    """What a link does, in hindsight, with a request sent at each step of a batch of episodes.

    A link's randomness (capacity, losses, other robots' traffic) does not depend on the robot's
    actions, so it is drawn per episode from a key, and for a single request in flight the fate of
    a request depends only on the step it is sent at. That is what keeps the hindsight oracle
    exact: it reads the plan of its episode.

    Attributes:
        arrival: ``[E, T]`` int64. For a request sent at step ``t``: the step ``s >= t`` at whose
            decision its answer is in the cloud cache (``s == t``: at once, as with the paper's
            fixed budget), or :data:`LOST` (never). May exceed ``T - 1`` (arrives after the
            episode).
        free_at: ``[E, T]`` int64, ``>= t + 1``. The first step at which the robot may send its
            next request: while a request is in flight (or until a lost one times out) the cloud
            query is masked.
        extras: optional ``[E, T]`` per-step diagnostics for accounting and reports (for example
            ``"capacity_mbps"``).
    """

    arrival: torch.Tensor
    free_at: torch.Tensor
    extras: dict[str, torch.Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.arrival.shape != self.free_at.shape or self.arrival.ndim != 2:
            raise ValueError("arrival and free_at must both be [E, T]")


class Link(ABC):
    """An uplink from the robot to the cloud: turns per-episode keys into a :class:`LinkPlan`.

    Implementations are batched and pure torch (no Python loop over episodes); ``plan`` is a pure
    function of its arguments, so the same key gives the same link in any process.

    Attributes:
        name: the name users select it by (``--env-opt network=<name>``).
        step_seconds: seconds per time step of the scenario (0.1 for a 10 Hz robot).
    """

    name: str = "link"

    def __init__(self, step_seconds: float = 0.1) -> None:
        self.step_seconds = float(step_seconds)

    @abstractmethod
    def plan(self, keys: torch.Tensor, payload_bytes: torch.Tensor) -> LinkPlan:
        """The plan of a batch of episodes.

        Args:
            keys: ``[E]`` int64 per-episode link keys (seeds of the exogenous randomness).
            payload_bytes: ``[E, T]`` float64 bytes a request sent at each step uploads.

        Returns:
            The episodes' :class:`LinkPlan`.
        """

    @property
    def instant(self) -> bool:
        """Whether every answer arrives in the step it is asked for (no pending state)."""
        return False

    def describe(self) -> dict[str, Any]:
        """Parameters, formulas and the sources of the default values (for metadata and docs)."""
        return {"name": self.name, "step_seconds": self.step_seconds}


class InstantLink(Link):
    """The paper's link: every answer arrives at once and is never lost."""

    name = "instant"

    def plan(self, keys: torch.Tensor, payload_bytes: torch.Tensor) -> LinkPlan:
        steps = payload_bytes.shape[-1]
        t = torch.arange(steps, dtype=torch.int64).expand(keys.shape[0], steps)
        return LinkPlan(arrival=t.clone(), free_at=t + 1)

    @property
    def instant(self) -> bool:
        return True


class NetworkModel(ABC):
    """The link between the robots of a batched env and the cloud.

    Args:
        num_envs: batch size of the env.
        bytes_per_query: bytes sent per cloud query (for the accounting).
    """

    #: Name stored in run metadata and traces files.
    name: str = "network"

    def __init__(self, num_envs: int, bytes_per_query: float = 0.0) -> None:
        self.num_envs = num_envs
        self.bytes_per_query = float(bytes_per_query)

    @abstractmethod
    def reset(self, mask: torch.Tensor, budget: torch.Tensor) -> None:
        """Start new episodes where ``mask`` is set, with ``budget`` queries allowed ([num_envs])."""

    @abstractmethod
    def can_query(self) -> torch.Tensor:
        """``[num_envs]`` bool: a request sent now would be accepted."""

    @abstractmethod
    def budget_left(self) -> torch.Tensor:
        """``[num_envs]`` int64: queries the robot may still send this episode."""

    @abstractmethod
    def request(self, want: torch.Tensor) -> torch.Tensor:
        """Send a request where ``want`` is set (only where :meth:`can_query` holds).

        Returns:
            ``[num_envs]`` int64 delay in time steps until the answer arrives: 0 = at once,
            :data:`LOST` = never. Entries where ``want`` is False are meaningless.
        """

    def advance(self, ended: torch.Tensor) -> None:
        """Called when the time step ends where ``ended`` is set (links evolve with time)."""

    def describe(self) -> dict:
        """Plain-dict description for metadata."""
        return {"name": self.name, "bytes_per_query": self.bytes_per_query}


class FixedBudget(NetworkModel):
    """The paper's network model: ``N_budget`` cloud queries per episode, each answered at once."""

    name = "fixed-budget"

    def __init__(self, num_envs: int, bytes_per_query: float = 0.0) -> None:
        super().__init__(num_envs, bytes_per_query)
        self._left = torch.zeros(num_envs, dtype=torch.int64)
        self._zero = torch.zeros(num_envs, dtype=torch.int64)

    def reset(self, mask: torch.Tensor, budget: torch.Tensor) -> None:
        self._left = torch.where(mask, budget, self._left)

    def can_query(self) -> torch.Tensor:
        return self._left > 0

    def budget_left(self) -> torch.Tensor:
        return self._left

    def request(self, want: torch.Tensor) -> torch.Tensor:
        self._left = self._left - want.to(torch.int64)
        return self._zero
