"""The budget model: how many cloud requests an episode may send.

The paper's, :class:`FixedBudget`, allows ``N_budget`` requests per episode, whatever the link
(:mod:`offbench.envs.links`) does with them: money and bandwidth are different limits, so a budget
sits on top of any link.

All state is batched over ``num_envs`` and kept as tensors; no Python loop over envs.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import torch

__all__ = ["BudgetModel", "FixedBudget"]


class BudgetModel(ABC):
    """How many cloud requests the robots of a batched env may still send in their episodes.

    Args:
        num_envs: batch size of the env.
    """

    #: Name stored in run metadata and traces files.
    name: str = "budget"

    def __init__(self, num_envs: int) -> None:
        self.num_envs = num_envs

    @abstractmethod
    def reset(self, mask: torch.Tensor, budget: torch.Tensor) -> None:
        """Start new episodes where ``mask`` is set, with ``budget`` queries allowed ([num_envs])."""

    @abstractmethod
    def can_query(self) -> torch.Tensor:
        """``[num_envs]`` bool: the budget allows a request now."""

    @abstractmethod
    def budget_left(self) -> torch.Tensor:
        """``[num_envs]`` int64: requests the robot may still send this episode."""

    @abstractmethod
    def spend(self, sent: torch.Tensor) -> None:
        """Account for a request sent where ``sent`` is set (only where :meth:`can_query` holds)."""

    def describe(self) -> dict[str, Any]:
        """Plain-dict description for metadata."""
        return {"name": self.name}


class FixedBudget(BudgetModel):
    """The paper's budget: ``N_budget`` cloud requests per episode, whatever the link does with them."""

    name = "fixed-budget"

    def __init__(self, num_envs: int) -> None:
        super().__init__(num_envs)
        self._left = torch.zeros(num_envs, dtype=torch.int64)

    def reset(self, mask: torch.Tensor, budget: torch.Tensor) -> None:
        self._left = torch.where(mask, budget, self._left)

    def can_query(self) -> torch.Tensor:
        return self._left > 0

    def budget_left(self) -> torch.Tensor:
        return self._left

    def spend(self, sent: torch.Tensor) -> None:
        self._left = self._left - sent.to(torch.int64)
