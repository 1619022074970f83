"""Speed of the Gymnasium envs against the TorchRL env underneath, measured in the same run.

    python benchmarks/bench_gym.py                     # Faces-v0, num_envs 4096
    python benchmarks/bench_gym.py --env Faces-Staged-v0 --num-envs 1024

Prints env steps per second (best of ``--repeats``) of:

1. the single Gymnasium env (``gymnasium.make``, with Gymnasium's checker and order wrappers) under
   a random masked policy (``action_space.sample(mask=info["action_mask"])``), against the
   TorchRL env with ``num_envs=1`` under offbench's random policy (``env.rollout``);
2. the vector env (``gymnasium.make_vec``, one batched core, NextStep autoreset) under a random
   masked policy in NumPy, against the TorchRL env with the same ``num_envs`` (``env.rollout``,
   resets included) and against a plain loop of TorchRL's ``step_and_maybe_reset``.

Every loop includes its policy and its resets. The machine's load average is printed before and
after, as the figures move with it.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import gymnasium
import numpy as np
import torch

import offbench
import offbench.gym  # noqa: F401  (registers offbench/<id>)
from offbench.baselines.heuristics import RandomPolicy
from offbench.threads import torch_threads
from timing import best_of, load_average


def best_rate(run: Callable[[], int], steps: int, repeats: int) -> float:
    """Best env steps/s over ``repeats`` runs of ``run``, each of which takes ``steps`` env steps."""
    return steps / best_of(run, repeats)


def single_gym(env_id: str, steps: int) -> Callable[[], int]:
    env = gymnasium.make(f"offbench/{env_id}", split="train")
    env.action_space.seed(0)
    env.reset(seed=0)

    def run() -> int:
        _, info = env.reset()
        for _ in range(steps):
            _, _, terminated, truncated, info = env.step(env.action_space.sample(mask=info["action_mask"]))
            if terminated or truncated:
                _, info = env.reset()
        return steps

    return run


def torchrl_rollout(env_id: str, num_envs: int, steps: int) -> Callable[[], int]:
    env = offbench.make_env(env_id, num_envs=num_envs, seed=0, split="train")
    policy = RandomPolicy(env, seed=0)
    env.rollout(env.horizon, policy, break_when_any_done=False)  # warm-up

    def run() -> int:
        env.rollout(steps, policy, break_when_any_done=False)
        return steps * num_envs

    return run


def torchrl_loop(env_id: str, num_envs: int, steps: int) -> Callable[[], int]:
    env = offbench.make_env(env_id, num_envs=num_envs, seed=0, split="train")
    policy = RandomPolicy(env, seed=0)

    def run() -> int:
        root = env.reset()
        for _ in range(steps):
            _, root = env.step_and_maybe_reset(policy(root))
        return steps * num_envs

    return run


def vector_gym(env_id: str, num_envs: int, steps: int) -> Callable[[], int]:
    envs = gymnasium.make_vec(f"offbench/{env_id}", num_envs=num_envs, split="train")
    rng = np.random.default_rng(0)
    envs.reset(seed=0)

    def run() -> int:
        _, info = envs.reset()
        for _ in range(steps):
            # Uniform over each sub-env's valid actions.
            actions = (rng.random(info["action_mask"].shape) * info["action_mask"]).argmax(1)
            _, _, _, _, info = envs.step(actions)
        return steps * num_envs

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Faces-v0")
    parser.add_argument("--num-envs", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=400, help="batched steps per vector run")
    parser.add_argument("--single-steps", type=int, default=4000, help="steps per single-env run")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    with torch_threads() as threads:
        print(f"torch {torch.__version__}, gymnasium {gymnasium.__version__}, {threads} torch thread(s), "
              f"{load_average()}")
        single, batched = args.single_steps, args.steps * args.num_envs
        rows = [
            ("Gymnasium env (gymnasium.make), masked random", 1,
             best_rate(single_gym(args.env, args.single_steps), single, args.repeats)),
            ("TorchRL env, env.rollout, random policy", 1,
             best_rate(torchrl_rollout(args.env, 1, args.single_steps), single, args.repeats)),
            ("Gymnasium vector env (gymnasium.make_vec), masked random", args.num_envs,
             best_rate(vector_gym(args.env, args.num_envs, args.steps), batched, args.repeats)),
            ("TorchRL env, env.rollout, random policy", args.num_envs,
             best_rate(torchrl_rollout(args.env, args.num_envs, args.steps), batched, args.repeats)),
            ("TorchRL env, step_and_maybe_reset loop, random policy", args.num_envs,
             best_rate(torchrl_loop(args.env, args.num_envs, args.steps), batched, args.repeats)),
        ]
        print(f"{args.env}, best of {args.repeats}, resets included:")
        for what, num_envs, rate in rows:
            print(f"  {what}, num_envs={num_envs}: {rate:,.0f} steps/s")
        print(f"after: {load_average()}")


if __name__ == "__main__":
    main()
