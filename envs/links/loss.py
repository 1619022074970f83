"""Loss overlays: which requests never reach the cloud.

:class:`GilbertElliott` is the two-state burst-loss channel of Gilbert (1960) and Elliott (1963),
in the notation of Hasslinger and Hohlfeld ("The Gilbert-Elliott model for packet loss in real
time services on the Internet", MMB 2008). The channel is good (G) or bad (B) in each time step,
a Markov chain with ``P(G -> B) = p`` and ``P(B -> G) = r`` per step, and a message sent in state G
is lost with probability ``loss_good`` (``1 - k`` in Hasslinger and Hohlfeld), in state B with
``loss_bad`` (``1 - h``).

Loss is decided **per message, from the channel state at the step the request is sent**. That
keeps a request's fate a function of its send step alone (exogenous, so the hindsight oracle can
read it from the plan) and makes consecutive sends in a bad spell likely to be lost together,
which is what a burst model is for. It means: a message is lost or delivered as a whole (as a ROS
message over a lossy link is dropped, rather than retransmitted packet by packet); a larger
message is not more likely to be lost; and the channel evolves per step, so ``p`` and ``r`` are
per ``step_seconds``.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from offbench.envs.links.chains import two_state_chain
from offbench.envs.links.keyed import keyed_uniform, stream_id

__all__ = ["GilbertElliott"]

_STREAM_STATE = stream_id("loss.gilbert-elliott.state")
_STREAM_DRAW = stream_id("loss.gilbert-elliott.draw")


class GilbertElliott:
    """Gilbert-Elliott burst losses, per message, from the state at the send step.

    The first step's state is drawn from the stationary law (bad with probability
    ``p / (p + r)``), so loss rates are the same at every step of an episode.

    Args:
        p: ``P(G -> B)`` per step, in [0, 1].
        r: ``P(B -> G)`` per step, in (0, 1].
        loss_good: probability that a message sent in G is lost, in [0, 1].
        loss_bad: probability that a message sent in B is lost, in [0, 1].
    """

    name = "gilbert-elliott"

    def __init__(self, p: float = 0.01, r: float = 0.4, loss_good: float = 0.0, loss_bad: float = 1.0) -> None:
        checks = (("p", p, False), ("r", r, True), ("loss_good", loss_good, False), ("loss_bad", loss_bad, False))
        for label, value, low_open in checks:
            if not (math.isfinite(value) and 0.0 <= value <= 1.0) or (low_open and value == 0.0):
                interval = "(0, 1]" if low_open else "[0, 1]"
                raise ValueError(f"gilbert-elliott {label} must lie in {interval}, got {value!r}")
        self.p, self.r = float(p), float(r)
        self.loss_good, self.loss_bad = float(loss_good), float(loss_bad)

    @property
    def stationary_bad(self) -> float:
        """Long-run share of steps in the bad state, ``pi_B = p / (p + r)``."""
        return self.p / (self.p + self.r)

    @property
    def mean_loss(self) -> float:
        """Long-run message loss rate, ``loss_good * (1 - pi_B) + loss_bad * pi_B``."""
        pi_b = self.stationary_bad
        return self.loss_good * (1.0 - pi_b) + self.loss_bad * pi_b

    @property
    def mean_bad_burst_steps(self) -> float:
        """Mean length of a bad spell, ``1 / r`` steps."""
        return 1.0 / self.r

    def bad_states(self, keys: torch.Tensor, steps: int) -> torch.Tensor:
        """The channel state of every step.

        Returns:
            ``[E, S]`` bool, True where the channel is bad.
        """
        u = keyed_uniform(keys, _STREAM_STATE, torch.arange(steps, dtype=torch.int64))
        if steps == 0:
            return torch.zeros(u.shape, dtype=torch.bool)
        # The first uniform draws the stationary start; the others drive G -> B (p), B -> G (r).
        return two_state_chain(u[:, 0] < self.stationary_bad, u, self.p, self.r)

    def lost(self, keys: torch.Tensor, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Whether a message sent at each step is lost.

        Returns:
            ``(lost, bad)``: two ``[E, S]`` bool tensors, the fate of a message sent at each step
            and the channel state it was sent in.
        """
        bad = self.bad_states(keys, steps)
        u = keyed_uniform(keys, _STREAM_DRAW, torch.arange(steps, dtype=torch.int64))
        threshold = torch.where(bad, self.loss_bad, self.loss_good)
        return u < threshold, bad

    def describe(self) -> dict[str, Any]:
        """Parameters, derived rates, formulas and sources."""
        return {
            "model": self.name,
            "params": {"p": self.p, "r": self.r, "loss_good": self.loss_good, "loss_bad": self.loss_bad},
            "stationary_bad": self.stationary_bad,
            "mean_loss": self.mean_loss,
            "mean_bad_burst_steps": self.mean_bad_burst_steps,
            "formulas": [
                "P(G -> B) = p, P(B -> G) = r per step; pi_B = p / (p + r)",
                "mean loss = loss_good * (1 - pi_B) + loss_bad * pi_B  (= (1-k)(1-pi_B) + (1-h) pi_B)",
                "mean bad burst = 1 / r steps",
                "a message is lost with the loss probability of the state at its send step",
            ],
            "sources": [
                "Hasslinger and Hohlfeld, The Gilbert-Elliott model for packet loss in real time "
                "services on the Internet, MMB 2008",
                "Pieper and Voran, NTIA: Gilbert-Elliott parameters; typical p 0.005-0.05, r 0.3-0.6, "
                "giving 1-5% loss (known to underfit indoor 802.11)",
            ],
        }
