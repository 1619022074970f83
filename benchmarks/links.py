"""The delayed link the speed benchmarks time the env and the oracle with.

The benchmarks need a link whose answers come late and are sometimes lost, so that the env's
pending-request path and the oracle's delayed dynamic program are what is timed, but whose plan
costs next to nothing to draw, so that the figures are those of the env and the oracle and not of a
link model (the link models have their own benchmark, ``bench_links.py``).
"""

from __future__ import annotations

import torch

from offbench.envs.links.interface import LOST, Link, LinkPlan

__all__ = ["DelayedLink", "keyed_uniforms"]

# Park-Miller modulus: products of two values below it fit in int64, so the hash never overflows.
_MODULUS = 2**31 - 1


def keyed_uniforms(keys: torch.Tensor, steps: int, stream: int) -> torch.Tensor:
    """``[E, steps]`` float64 uniforms in [0, 1), a pure function of each key, the step and ``stream``.

    A multiplicative hash modulo ``2**31 - 1``, mixed four times: no global RNG and no generator
    per episode, so a plan is the same in any process and costs a few tensor operations.
    """
    step = torch.arange(steps, dtype=torch.int64)
    x = (keys.to(torch.int64)[:, None] % _MODULUS + 7919 * step + 104729 * (stream + 1)) % _MODULUS
    for _ in range(4):
        x = (x * 48271) % _MODULUS
        x = (x ^ (x >> 13)) % _MODULUS
    return x.to(torch.float64) / _MODULUS


class DelayedLink(Link):
    """Answers after a delay uniform in ``low..high`` steps; each request is lost with ``p_loss``.

    A lost request keeps the link busy ``timeout`` steps; otherwise the next request may go when
    the answer is in (at the earliest the next step).

    Args:
        low: shortest delay, in steps.
        high: longest delay, in steps.
        p_loss: probability that a request is lost.
        timeout: steps a lost request keeps the link busy.
    """

    name = "bench-delayed"

    def __init__(self, low: int = 1, high: int = 5, p_loss: float = 0.02, timeout: int = 5) -> None:
        super().__init__()
        if not 0 <= low <= high:
            raise ValueError(f"delays must satisfy 0 <= low <= high, got low={low}, high={high}")
        if not 0.0 <= p_loss <= 1.0:
            raise ValueError(f"p_loss must lie in [0, 1], got {p_loss}")
        if timeout < 1:
            raise ValueError(f"timeout must be >= 1 step, got {timeout}")
        self.low, self.high, self.p_loss, self.timeout = int(low), int(high), float(p_loss), int(timeout)

    def plan(self, keys: torch.Tensor, payload_bytes: torch.Tensor) -> LinkPlan:
        steps = payload_bytes.shape[-1]
        sent = torch.arange(steps, dtype=torch.int64).expand(keys.shape[0], steps)
        span = self.high - self.low + 1
        delay = self.low + (keyed_uniforms(keys, steps, 0) * span).to(torch.int64).clamp(max=span - 1)
        lost = keyed_uniforms(keys, steps, 1) < self.p_loss
        arrival = torch.where(lost, LOST, sent + delay)
        free_at = torch.where(lost, sent + self.timeout, sent + delay).clamp(min=sent + 1)
        return LinkPlan(arrival=arrival, free_at=free_at)

    def describe(self) -> dict:
        return {**super().describe(), "delay_steps": [self.low, self.high], "p_loss": self.p_loss,
                "timeout_steps": self.timeout}

    def label(self) -> str:
        """How the benchmarks name this link in the lines they print."""
        return f"delayed link (delays {self.low}-{self.high}, {self.p_loss:.0%} lost)"
