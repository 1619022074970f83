"""Link statistics and speed; prints the figures docs/network.md reports.

    python benchmarks/bench_links.py                 # everything
    python benchmarks/bench_links.py --only stream   # one of: stream, loss, speed

1. What the ``stream`` policy (send whenever the link is free) receives when a VLP-16 sends a
   426 KB scan every 100 ms, over every preset and model: answers per second, payload goodput,
   wire rate, delay, losses; against the paper's WiFi measurement (16.4 Mbit/s, 3.92 Hz).
2. Gilbert-Elliott: empirical bad share and loss rate against the formulas.
3. Plan speed: milliseconds per ``plan`` of the evaluation protocol's size (2,000 episodes, T = 80)
   and of a training batch (4,096 episodes), against the instant link and a plain tensor
   operation of the same size measured in the same run.
"""

from __future__ import annotations

import argparse
from functools import partial

import torch

from offbench.envs.links import make_link, mathis_throughput_mbps, stream_figures
from offbench.envs.links.interface import InstantLink
from offbench.threads import torch_threads
from timing import best_of, load_average

SCAN_BYTES = 426_000.0
MODELS = {
    "wifi": "wifi",
    "cellular": "cellular",
    "markov (defaults)": "markov",
    "constant 20 Mbit/s": "constant",
    "shared (defaults)": "shared",
}


def bench_stream(episodes: int, seconds: float) -> None:
    steps = round(seconds / 0.1)
    keys = torch.arange(episodes, dtype=torch.int64)
    payload = torch.full((steps,), SCAN_BYTES, dtype=torch.float64)
    print(f"stream policy, {SCAN_BYTES / 1e3:.0f} KB every 0.1 s, {episodes} episodes x {seconds:g} s "
          "(mean +- std over episodes)")
    print("| link | answers/s | goodput Mbit/s | wire Mbit/s | delay steps | lost |")
    print("| --- | --- | --- | --- | --- | --- |")
    print("| paper, WiFi (measured) | 3.92 | - | 16.4 | - | - |")
    for label, spec in MODELS.items():
        s = stream_figures(make_link(spec), keys, payload).summary()
        print(f"| {label} | {s['hz']:.2f} +- {s['hz_std']:.2f} | {s['goodput_mbps']:.2f} +- {s['goodput_mbps_std']:.2f} "
              f"| {s['wire_mbps']:.2f} +- {s['wire_mbps_std']:.2f} | {s['delay_steps']:.2f} | {s['lost_share']:.3f} |")
    # Mathis: one TCP flow with 1460-byte segments could fill the WiFi levels at these loss rates.
    for rtt, loss in ((0.01, 1e-4), (0.06, 1e-3)):
        print(f"Mathis bound, MSS 1460 B, RTT {rtt * 1e3:.0f} ms, packet loss {loss:g}: "
              f"{mathis_throughput_mbps(1460, rtt, loss):.1f} Mbit/s")


def bench_loss(episodes: int, steps: int) -> None:
    keys = torch.arange(episodes, dtype=torch.int64)
    for spec in ("cellular", {"name": "constant", "loss": "gilbert-elliott"}):
        link = make_link(spec)
        lost, bad = link.loss.lost(keys, steps)
        print(f"{link.name}: Gilbert-Elliott {link.loss.describe()['params']}: bad share "
              f"{float(bad.double().mean()):.4f} (formula p/(p+r) = {link.loss.stationary_bad:.4f}), loss "
              f"{float(lost.double().mean()):.4f} (formula {link.loss.mean_loss:.4f}); {episodes} x {steps} steps")


def _best_ms(fn, repeats: int) -> float:
    return best_of(fn, repeats) * 1e3


def _reference(episodes: int) -> torch.Tensor:
    return torch.rand(episodes, 160, dtype=torch.float64).exp()


def bench_speed(repeats: int) -> None:
    for episodes in (2000, 4096):
        keys = torch.arange(episodes, dtype=torch.int64)
        payload = torch.full((episodes, 80), SCAN_BYTES, dtype=torch.float64)
        instant = _best_ms(partial(InstantLink(0.1).plan, keys, payload), repeats)
        # A reference of pure tensor work of the same size, to compare runs on a loaded machine.
        reference = _best_ms(partial(_reference, episodes), repeats)
        print(f"plan of {episodes} episodes x 80 steps: (torch.rand + exp of [{episodes}, 160]: {reference:.2f} ms), "
              f"instant {instant:.2f} ms", end="")
        for spec in ("constant", "markov", "wifi", "cellular"):
            print(f", {spec} {_best_ms(partial(make_link(spec).plan, keys, payload), repeats):.1f} ms", end="")
        print()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("stream", "loss", "speed"))
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seconds", type=float, default=60.0, help="length of each stream episode")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(load_average())
    with torch_threads():
        if args.only in (None, "stream"):
            bench_stream(args.episodes, args.seconds)
        if args.only in (None, "loss"):
            bench_loss(args.episodes, 1000)
        if args.only in (None, "speed"):
            bench_speed(args.repeats)
    print(load_average())


if __name__ == "__main__":
    main()
