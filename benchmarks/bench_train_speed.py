"""Training throughput of every learner, per env, on one torch thread; optionally against a baseline.

    python benchmarks/bench_train_speed.py                            # every learner, both Faces envs
    python benchmarks/bench_train_speed.py --baseline 4392c09         # before / after, same session
    python benchmarks/bench_train_speed.py --algos dqn --envs Faces-v0 --frames 1000000

Each measurement trains one learner with its default config for ``--frames`` frames through the
real pipeline (``run_cell``: one torch thread, seed 0) on a one-episode evaluation protocol, in a
fresh process. Two figures come out of it:

* frames per second of wall time over the whole training loop (collection, advantages, updates,
  logging), the figure a user sees; on a shared machine it falls with the load;
* frames per CPU second of that loop (the process's CPU time), which is what one core delivers
  and hardly depends on how many other processes share the machine.

With ``--baseline REV`` the learners of git revision ``REV`` (laid out as the ``offbench`` package
from ``git archive``) are measured too, alternating with the current code learner by learner, so
that both see the same load. The load average is printed with every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from timing import load_average

DEFAULT_ENVS = ("Faces-v0", "Faces-Staged-v0")
REPO = Path(__file__).resolve().parents[1]
#: Where each subpackage of ``offbench`` lives in the repository (pyproject.toml's package-dir).
PACKAGE_DIRS = {"offbench": "offbench", "envs": "offbench/envs", "algorithms": "offbench/algorithms",
                "baselines": "offbench/baselines"}


def measure_here(algo: str, env_id: str, frames: int, seed: int) -> dict[str, float]:
    """Train one learner in this process; returns frames, wall and CPU seconds of training.

    CPU time is taken around the entry's own ``train`` (a renamed copy of the entry, registered in
    this process), so it works for any version of the learners.
    """
    from offbench.evaluation import EvalProtocol
    from offbench.pipeline import Cell, run_cell
    from offbench.registry import algo_registry, register_algorithm

    entry = algo_registry.get(algo)
    cpu: dict[str, float] = {}

    def timed_train(ctx, policy, run_dir):
        start = time.process_time()
        summary = entry.train(ctx, policy, run_dir)
        cpu["seconds"] = time.process_time() - start
        return summary

    timed = register_algorithm(replace(entry, id=f"{algo}-timed", train=timed_train))
    cell = Cell(
        env_id,
        timed.id,
        seed=seed,
        algo_options={"frames": frames, "time_limit": None},
        protocol=EvalProtocol(num_traces=1, budget_fracs=(1.0,), trials=1),
    )
    with tempfile.TemporaryDirectory(prefix="bench-train-") as out:
        outcome = run_cell(cell, out, resume=False)
        if outcome.status != "ok":
            raise RuntimeError(f"{algo} on {env_id} failed: {outcome.error}")
        train = json.loads((outcome.run_dir / "run.json").read_text())["train"]
    return {
        "frames": train["frames"],
        "seconds": train["seconds"],
        "frames_per_s": train["frames"] / train["seconds"],
        "frames_per_cpu_s": train["frames"] / cpu["seconds"],
        "load": os.getloadavg()[0],
    }


def measure_in_child(algo: str, env_id: str, frames: int, seed: int, package_root: Path | None) -> dict[str, float]:
    """:func:`measure_here` in a fresh process, on the code under ``package_root`` (None: this one)."""
    env = dict(os.environ)
    if package_root is not None:
        env["PYTHONPATH"] = str(package_root)
    command = [sys.executable, str(Path(__file__).resolve()), "--child", algo, env_id, str(frames), str(seed)]
    # Run from a neutral directory so that the current directory cannot shadow either version.
    with tempfile.TemporaryDirectory(prefix="bench-train-cwd-") as cwd:
        result = subprocess.run(command, env=env, cwd=cwd, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"{algo} on {env_id} failed:\n{result.stderr[-2000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def baseline_package(rev: str, root: Path) -> Path:
    """Lay out revision ``rev`` of this repository as an importable ``offbench`` package under root."""
    archive = root / "source.tar"
    subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", "-o", str(archive), rev], check=True)
    source = root / "source"
    with tarfile.open(archive) as tar:
        tar.extractall(source, filter="data")
    package = root / "package"
    for folder, target in PACKAGE_DIRS.items():
        (package / target).parent.mkdir(parents=True, exist_ok=True)
        (source / folder).rename(package / target)
    return package


def learners() -> list[str]:
    """Ids of every registered learning algorithm."""
    from offbench.registry import algo_registry

    return [entry.id for entry in algo_registry.entries() if entry.learns]


def _figure(value: float | None) -> str:
    return "-" if value is None else f"{value:,.0f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", help="comma-separated learner ids (default: every registered learner)")
    parser.add_argument("--envs", default=",".join(DEFAULT_ENVS))
    parser.add_argument("--frames", type=int, default=500_000, help="training frames per measurement")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--baseline", help="git revision whose learners are measured beside the current ones")
    parser.add_argument("--baseline-frames", type=int, help="frames for the baseline (default: --frames)")
    parser.add_argument("--json", help="write the figures to this file")
    parser.add_argument("--child", nargs=4, metavar=("ALGO", "ENV", "FRAMES", "SEED"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        algo, env_id, frames, seed = args.child
        print(json.dumps(measure_here(algo, env_id, int(frames), int(seed))))
        return

    algos = args.algos.split(",") if args.algos else learners()
    envs = args.envs.split(",")
    print(f"command: {' '.join(['python', *sys.argv])}")
    print(f"before: {load_average()}", flush=True)
    figures: dict[str, dict[str, dict[str, float]]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-train-baseline-") as root:
        package = baseline_package(args.baseline, Path(root)) if args.baseline else None
        for algo in algos:
            for env_id in envs:
                key = f"{algo}|{env_id}"
                figures[key] = {}
                versions = [("before", package, args.baseline_frames or args.frames)] if package else []
                versions.append(("after", None, args.frames))
                for label, root_dir, frames in versions:
                    result = measure_in_child(algo, env_id, frames, args.seed, root_dir)
                    figures[key][label] = result
                    print(f"{label:>6} {algo} {env_id}: {result['frames_per_s']:,.0f} frames/s, "
                          f"{result['frames_per_cpu_s']:,.0f} per CPU s ({result['frames']:,} frames in "
                          f"{result['seconds']:.1f} s, load {result['load']:.2f})", flush=True)
    print(f"after: {load_average()}")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")

    if args.baseline:
        print(f"\nbefore = {args.baseline}, after = the working tree; frames/s (wall) and frames per CPU second")
        print("\n| learner | env | before frames/s | after frames/s | before per CPU s | after per CPU s | "
              "speed-up (CPU) | load |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    else:
        print("\n| learner | env | frames/s | frames per CPU s | frames | train s | load |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
    for key, results in figures.items():
        algo, env_id = key.split("|")
        after = results["after"]
        if args.baseline:
            before = results["before"]
            print(f"| {algo} | {env_id} | {_figure(before['frames_per_s'])} | {_figure(after['frames_per_s'])} | "
                  f"{_figure(before['frames_per_cpu_s'])} | {_figure(after['frames_per_cpu_s'])} | "
                  f"{after['frames_per_cpu_s'] / before['frames_per_cpu_s']:.1f}x | "
                  f"{before['load']:.1f} / {after['load']:.1f} |")
        else:
            print(f"| {algo} | {env_id} | {_figure(after['frames_per_s'])} | {_figure(after['frames_per_cpu_s'])} | "
                  f"{after['frames']:,} | {after['seconds']:.1f} | {after['load']:.1f} |")


if __name__ == "__main__":
    main()
