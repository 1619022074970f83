"""Write example Mahimahi uplink traces generated from offbench's Markov capacity model.

    python benchmarks/make_link_traces.py --out traces/ [--seconds 60] [--key 0]

These are synthetic (no real traces ship with offbench: no registry package holds any). Use one
as ``network={name="trace", path="traces/markov-robot-uplink.mahi"}``.
"""

from __future__ import annotations

import argparse

from offbench.envs.links.mahimahi import EXAMPLE_TRACES, read_mahimahi, write_example_traces


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="directory to write the traces to")
    parser.add_argument("--seconds", type=float, default=60.0, help="length of each trace before it loops")
    parser.add_argument("--key", type=int, default=0, help="key of the generated episode")
    args = parser.parse_args()
    for path in write_example_traces(args.out, seconds=args.seconds, key=args.key):
        times = read_mahimahi(path)
        mean = times.numel() * 1500 * 8 / 1e6 / (int(times[-1]) / 1000)
        print(f"{path}: {times.numel()} opportunities, period {int(times[-1])} ms, mean {mean:.1f} Mbit/s "
              f"(Markov {EXAMPLE_TRACES[path.name]})")


if __name__ == "__main__":
    main()
