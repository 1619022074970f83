"""Speed benchmarks of offbench on this machine; prints the figures the README reports.

    python benchmarks/bench_speed.py            # all three figures
    python benchmarks/bench_speed.py --only env # one of: env, oracle, cli

1. Faces env steps per second with a random policy at ``num_envs`` 4096, through TorchRL (target
   >= 1,000,000; the published env does about 21,800 stepping only, 3,300 with resets), with the
   paper's instant link and with a delayed link (delays of 1-5 steps, 2% losses; links.py).
2. The exact oracle on the whole evaluation protocol (2,000 episodes, T = 80; target <= 10 s), both
   as the bare dynamic program and as a policy through the collector; and with the delayed link
   (target <= 30 s).
3. The CLI: every baseline plus the oracle on Faces-v0, full protocol (target <= 60 s).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from functools import partial

import torch

from links import DelayedLink
from timing import best_of, collect_once


def bench_env(num_envs: int, steps: int, repeats: int, delayed: bool = True) -> None:
    import offbench
    from offbench.baselines.heuristics import RandomPolicy
    from offbench.envs.offload import OffloadEnv

    cases = []
    for env_id in ("Faces-v0", "Faces-Staged-v0"):
        env = offbench.make_env(env_id, num_envs=num_envs, seed=0, split="train")
        cases.append((env_id, env))
        if delayed:
            link = DelayedLink()
            slow = OffloadEnv(env.bank, num_envs=num_envs, protocol=env.protocol, link=link, seed=0)
            cases.append((f"{env_id} + {link.label()}", slow))
    for env_id, env in cases:
        policy = RandomPolicy(env, seed=0)
        env.rollout(env.horizon, policy, break_when_any_done=False)  # warm-up
        seconds = best_of(partial(env.rollout, steps, policy, break_when_any_done=False), repeats)
        print(f"{env_id}: env.rollout, random policy, num_envs={num_envs}: "
              f"{steps * num_envs / seconds:,.0f} steps/s (resets included: {steps // env.horizon}+ per env)")
        frames = num_envs * steps
        seconds = best_of(partial(collect_once, env, policy, frames), repeats)
        print(f"{env_id}: Collector, random policy, num_envs={num_envs}: {frames / seconds:,.0f} steps/s")


def bench_oracle(repeats: int) -> None:
    import offbench
    from offbench.baselines.oracle_dp import solve_oracle
    from offbench.envs.offload import OffloadEnv
    from offbench.evaluation import EvalProtocol, derive_seed

    protocol = EvalProtocol()
    for env_id in ("Faces-v0", "Faces-Staged-v0"):
        env = offbench.make_env(env_id, num_envs=protocol.episodes_per_trial, split="test", privileged=True)
        rows, _, budgets = protocol.trial_schedule(env.horizon)
        rows, budgets = rows.repeat(protocol.trials), budgets.repeat(protocol.trials)
        bank = env.bank
        solve = partial(
            solve_oracle, bank.label[rows], bank.robot_pred[rows], bank.robot_conf[rows], bank.cloud_pred[rows],
            bank.cloud_conf[rows], budgets, reward=env.reward_model, num_classes=bank.num_classes,
            protocol=env.protocol,
        )
        seconds = best_of(solve, repeats)
        print(f"{env_id}: solve_oracle on {rows.numel()} episodes (T={env.horizon}): {seconds:.2f} s")
        seconds = best_of(partial(evaluate_oracle, env, protocol), repeats)
        print(f"{env_id}: oracle policy through the collector, {rows.numel()} episodes: {seconds:.2f} s")

        # The delayed link, with one link per (trace, trial) as an evaluation draws them.
        link = DelayedLink()
        trials = torch.arange(protocol.trials).repeat_interleave(protocol.episodes_per_trial)
        keys = torch.tensor([derive_seed("link", int(bank.trace_ids[r]), int(k)) for r, k in zip(rows, trials)])
        plan = link.plan(keys, torch.zeros(rows.numel(), env.horizon, dtype=torch.float64))
        seconds = best_of(partial(solve, link=plan), repeats)
        print(f"{env_id} + {link.label()}: solve_oracle on {rows.numel()} episodes, "
              f"one link per trace and trial: {seconds:.2f} s (target <= 30 s)")
        slow = OffloadEnv(bank, num_envs=protocol.episodes_per_trial, protocol=env.protocol, link=link, privileged=True)
        seconds = best_of(partial(evaluate_oracle, slow, protocol), repeats)
        print(f"{env_id} + {link.label()}: oracle policy through the collector, {rows.numel()} episodes "
              f"(one link per trace): {seconds:.2f} s")


def evaluate_oracle(env, protocol) -> None:
    """The oracle policy on ``env`` through the evaluation protocol (a new policy each time)."""
    from offbench.baselines.oracle import OraclePolicy
    from offbench.evaluation import evaluate_policy

    evaluate_policy(env, OraclePolicy(env), protocol)


def bench_cli() -> None:
    algos = "random,all-robot,all-cloud,threshold,percentile,budget-aware,oracle"
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "offbench.cli", "run", "--env", "Faces-v0", "--algo", algos,
               "--seeds", "0", "--out", out, "--quiet"]
        tic = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env={**os.environ})
        seconds = time.perf_counter() - tic
    print(f"CLI: offbench run --env Faces-v0 --algo {algos} --seeds 0 (full protocol): {seconds:.1f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", choices=["env", "oracle", "cli"])
    parser.add_argument("--num-envs", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's; offbench runs cells on 1)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores")
    if args.only in (None, "env"):
        bench_env(args.num_envs, args.steps, args.repeats)
    if args.only in (None, "oracle"):
        bench_oracle(args.repeats)
    if args.only in (None, "cli"):
        bench_cli()


if __name__ == "__main__":
    main()
