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

import torch

__all__ = ["NetworkModel", "FixedBudget", "LOST"]

#: Delay value meaning "this answer never arrives".
LOST = -1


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
