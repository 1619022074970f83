"""Two-state Markov chains driven by given uniforms, computed without a loop over steps.

The Gilbert-Elliott channel and every on/off cross-traffic source are two-state chains: from state
0 the chain moves to 1 with probability ``p_up``, from 1 back to 0 with ``p_down``. Driven by one
uniform ``u_t`` per step, the next state is ``u_t < p_up`` from 0 and ``u_t >= p_down`` from 1.
Per step that rule either *resets* the chain (both branches give the same state), *copies* the
state or *flips* it; so the state at ``t`` is the state at the last reset, flipped once per flip
since then: a cumulative maximum, a cumulative sum and two gathers, instead of ``T`` small steps.
"""

from __future__ import annotations

import torch

__all__ = ["two_state_chain", "two_state_chain_reference"]


def two_state_chain(start: torch.Tensor, u: torch.Tensor, p_up: float, p_down: float) -> torch.Tensor:
    """States of two-state chains over the last dimension.

    Args:
        start: ``[...]`` bool, the state at step 0.
        u: ``[..., S]`` float64 uniforms in [0, 1); ``u[..., s]`` drives the move into step ``s``
            (``u[..., 0]`` is not used).
        p_up: ``P(0 -> 1)`` per step.
        p_down: ``P(1 -> 0)`` per step.

    Returns:
        ``[..., S]`` bool, equal to :func:`two_state_chain_reference`.
    """
    steps = u.shape[-1]
    if steps == 0:
        return torch.zeros(u.shape, dtype=torch.bool)
    from_zero = u < p_up
    from_one = u >= p_down
    reset = from_zero == from_one
    flip = from_zero & ~from_one
    reset[..., 0] = True
    flip[..., 0] = False
    value = from_zero.clone()
    value[..., 0] = start
    index = torch.arange(steps, dtype=torch.int64).expand(u.shape)
    last = torch.cummax(torch.where(reset, index, 0), dim=-1).values
    flips = torch.cumsum(flip, dim=-1, dtype=torch.int64)
    since = flips - torch.gather(flips, -1, last)
    return torch.gather(value, -1, last) ^ (since % 2 == 1)


def two_state_chain_reference(start: torch.Tensor, u: torch.Tensor, p_up: float, p_down: float) -> torch.Tensor:
    """The same chains, step by step (the definition; for tests)."""
    out = torch.empty(u.shape, dtype=torch.bool)
    if u.shape[-1] == 0:
        return out
    state = start.clone()
    out[..., 0] = state
    for s in range(1, u.shape[-1]):
        state = torch.where(state, u[..., s] >= p_down, u[..., s] < p_up)
        out[..., s] = state
    return out
