"""Mahimahi link traces: read, write, and generate example traces from the Markov capacity model.

Mahimahi's link shell (Netravali et al., USENIX ATC 2015) replays a trace file with one line per
delivery opportunity of one 1,500-byte packet; the value is the time in milliseconds (a whole
number, non-decreasing; several equal lines are several packets in that millisecond). The trace
loops: after its last line, it starts again with every time shifted by the last timestamp.

No real traces ship with offbench (no registry package holds mahimahi, Pensieve, FCC or HSDPA
trace sets), so :func:`write_example_traces` writes example traces generated from
:class:`~offbench.envs.links.capacity.MarkovCapacity`; users bring recorded ones with the same
format.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from offbench.atomic import atomic_write_text

if TYPE_CHECKING:
    from offbench.envs.links.capacity import CapacityModel

__all__ = [
    "MAHIMAHI_PACKET_BYTES",
    "TraceFormatError",
    "read_mahimahi",
    "write_mahimahi",
    "timestamps_from_rates",
    "capacity_trace",
    "EXAMPLE_TRACES",
    "write_example_traces",
    "MAX_TRACE_MS",
    "MAX_EXAMPLE_SECONDS",
    "MAX_KEY",
]

#: Bytes delivered per line of a Mahimahi trace.
MAHIMAHI_PACKET_BYTES = 1500
#: Largest time a trace line may hold, ms (about 32 years). An episode starts at a keyed offset
#: ``u * period`` computed in float64, exact to the millisecond only below 2**53 ms; and the
#: per-step counts stay far inside int64.
MAX_TRACE_MS = 10**12
#: Longest example trace :func:`write_example_traces` writes, s (an hour: at 40 Mbit/s that is
#: 12 million lines, about 100 MB; the trace loops, so a longer one adds nothing but size).
MAX_EXAMPLE_SECONDS = 3600.0
#: Largest link key: keys are int64 (the keyed draws hash them in int64 torch ops).
MAX_KEY = 2**63 - 1


class TraceFormatError(ValueError):
    """A file that is not a Mahimahi trace (the message names the file, the line and the problem)."""


def read_mahimahi(path: str | Path) -> torch.Tensor:
    """The delivery-opportunity times of a Mahimahi trace.

    Blank lines are skipped. Every other line must be a whole number of milliseconds ``>= 0``,
    not smaller than the line before, and the last one must be ``> 0`` (it is the loop period).

    Args:
        path: the trace file.

    Returns:
        ``[n]`` int64 times in ms, non-decreasing.

    Raises:
        TraceFormatError: if the file is missing, empty or has a malformed line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TraceFormatError(f"Mahimahi trace {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TraceFormatError(f"Mahimahi trace {path} cannot be read: {exc}") from None
    values: list[int] = []
    last = 0
    for number, line in enumerate(text.splitlines(), start=1):
        item = line.strip()
        if not item:
            continue
        # ASCII digits only: str.isdigit() also takes "²", which int() refuses.
        if not (item.isascii() and item.isdigit()):
            raise TraceFormatError(
                f"Mahimahi trace {path}, line {number}: expected a whole number of ms >= 0, got {item[:40]!r}"
            )
        value = int(item)
        if value > MAX_TRACE_MS:
            raise TraceFormatError(
                f"Mahimahi trace {path}, line {number}: time {item[:40]} ms is beyond the largest, "
                f"{MAX_TRACE_MS:.0e} ms (about 32 years)"
            )
        if value < last:
            raise TraceFormatError(
                f"Mahimahi trace {path}, line {number}: time {value} ms is before the previous line's {last} ms"
            )
        values.append(value)
        last = value
    if not values:
        raise TraceFormatError(f"Mahimahi trace {path} has no delivery opportunities")
    if values[-1] == 0:
        raise TraceFormatError(f"Mahimahi trace {path}: the last time (the loop period) must be > 0 ms")
    return torch.tensor(values, dtype=torch.int64)


def write_mahimahi(path: str | Path, timestamps_ms: torch.Tensor | Sequence[int]) -> Path:
    """Write delivery-opportunity times as a Mahimahi trace (atomically).

    Args:
        path: the destination file.
        timestamps_ms: whole milliseconds, non-decreasing, the last ``> 0``.

    Returns:
        The path written.

    Raises:
        TraceFormatError: if the times are not a valid trace.
    """
    times = torch.as_tensor(timestamps_ms)
    if times.ndim != 1 or times.numel() == 0:
        raise TraceFormatError("a Mahimahi trace needs a non-empty 1-D list of times")
    if times.is_floating_point():
        if not torch.equal(times, torch.round(times)):
            raise TraceFormatError("Mahimahi times must be whole milliseconds")
        times = times.to(torch.int64)
    if bool((times < 0).any()) or bool((times[1:] < times[:-1]).any()):
        raise TraceFormatError("Mahimahi times must be >= 0 and non-decreasing")
    if int(times[-1]) > MAX_TRACE_MS:
        raise TraceFormatError(f"Mahimahi times must be at most {MAX_TRACE_MS:.0e} ms")
    if int(times[-1]) == 0:
        raise TraceFormatError("the last Mahimahi time (the loop period) must be > 0 ms")
    return atomic_write_text(path, "\n".join(str(int(v)) for v in times.tolist()) + "\n")


def timestamps_from_rates(rates_mbps: torch.Tensor, step_seconds: float) -> torch.Tensor:
    """Mahimahi delivery times that carry a per-step capacity.

    Within a step the capacity is spread evenly over time; packet ``k`` (``k = 1, 2, ...``) gets
    the first whole millisecond by which ``k * 1500`` bytes have been carried. The last
    opportunity ends the trace (the loop period), so a final part-packet is dropped.

    Args:
        rates_mbps: ``[S]`` capacity per step, Mbit/s (``>= 0``).
        step_seconds: duration of a step; ``step_seconds * 1000`` must be a whole number of ms.

    Returns:
        ``[n]`` int64 times in ms.

    Raises:
        ValueError: if the rates are negative or carry no packet, or the step is not whole ms.
    """
    rates = torch.as_tensor(rates_mbps, dtype=torch.float64)
    step_ms = round(step_seconds * 1000.0)
    if rates.ndim != 1 or step_ms < 1 or abs(step_ms - step_seconds * 1000.0) > 1e-9:
        raise ValueError("timestamps_from_rates needs [S] rates and a step of whole milliseconds")
    if bool((rates < 0).any()) or not bool(torch.isfinite(rates).all()):
        raise ValueError("capacity rates must be finite and >= 0")
    bytes_per_ms = (rates * (1e6 / 8 / 1000.0)).repeat_interleave(step_ms)
    carried = torch.cumsum(bytes_per_ms, 0)  # bytes carried by the end of each millisecond
    packets = int(carried[-1].item() // MAHIMAHI_PACKET_BYTES)
    if packets == 0:
        raise ValueError("the capacity carries less than one 1,500-byte packet")
    targets = torch.arange(1, packets + 1, dtype=torch.float64) * MAHIMAHI_PACKET_BYTES
    # Millisecond m (0-based) ends at time m + 1; a relative tolerance absorbs summation error.
    index = torch.searchsorted(carried, targets * (1 - 1e-12))
    return index.to(torch.int64) + 1


def capacity_trace(model: CapacityModel, key: int, seconds: float, step_seconds: float = 0.1) -> torch.Tensor:
    """Mahimahi times of ``seconds`` of a capacity model's episode with key ``key``.

    Returns:
        ``[n]`` int64 times in ms (see :func:`timestamps_from_rates`).

    Raises:
        ValueError: for ``seconds`` outside (0, :data:`MAX_EXAMPLE_SECONDS`] or a key outside
            [0, :data:`MAX_KEY`].
    """
    _check_example(seconds, key)
    steps = round(seconds / step_seconds)
    if steps < 1:
        raise ValueError(f"a trace needs at least one step, got {seconds} s")
    rates = model.rates_mbps(torch.tensor([int(key)], dtype=torch.int64), steps, step_seconds)[0]
    return timestamps_from_rates(rates, step_seconds)


#: The example traces :func:`write_example_traces` writes: file name -> Markov capacity parameters.
EXAMPLE_TRACES: dict[str, dict[str, object]] = {
    "markov-robot-uplink.mahi": {"levels": (2.0, 5.0, 10.0, 20.0, 40.0), "stay": 0.95, "sigma": 0.15},
    "markov-cellular-uplink.mahi": {"levels": (2.0, 4.0, 8.0), "stay": 0.95, "sigma": 0.25},
}


def write_example_traces(out_dir: str | Path, *, seconds: float = 60.0, key: int = 0) -> list[Path]:
    """Write the :data:`EXAMPLE_TRACES` (generated by the Markov model, not measured) to ``out_dir``.

    Args:
        out_dir: destination directory (created if needed).
        seconds: length of each trace before it loops.
        key: the key of the generated episode (the same key gives the same files).

    Returns:
        The paths written.

    Raises:
        ValueError: for ``seconds`` outside (0, :data:`MAX_EXAMPLE_SECONDS`] or a key outside
            [0, :data:`MAX_KEY`], before anything is written.
    """
    from offbench.envs.links.capacity import MarkovCapacity

    _check_example(seconds, key)
    out = Path(out_dir)
    written = []
    for name, params in EXAMPLE_TRACES.items():
        model = MarkovCapacity(**params)  # type: ignore[arg-type]
        written.append(write_mahimahi(out / name, capacity_trace(model, key, seconds)))
    return written


def _check_example(seconds: float, key: int) -> None:
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not 0 < seconds <= MAX_EXAMPLE_SECONDS:
        raise ValueError(
            f"seconds must be a number in (0, {MAX_EXAMPLE_SECONDS:g}] (an example trace loops, so an hour is "
            f"plenty), got {seconds!r}"
        )
    if isinstance(key, bool) or not isinstance(key, int) or not 0 <= key <= MAX_KEY:
        raise ValueError(f"key must be an integer in [0, 2**63 - 1] (link keys are int64), got {key!r}")
