"""The fast regression benchmarks (CI runs them after the tests): speed as ratios to references.

    python -m pytest benchmarks/regression/test_speed.py --benchmark-json=.benchmarks/fast.json
    python -m benchmarks.regression.compare .benchmarks/fast.json

* ``env_speed[<env>]``: env steps/s of every registered scenario (random valid actions,
  ``num_envs`` 4096, ``env.rollout`` over two horizons so resets are included), divided by the
  steps/s of :class:`~.reference.EnvStepReference`. Higher is better.
* ``oracle_time[<env>]``: :func:`~offbench.baselines.oracle_dp.solve_oracle` on the whole
  evaluation protocol (2,000 episodes), divided by the time of
  :class:`~.reference.BackwardInductionReference`. Lower is better.
* ``env_speed[Lidar-Fleet-v0]``: robot-steps/s of the LIDAR fleet (1,024 fleets of 4 robots on one
  cellular uplink each, random valid actions) over the same reference at 4,096 slots. Higher is
  better.
* ``cli_time[Faces-v0]``: ``offbench run`` of every baseline plus the oracle on Faces-v0, on a
  smaller protocol than the paper's (20 test traces x 5 budget fractions x 1 trial = 100
  episodes, so that three rounds fit in CI), divided by the time of a bare interpreter that imports
  the same libraries. Lower is better.

Scenarios and policies come from the registries, so ones added later are benchmarked without
editing this file (a new one shows up in the compare table as ``new`` until the baseline is
updated).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

import offbench
from offbench.baselines.heuristics import RandomPolicy
from offbench.baselines.oracle_dp import solve_oracle
from offbench.envs.budget import FixedBudget
from offbench.evaluation import EvalProtocol, link_keys
from offbench.registry import algo_registry, env_registry
from offbench.results import load_episodes

from .measure import record, time_against_reference
from .metrics import Measurement, Tolerance
from .reference import (
    DP_REFERENCE,
    ENV_REFERENCE,
    STARTUP_REFERENCE,
    BackwardInductionReference,
    EnvStepReference,
    run_startup_reference,
)

#: Batch size of the env benchmark (the performance target's).
NUM_ENVS = 4096
#: Steps per round of the env benchmark: two Faces horizons, so every slot resets once.
ENV_STEPS = 160
#: Measured rounds (after one warm-up round) of the in-process benchmarks.
ROUNDS = 5
#: Rounds of the CLI benchmark (each one is a new process of several seconds).
CLI_ROUNDS = 3
#: The CLI benchmark's protocol: smaller than the paper's (100 x 5 x 4) to fit in CI.
CLI_PROTOCOL = ("--num-traces", "20", "--trials", "1")
CLI_ENV = "Faces-v0"

#: Default tolerances of new baseline entries (docs/ci.md explains the choice).
SPEED_TOLERANCE = Tolerance(relative=0.5)
CLI_TOLERANCE = Tolerance(relative=0.5)


def _record_rollout_speed(benchmark, env, policy, *, name: str, unit: str, group: tuple[str, ...] = (),
                          detail: dict | None = None) -> None:
    """Time ``env.rollout`` of ENV_STEPS steps against the reference step at NUM_ENVS slots; record it.

    ``group`` is where the action and its mask sit (``("agents",)`` for a fleet); NUM_ENVS counts
    decisions per step (robots, for a fleet).
    """
    reference = EnvStepReference(NUM_ENVS)
    paired = time_against_reference(
        benchmark,
        lambda: env.rollout(ENV_STEPS, policy, break_when_any_done=False),
        lambda: reference.run(ENV_STEPS),
        rounds=ROUNDS,
    )
    rollout = paired.result
    # The timed work is what it claims: every step of every slot, valid actions only.
    assert rollout.batch_size == torch.Size([env.num_envs, ENV_STEPS])
    taken = rollout[(*group, "action_mask")].gather(-1, rollout[(*group, "action")].unsqueeze(-1))
    assert bool(taken.all()) and taken.numel() == NUM_ENVS * ENV_STEPS
    steps = NUM_ENVS * ENV_STEPS
    info = paired.detail()
    info.update(
        env_steps_per_cpu_s=round(steps / paired.subject.best_cpu),
        env_steps_per_s=round(steps / paired.subject.best_wall),
        reference_steps_per_cpu_s=round(steps / paired.reference.best_cpu),
        num_envs=env.num_envs,
        steps_per_round=ENV_STEPS,
        figure=f"{steps / paired.subject.best_wall:,.0f} {'robot-' if group else ''}steps/s "
               f"({steps / paired.subject.best_cpu:,.0f} per CPU-s)",
        **(detail or {}),
    )
    record(benchmark, Measurement(
        name=name, group="env", value=round(1.0 / paired.time_ratio(), 4), direction="higher", unit=unit,
        tolerance=SPEED_TOLERANCE, reference=ENV_REFERENCE, detail=info,
    ))


@pytest.mark.parametrize("env_id", env_registry.ids())
def test_env_speed(benchmark, env_id: str) -> None:
    """Env steps/s with random valid actions, as a multiple of the raw-torch step's speed."""
    benchmark.group = "env steps"
    # Built outside the timed part: a scenario may generate its data the first time.
    env = offbench.make_env(env_id, num_envs=NUM_ENVS, seed=0, split="train")
    _record_rollout_speed(benchmark, env, RandomPolicy(env, seed=0), name=f"env_speed[{env_id}]",
                          unit="env steps/s over reference steps/s")


#: Robots per fleet of the fleet benchmark: NUM_ENVS robot slots in NUM_ENVS // FLEET_ROBOTS fleets.
FLEET_ROBOTS = 4


def test_fleet_speed(benchmark) -> None:
    """Robot-steps/s of the LIDAR fleet (1,024 fleets of 4, random valid actions) over the reference."""
    from offbench.baselines.fleet import PerRobot
    from offbench.envs.fleet import FLEET_GROUP, make_lidar_fleet

    benchmark.group = "env steps"
    env = make_lidar_fleet(FLEET_ROBOTS, num_envs=NUM_ENVS // FLEET_ROBOTS, seed=0, split="train")
    _record_rollout_speed(benchmark, env, PerRobot(RandomPolicy(env, seed=0)), name="env_speed[Lidar-Fleet-v0]",
                          unit="robot-steps/s over reference steps/s", group=(FLEET_GROUP,),
                          detail={"robots": FLEET_ROBOTS})


@pytest.mark.parametrize("env_id", env_registry.ids())
def test_oracle_time(benchmark, env_id: str) -> None:
    """The exact oracle on the evaluation protocol, as a multiple of the raw-torch DP's time."""
    benchmark.group = "oracle"
    protocol = EvalProtocol()
    env = offbench.make_env(env_id, num_envs=1, split="test", privileged=True)
    if not isinstance(env.budget_model, FixedBudget):
        pytest.skip(f"{env_id}: solve_oracle models the fixed budget, this scenario has "
                    f"{type(env.budget_model).__name__}")
    trial_rows, _, trial_budgets = protocol.trial_schedule(env.horizon)
    rows, budgets = trial_rows.repeat(protocol.trials), trial_budgets.repeat(protocol.trials)
    trace = env.episode_trace(rows)
    # The link each episode meets, as the evaluation draws it (per trace and trial); it is the
    # env's dynamics, computed outside the timed part.
    plan = None
    if not env.instant_link:
        trace_ids = env.bank.trace_ids[trial_rows]
        keys = torch.cat([link_keys(trace_ids, trial) for trial in range(protocol.trials)])
        plan = env.episode_link(rows, keys)
    reference = BackwardInductionReference(rows.numel(), horizon=env.horizon)

    def solve():
        return solve_oracle(
            trace["label"], trace["robot_pred"], trace["robot_conf"], trace["cloud_pred"], trace["cloud_conf"],
            budgets, reward=env.reward_model, num_classes=env.bank.num_classes, protocol=env.protocol,
            initial_cloud_label=env.initial_cloud_label, link=plan,
        )

    paired = time_against_reference(benchmark, solve, reference.run, rounds=ROUNDS)
    solution = paired.result
    assert solution.value.shape == (protocol.num_episodes,)
    assert bool(torch.isfinite(solution.value).all())
    detail = paired.detail()
    detail.update(episodes=protocol.num_episodes, oracle_cpu_s=round(paired.subject.best_cpu, 4),
                  oracle_s=round(paired.subject.best_wall, 4),
                  figure=f"{paired.subject.best_wall:.2f} s ({paired.subject.best_cpu:.2f} CPU-s), {protocol.num_episodes} episodes")
    record(benchmark, Measurement(
        name=f"oracle_time[{env_id}]", group="oracle", value=round(paired.time_ratio(), 4),
        direction="lower", unit="oracle time over reference DP time", tolerance=SPEED_TOLERANCE,
        reference=DP_REFERENCE, detail=detail,
    ))


def test_cli_time(benchmark, tmp_path: Path) -> None:
    """``offbench run`` of every baseline and the oracle, as a multiple of an interpreter start."""
    benchmark.group = "cli"
    algos = [entry.id for entry in algo_registry.entries() if not entry.learns]
    runs: list[Path] = []

    def run_cli() -> Path:
        # A new results directory each round: a rerun into the same one would skip every cell.
        out = tmp_path / f"round{len(runs)}"
        runs.append(out)
        command = [sys.executable, "-m", "offbench.cli", "run", "--env", CLI_ENV, "--algo", ",".join(algos),
                   "--seeds", "0", "--out", str(out), "--quiet", *CLI_PROTOCOL]
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
        return out

    # No warm-up round: every round is a new process anyway, and the best of three absorbs a
    # first round slowed by a cold file cache.
    paired = time_against_reference(benchmark, run_cli, run_startup_reference, rounds=CLI_ROUNDS, warmup=0)
    episodes, _ = load_episodes(paired.result)
    per_algo = episodes.groupby("algo").size()
    assert sorted(per_algo.index) == sorted(algos)
    assert set(per_algo) == {20 * 5}
    detail = paired.detail()
    detail.update(algos=algos, protocol=" ".join(CLI_PROTOCOL), cli_cpu_s=round(paired.subject.best_cpu, 3),
                  cli_s=round(paired.subject.best_wall, 3),
                  figure=f"{paired.subject.best_wall:.1f} s ({paired.subject.best_cpu:.1f} CPU-s), {len(algos)} policies, 100 episodes each")
    record(benchmark, Measurement(
        name=f"cli_time[{CLI_ENV}]", group="cli", value=round(paired.time_ratio(), 4),
        direction="lower", unit="CLI time over interpreter start-up time", tolerance=CLI_TOLERANCE,
        reference=STARTUP_REFERENCE, detail=detail,
    ))
