"""Overhead of the Ray executor: a 20-cell baseline grid through a local Ray and with --workers 2.

    python benchmarks/bench_ray.py [--out DIR]

Runs the same grid (the five deterministic and stochastic baselines x 2 envs x 2 seeds on a small
protocol, plus the references) twice from scratch, with ``--workers 2`` and with ``--executor ray
--workers 2``, prints both wall times and checks that the episodes tables are identical.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

GRID = ["run", "--env", "Faces-v0,Faces-Staged-v0", "--algo", "random,all-cloud,threshold,percentile,budget-aware",
        "--seeds", "0,1", "--num-traces", "20", "--trials", "2", "--quiet"]


def _table(out: Path) -> pd.DataFrame:
    frame = pd.concat(pd.read_parquet(p) for p in sorted(out.glob("*/episodes.parquet")))
    return frame.sort_values(["env_id", "algo", "seed", "episode"]).reset_index(drop=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", help="where to keep the two results directories (default: a temp dir)")
    args = parser.parse_args()
    root = Path(args.out or tempfile.mkdtemp(prefix="offbench-ray-"))
    times = {}
    for name, extra in (("workers", ["--workers", "2"]), ("ray", ["--executor", "ray", "--workers", "2"])):
        out = root / name
        shutil.rmtree(out, ignore_errors=True)
        tic = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "offbench.cli", *GRID, *extra, "--out", str(out)],
                              capture_output=True, text=True)
        times[name] = time.perf_counter() - tic
        if done.returncode != 0:
            sys.exit(f"{name} run failed: {done.stderr.strip()[-500:]}")
    cells = len(list((root / "ray").glob("*/run.json")))
    same = _table(root / "workers").equals(_table(root / "ray"))
    print(f"{cells} cells; load average before: {os.getloadavg()[0]:.1f}")
    print(f"--workers 2:               {times['workers']:.1f} s")
    print(f"--executor ray --workers 2: {times['ray']:.1f} s (overhead {times['ray'] - times['workers']:+.1f} s)")
    print("episodes tables identical" if same else "episodes tables DIFFER")


if __name__ == "__main__":
    main()
