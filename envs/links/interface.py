"""The link interface: when a cloud query's answer arrives, and when the robot may ask again.

A cloud query is a *request* that uploads the step's payload. A :class:`Link` says at which step
its answer enters the cloud cache, or that it never does (:data:`LOST`), and from which step the
robot may send its next request. A link's randomness does not depend on the robot's actions, so a
link turns a per-episode key into a :class:`LinkPlan` that says, for a request sent at each step,
what happens to it; the env reads the plan, and the hindsight oracle reads the same plan to stay
exact. The paper's link, :class:`InstantLink`, answers every request at once; the congested links
of this package (:class:`~offbench.envs.links.link.CongestedLink`) implement the same interface.

How many requests an episode may send is a separate limit, the budget
(:mod:`offbench.envs.budget`): money and bandwidth are different limits.

All state is batched over episodes and kept as tensors; no Python loop over episodes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import torch

__all__ = ["LOST", "LinkPlan", "LinkPlanError", "Link", "InstantLink"]

#: Arrival value meaning "this answer never arrives".
LOST = -1


class LinkPlanError(ValueError):
    """A link plan that breaks the :class:`LinkPlan` contract (the message names the rule)."""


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
            episode, so it is never used).
        free_at: ``[E, T]`` int64, ``>= t + 1`` and ``>= arrival[t]`` for an answer that
            arrives. The first step at which the robot may send its next request: while a request
            is in flight (or until a lost one times out) the cloud query is masked, so at most one
            request is ever in flight.
        extras: optional ``[E, T]`` per-step diagnostics for accounting and reports (for example
            ``"capacity_mbps"``).

    Raises:
        LinkPlanError: if the shapes differ, the values are not integers, or a step breaks one of
            the rules above (the message names the rule and the first offending episode and step).
    """

    arrival: torch.Tensor
    free_at: torch.Tensor
    extras: dict[str, torch.Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.arrival.shape != self.free_at.shape or self.arrival.ndim != 2:
            raise LinkPlanError("arrival and free_at must both be [E, T]")
        for name in ("arrival", "free_at"):
            value = getattr(self, name)
            if value.is_floating_point() or value.is_complex() or value.dtype == torch.bool:
                raise LinkPlanError(f"{name} must hold integer steps, got {value.dtype}")
            if value.dtype != torch.int64:
                object.__setattr__(self, name, value.to(torch.int64))
        arrival, free_at = self.arrival, self.free_at
        t = torch.arange(arrival.shape[1], dtype=torch.int64)
        rules = (
            (free_at < t + 1, "free_at[t] must be >= t + 1"),
            ((arrival != LOST) & (arrival < t), f"arrival[t] must be >= t or LOST ({LOST})"),
            ((arrival != LOST) & (arrival > free_at), "arrival[t] must be <= free_at[t] (one request in flight)"),
        )
        for bad, rule in rules:
            if bool(bad.any()):
                e, s = (int(v) for v in bad.nonzero()[0])
                raise LinkPlanError(
                    f"{rule}: episode {e}, step {s} has arrival {int(arrival[e, s])}, "
                    f"free_at {int(free_at[e, s])}"
                )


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
        """Parameters, formulas and the sources of the default values (for metadata and docs).

        Every link's description holds at least ``name``, ``step_seconds``, ``instant`` and
        ``spec``: the normalised spec :func:`~offbench.envs.links.spec.make_link` rebuilds the
        link from (None for a link that was not built from a spec).
        """
        return {"name": self.name, "step_seconds": self.step_seconds, "instant": self.instant, "spec": None}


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

    def describe(self) -> dict[str, Any]:
        return {
            **super().describe(),
            "spec": {"name": "instant"},
            "formulas": ["arrival[t] = t", "free_at[t] = t + 1 (the env keeps no link state: never busy)"],
        }
