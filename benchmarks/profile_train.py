"""Profile one learner's training loop and print where the time goes.

    python benchmarks/profile_train.py a2c-lstm --frames 800000                 # sampling (py-spy)
    python benchmarks/profile_train.py ppo-lstm --env Faces-Staged-v0 --frames 300000
    python benchmarks/profile_train.py dqn --cprofile --sort tottime --top 40     # deterministic

Trains through the real pipeline (``run_cell``, one torch thread) on a one-episode evaluation
protocol, so nearly all of the profile is training: collection, advantages, updates and logging.

The default is a sampling profile with py-spy (``pip install offbench[profile]``): a child process
trains while py-spy samples its stacks 200 times a second, and the report gives, per function,
the share of the training loop's samples in which it is on the stack (inclusive) and on top
(self). Sampling costs the profiled code nothing, so the shares are those of an unprofiled run.
``--cprofile`` instead instruments every Python call; it also lists call counts, but it charges
each call a fixed overhead, which inflates code that makes many small Python calls (tensordict
and TorchRL module plumbing) against code that spends its time inside a few torch kernels.
"""

from __future__ import annotations

import argparse
import collections
import cProfile
import os
import pstats
import shutil
import subprocess
import sys
import tempfile
import time

from timing import load_average


def train_function(algo: str) -> str:
    """The name of ``algo``'s training function (its registry entry's ``train``): the frame whose
    samples make up "the training loop"; the whole cell for an entry that does not train."""
    from offbench.registry import algo_registry

    train = getattr(algo_registry.get(algo), "train", None)
    return getattr(train, "__name__", None) or "_run_cell"


def make_cell(algo: str, env: str, frames: int, options: list[str]):
    import tomllib

    from offbench.evaluation import EvalProtocol
    from offbench.pipeline import Cell

    algo_options = {"frames": frames, "time_limit": None}
    for item in options:
        key, value = item.split("=", 1)
        algo_options[key] = tomllib.loads(f"v = {value}")["v"]
    return Cell(env, algo, seed=0, algo_options=algo_options,
                protocol=EvalProtocol(num_traces=1, budget_fracs=(1.0,), trials=1))


def train(algo: str, env: str, frames: int, options: list[str], out: str) -> None:
    """Train one cell into ``out`` (the child process of a sampling profile)."""
    from offbench.pipeline import run_cell

    outcome = run_cell(make_cell(algo, env, frames, options), out, resume=False)
    if outcome.status != "ok":
        raise SystemExit(outcome.error)


def frame_name(frame: str) -> str:
    """``function (path/file.py:line)`` -> ``function file.py:line``."""
    name, _, where = frame.partition(" (")
    return f"{name} {where.rstrip(')').rsplit('/', 1)[-1]}".strip()


def summarize(raw: str, within: str, top: int) -> str:
    """Inclusive and self shares of the samples whose stack contains ``within``."""
    total = 0
    inclusive: collections.Counter[str] = collections.Counter()
    own: collections.Counter[str] = collections.Counter()
    with open(raw) as handle:
        for line in handle:
            stack, _, count = line.rstrip("\n").rpartition(" ")
            frames = stack.split(";")
            if not any(f.startswith(within + " ") for f in frames):
                continue
            n = int(count)
            total += n
            for name in {frame_name(f) for f in frames}:
                inclusive[name] += n
            own[frame_name(frames[-1])] += n
    if not total:
        raise SystemExit(f"py-spy recorded no sample inside {within}")
    lines = [f"{total} samples inside {within}", "", "inclusive (on the stack):"]
    lines += [f"{100 * n / total:5.1f}%  {name}" for name, n in inclusive.most_common(top)]
    lines += ["", "self (on top of the stack):"]
    lines += [f"{100 * n / total:5.1f}%  {name}" for name, n in own.most_common(top)]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("algo")
    parser.add_argument("--env", default="Faces-v0")
    parser.add_argument("--frames", type=int, default=200_000)
    parser.add_argument("--cprofile", action="store_true", help="instrument every call instead of sampling")
    parser.add_argument("--sort", default="cumulative", choices=["cumulative", "tottime"], help="with --cprofile")
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--rate", type=int, default=200, help="py-spy samples per second")
    parser.add_argument("--option", action="append", default=[], help="KEY=VALUE (TOML value) for the learner")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.child:
        train(args.algo, args.env, args.frames, args.option, args.child)
        return
    print(f"before: {load_average()}")
    with tempfile.TemporaryDirectory(prefix="profile-train-") as out:
        if args.cprofile:
            from offbench.pipeline import run_cell

            # CPU time, not wall time: the machine is shared, and waiting for a core is not our cost.
            profiler = cProfile.Profile(time.process_time)
            profiler.enable()
            outcome = run_cell(make_cell(args.algo, args.env, args.frames, args.option), out, resume=False)
            profiler.disable()
            if outcome.status != "ok":
                raise SystemExit(outcome.error)
            print(f"after: {load_average()}")
            pstats.Stats(profiler).strip_dirs().sort_stats(args.sort).print_stats(args.top)
            return
        spy = shutil.which("py-spy")
        if spy is None:
            raise SystemExit("py-spy is not installed: pip install 'offbench[profile]', or use --cprofile")
        raw = os.path.join(out, "stacks.txt")
        child = [sys.executable, os.path.abspath(__file__), args.algo, "--env", args.env, "--frames", str(args.frames),
                 "--child", os.path.join(out, "run")]
        for item in args.option:
            child += ["--option", item]
        subprocess.run([spy, "record", "--rate", str(args.rate), "--format", "raw", "--output", raw, "--", *child],
                       check=True, stdout=subprocess.DEVNULL)
        print(f"after: {load_average()}")
        within = train_function(args.algo)
        print(summarize(raw, within, args.top))


if __name__ == "__main__":
    main()
