"""Small links for tests and benchmarks: a constant delay, losses at chosen steps, a random plan.

They implement :class:`offbench.envs.links.interface.Link` exactly as a real link model does (batched, pure
torch, a pure function of the keys), but with behaviour simple enough to check by hand.
"""

from __future__ import annotations

import torch

from offbench.envs.links.interface import LOST, Link, LinkPlan

__all__ = ["ConstantDelayLink", "ScriptedLink", "RandomLink", "uniform_from_key"]

# Park-Miller modulus: products of two values below it fit in int64, so the hash never overflows.
_MODULUS = 2**31 - 1


def uniform_from_key(keys: torch.Tensor, steps: int, salt: int) -> torch.Tensor:
    """``[E, steps]`` float64 uniforms in [0, 1), a pure function of each key, the step and ``salt``.

    A few rounds of a multiplicative hash modulo ``2**31 - 1`` (no global RNG, no generator per
    episode), good enough for test and benchmark links.
    """
    t = torch.arange(steps, dtype=torch.int64)
    x = (keys.to(torch.int64)[:, None] % _MODULUS + 7919 * t + 104729 * (salt + 1)) % _MODULUS
    for _ in range(4):
        x = (x * 48271) % _MODULUS
        x = (x ^ (x >> 13)) % _MODULUS
    return x.to(torch.float64) / _MODULUS


class ConstantDelayLink(Link):
    """Every answer arrives ``delay`` steps after its request; the next request may go then.

    Args:
        delay: steps from a request to its answer (0: at once, like the instant link).
        busy: extra steps the link stays busy after an answer arrives.
    """

    name = "toy-constant-delay"

    def __init__(self, delay: int, busy: int = 0) -> None:
        super().__init__()
        self.delay, self.busy = int(delay), int(busy)

    def plan(self, keys: torch.Tensor, payload_bytes: torch.Tensor) -> LinkPlan:
        steps = payload_bytes.shape[-1]
        t = torch.arange(steps, dtype=torch.int64).expand(keys.shape[0], steps)
        arrival = t + self.delay
        return LinkPlan(arrival=arrival.clone(), free_at=torch.maximum(arrival + self.busy, t + 1))


class ScriptedLink(Link):
    """Answers after ``delay`` steps, except requests sent at ``lost_at``: those are lost.

    Args:
        delay: steps from a request to its answer.
        lost_at: steps whose requests are lost.
        timeout: a lost request keeps the link busy this many steps.
    """

    name = "toy-scripted"

    def __init__(self, delay: int = 0, lost_at: tuple[int, ...] = (), timeout: int = 1) -> None:
        super().__init__()
        self.delay, self.lost_at, self.timeout = int(delay), tuple(lost_at), int(timeout)

    def plan(self, keys: torch.Tensor, payload_bytes: torch.Tensor) -> LinkPlan:
        steps = payload_bytes.shape[-1]
        t = torch.arange(steps, dtype=torch.int64).expand(keys.shape[0], steps)
        lost = torch.isin(t, torch.tensor(self.lost_at, dtype=torch.int64))
        arrival = torch.where(lost, LOST, t + self.delay)
        free_at = torch.where(lost, t + self.timeout, torch.maximum(t + self.delay, t + 1))
        return LinkPlan(arrival=arrival, free_at=free_at)


class RandomLink(Link):
    """A random plan per key: uniform delays, independent losses, sometimes a busy link after.

    Args:
        low: smallest delay (steps).
        high: largest delay (steps).
        p_loss: probability that a request is lost.
        timeout: a lost request keeps the link busy this many steps.
        p_busy: probability that the link stays busy one more step after an answer arrives.
        bytes_per_step: if set, a request is lost when its payload exceeds this many bytes.
    """

    name = "toy-random"

    def __init__(
        self,
        low: int = 0,
        high: int = 3,
        p_loss: float = 0.1,
        timeout: int = 2,
        p_busy: float = 0.0,
        bytes_per_step: float | None = None,
    ) -> None:
        super().__init__()
        self.low, self.high, self.p_loss = int(low), int(high), float(p_loss)
        self.timeout, self.p_busy, self.bytes_per_step = int(timeout), float(p_busy), bytes_per_step

    def plan(self, keys: torch.Tensor, payload_bytes: torch.Tensor) -> LinkPlan:
        steps = payload_bytes.shape[-1]
        t = torch.arange(steps, dtype=torch.int64).expand(keys.shape[0], steps)
        span = self.high - self.low + 1
        delay = self.low + (uniform_from_key(keys, steps, 0) * span).to(torch.int64).clamp(max=span - 1)
        lost = uniform_from_key(keys, steps, 1) < self.p_loss
        if self.bytes_per_step is not None:
            lost |= payload_bytes > self.bytes_per_step
        busy = (uniform_from_key(keys, steps, 2) < self.p_busy).to(torch.int64)
        arrival = torch.where(lost, LOST, t + delay)
        free_at = torch.where(lost, t + self.timeout, t + delay + busy).clamp(min=t + 1)
        return LinkPlan(arrival=arrival, free_at=free_at)

    def describe(self) -> dict:
        return {
            **super().describe(),
            "delay_steps": [self.low, self.high],
            "p_loss": self.p_loss,
            "timeout_steps": self.timeout,
            "p_busy": self.p_busy,
        }
