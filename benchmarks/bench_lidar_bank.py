"""Build time of the LIDAR banks, cold and cached, and what they hold; prints docs/lidar.md's figures.

    python benchmarks/bench_lidar_bank.py [--cache DIR] [--workers N]

1. Cold: the default config's 40 drives of 440 scans simulated, featurised, the two models fitted
   and the banks cut, into an empty cache directory (a fresh temporary one unless ``--cache``
   names one). Target: at most 2 minutes on 2 cores.
2. Cached: the same call in a new process (reads the banks from disk), and ``make_env("Lidar-v0")``
   there.
3. The banks: class shares, robot and cloud accuracy and confidence, payload per split.

Wall time, this process's CPU time and its children's (the simulation workers) are printed with
the load average: the machine is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

from timing import load_average

_CACHED = """
import time
tic = time.perf_counter()
from offbench.envs.lidar.banks import build_lidar_banks
imported = time.perf_counter() - tic
tic = time.perf_counter()
build_lidar_banks()
banks = time.perf_counter() - tic
import offbench
tic = time.perf_counter()
offbench.make_env("Lidar-v0", num_envs=4096, split="train")
env = time.perf_counter() - tic
print(f"{imported:.2f} {banks:.2f} {env:.2f}")
"""


def cpu_seconds() -> tuple[float, float]:
    """User + system CPU seconds of this process and of its finished children."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", help="cache directory to build into (default: a fresh temporary one)")
    parser.add_argument("--workers", type=int, default=None, help="simulation processes (default: up to 2)")
    args = parser.parse_args()
    cache = args.cache or tempfile.mkdtemp(prefix="offbench-lidar-cache-")
    os.environ["OFFBENCH_CACHE_DIR"] = cache

    from offbench.envs.lidar.banks import LidarDataConfig, build_lidar_banks, build_scan_table

    cfg = LidarDataConfig()
    drives = cfg.drive_set()
    print(load_average())
    print(f"cache: {cache}; {sum(drives.drives.values())} drives x {drives.steps} scans")
    cpu0 = cpu_seconds()
    tic = time.perf_counter()
    table, _ = build_scan_table(cfg, workers=args.workers)  # simulates, then caches the table
    scans_s = time.perf_counter() - tic
    tic = time.perf_counter()
    banks = build_lidar_banks(cfg)  # reads that table, fits the models, cuts and caches the banks
    models_s = time.perf_counter() - tic
    cpu1 = cpu_seconds()
    print(f"cold: {scans_s + models_s:.1f} s wall (simulation and features {scans_s:.1f} s, models and banks "
          f"{models_s:.1f} s); cpu {cpu1[0] - cpu0[0]:.1f} s here + {cpu1[1] - cpu0[1]:.1f} s in workers; "
          f"{len(table):,} scans = {(scans_s) / len(table) * 1e3:.2f} ms/scan wall")
    print(load_average())

    out = subprocess.run([sys.executable, "-c", _CACHED], capture_output=True, text=True, check=True)
    imported, cached, env = (float(x) for x in out.stdout.split())
    print(f"cached, new process: import {imported:.2f} s, banks from disk {cached:.2f} s, "
          f"make_env('Lidar-v0', num_envs=4096) {env:.2f} s")

    print(json.dumps(banks.summary["splits"], indent=1))
    print(load_average())


if __name__ == "__main__":
    main()
