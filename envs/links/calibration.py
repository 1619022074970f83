"""What the ``stream`` policy receives over a link: the figures a scenario is calibrated to.

The ``stream`` policy sends a request whenever the link is free (at step 0, then at each
``free_at``), as a ROS publisher does that drops messages while the previous one is in flight. Given
a link's plan, what it receives follows without running an env: :func:`stream_figures` walks the
plan of every episode at once (one loop over the steps, batched over episodes) and reports answers
per second and goodput.

Conventions: an answer counts as received if it arrives within the episode (``arrival <= T - 1``);
rates are per second of episode (``T * step_seconds``). ``goodput_mbps`` counts payload bits of
received answers, ``wire_mbps`` the same messages on the wire (``overhead`` times that): the
paper's "16.4 Mbps received" is a wire rate (16.4 Mbit/s / 3.92 Hz = 523 KB per 426 KB scan).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from offbench.envs.links.interface import LOST, Link, LinkPlan

__all__ = ["StreamFigures", "stream_sends", "stream_figures", "stream_figures_from_plan", "mathis_throughput_mbps"]


@dataclass(frozen=True)
class StreamFigures:
    """Per-episode figures of the ``stream`` policy (each ``[E]`` float64).

    Attributes:
        hz: answers received per second.
        goodput_mbps: payload Mbit/s of the answers received.
        wire_mbps: the same messages on the wire, Mbit/s.
        sent_hz: requests sent per second.
        lost_share: share of the requests sent that were lost.
        delay_steps: mean steps from send to arrival of the answers received (nan if none).
    """

    hz: torch.Tensor
    goodput_mbps: torch.Tensor
    wire_mbps: torch.Tensor
    sent_hz: torch.Tensor
    lost_share: torch.Tensor
    delay_steps: torch.Tensor

    def summary(self) -> dict[str, float]:
        """Mean and standard deviation over episodes of every figure."""
        out: dict[str, float] = {}
        for name in ("hz", "goodput_mbps", "wire_mbps", "sent_hz", "lost_share", "delay_steps"):
            value = getattr(self, name)
            out[name] = float(torch.nanmean(value))
            out[f"{name}_std"] = float(value[~torch.isnan(value)].std()) if value.numel() > 1 else 0.0
        return out


def stream_sends(plan: LinkPlan) -> torch.Tensor:
    """Where the ``stream`` policy sends: at step 0 and then whenever the link becomes free.

    Returns:
        ``[E, T]`` bool.
    """
    E, T = plan.free_at.shape
    sends = torch.zeros(E, T, dtype=torch.bool)
    free = torch.zeros(E, dtype=torch.int64)
    for t in range(T):
        send = free <= t
        sends[:, t] = send
        free = torch.where(send, plan.free_at[:, t], free)
    return sends


def stream_figures_from_plan(
    plan: LinkPlan, payload_bytes: torch.Tensor, step_seconds: float, overhead: float = 1.0
) -> StreamFigures:
    """The ``stream`` policy's figures from a plan.

    Args:
        plan: the episodes' plan ``[E, T]``.
        payload_bytes: ``[E, T]`` payload of a request sent at each step.
        step_seconds: seconds per step.
        overhead: wire bytes per payload byte.

    Returns:
        The :class:`StreamFigures`.
    """
    payload = torch.as_tensor(payload_bytes, dtype=torch.float64).expand(plan.arrival.shape)
    E, T = plan.arrival.shape
    sends = stream_sends(plan)
    t = torch.arange(T, dtype=torch.int64)
    received = sends & (plan.arrival != LOST) & (plan.arrival <= T - 1)
    lost = sends & (plan.arrival == LOST)
    seconds = T * step_seconds
    n_received = received.sum(dim=1).to(torch.float64)
    n_sent = sends.sum(dim=1).to(torch.float64)
    payload_bits = torch.where(received, payload, 0.0).sum(dim=1) * 8.0
    delay = torch.where(received, (plan.arrival - t).to(torch.float64), 0.0).sum(dim=1)
    return StreamFigures(
        hz=n_received / seconds,
        goodput_mbps=payload_bits / seconds / 1e6,
        wire_mbps=payload_bits * overhead / seconds / 1e6,
        sent_hz=n_sent / seconds,
        lost_share=lost.sum(dim=1).to(torch.float64) / n_sent.clamp(min=1.0),
        delay_steps=torch.where(n_received > 0, delay / n_received.clamp(min=1.0), torch.nan),
    )


def stream_figures(link: Link, keys: torch.Tensor, payload_bytes: torch.Tensor) -> StreamFigures:
    """What the ``stream`` policy receives over ``link`` in the episodes ``keys``.

    Args:
        link: any :class:`~offbench.envs.links.interface.Link` (its ``overhead``, if it has one, converts
            payload to wire bytes; otherwise 1).
        keys: ``[E]`` int64 episode keys.
        payload_bytes: ``[E, T]`` payload per step, or ``[T]`` for the same in every episode.

    Returns:
        The :class:`StreamFigures`.
    """
    keys = torch.as_tensor(keys, dtype=torch.int64)
    payload = torch.as_tensor(payload_bytes, dtype=torch.float64)
    if payload.ndim == 1:
        payload = payload.expand(keys.shape[0], payload.shape[0])
    if payload.ndim != 2:
        raise ValueError("payload_bytes must be [T] or [E, T]")
    plan = link.plan(keys, payload.contiguous())
    return stream_figures_from_plan(plan, payload, link.step_seconds, float(getattr(link, "overhead", 1.0)))



def mathis_throughput_mbps(mss_bytes: float, rtt_seconds: float, loss_rate: float) -> float:
    """The Mathis et al. (1997) bound on one TCP flow's throughput: ``(MSS / RTT) * 1.22 / sqrt(p)``.

    A sanity check of a link model's levels against its losses: a capacity far above this bound
    could not be filled by one TCP flow with that packet loss rate.

    Args:
        mss_bytes: maximum segment size, bytes (1460 on Ethernet-sized paths).
        rtt_seconds: round-trip time, > 0.
        loss_rate: packet loss probability, in (0, 1].

    Returns:
        Mbit/s.

    Raises:
        ValueError: if an argument is out of range.
    """
    if not (mss_bytes > 0 and rtt_seconds > 0 and 0 < loss_rate <= 1):
        raise ValueError("mathis_throughput_mbps needs mss_bytes > 0, rtt_seconds > 0 and loss_rate in (0, 1]")
    return mss_bytes * 8 / rtt_seconds * 1.22 / loss_rate**0.5 / 1e6
