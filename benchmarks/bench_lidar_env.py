"""LIDAR env speed, link calibration and oracle time; prints the figures docs/lidar.md reports.

    python benchmarks/bench_lidar_env.py                  # everything
    python benchmarks/bench_lidar_env.py --only speed     # one of: speed, calibration, oracle

1. Env steps per second with a random policy at ``num_envs`` 4096 through TorchRL (``env.rollout``
   and a ``Collector``), ``Lidar-v0`` against ``Faces-v0`` measured in the same run (target: at
   least half of Faces).
2. Calibration: what the ``stream`` policy receives over ``Lidar-v0``'s link on the 100 test
   traces x 4 trials of the evaluation protocol (with its per-(trace, trial) link keys), from the
   link's plan (``offbench.envs.links.stream_figures``) and counted through the
   env (target: 16.4 +- 1.0 Mbit/s on the wire and 3.9 +- 0.3 Hz, the paper's WiFi measurement);
   the same for ``Lidar-Shared-v0``.
3. The exact oracle on the full evaluation protocol (2,000 episodes, T = 80) of both ids, as a
   policy through the collector (target <= 30 s).

The banks must be built (they are cached: run ``benchmarks/bench_lidar_bank.py`` first, or let
this script build them). The load average is printed: the machine is shared.
"""

from __future__ import annotations

import argparse
from functools import partial

import torch

from offbench.threads import torch_threads
from timing import best_of, collect_once, load_average


def bench_speed(num_envs: int, steps: int, repeats: int) -> None:
    import offbench
    from offbench.baselines.heuristics import RandomPolicy

    rates: dict[str, tuple[float, float]] = {}
    for env_id, options in (("Faces-v0", {}), ("Lidar-v0", {}), ("Lidar-v0 (instant link)", {"network": "instant"}),
                            ("Lidar-Shared-v0", {})):
        env = offbench.make_env(env_id.split(" ")[0], num_envs=num_envs, seed=0, split="train", **options)
        policy = RandomPolicy(env, seed=0)
        env.rollout(env.horizon, policy, break_when_any_done=False)  # warm-up
        rollout = steps * num_envs / best_of(partial(env.rollout, steps, policy, break_when_any_done=False), repeats)
        frames = num_envs * steps
        collected = frames / best_of(partial(collect_once, env, policy, frames), repeats)
        rates[env_id] = (rollout, collected)
        print(f"{env_id}: random policy, num_envs={num_envs}, {steps} steps (resets included): "
              f"env.rollout {rollout:,.0f} steps/s, Collector {collected:,.0f} steps/s")
    faces = rates["Faces-v0"]
    for env_id, (rollout, collected) in rates.items():
        if env_id != "Faces-v0":
            print(f"{env_id} / Faces-v0: rollout {rollout / faces[0]:.2f}, Collector {collected / faces[1]:.2f} (target >= 0.5)")
    print(load_average())


def bench_calibration() -> None:
    import offbench
    from offbench.baselines.link_policies import StreamPolicy
    from offbench.envs.links import stream_figures
    from offbench.evaluation import EvalProtocol, link_keys

    for env_id in ("Lidar-v0", "Lidar-Shared-v0"):
        probe = offbench.make_env(env_id, split="test")
        bank, link, horizon = probe.bank, probe.link, probe.horizon
        protocol = EvalProtocol()
        # Every (trace, trial) of the evaluation protocol, with the link keys the evaluation uses.
        rows = torch.arange(bank.num_traces).repeat(protocol.trials)
        keys = torch.cat([link_keys(bank.trace_ids, trial) for trial in range(protocol.trials)])
        n = rows.numel()
        figures = stream_figures(link, keys, bank.payload_bytes[rows]).summary()
        print(f"{env_id}, stream over the {bank.num_traces} test traces x {protocol.trials} trials, from the plan: "
              f"{figures['hz']:.2f} +- {figures['hz_std']:.2f} Hz received, "
              f"{figures['wire_mbps']:.2f} +- {figures['wire_mbps_std']:.2f} Mbit/s on the wire "
              f"({figures['goodput_mbps']:.2f} Mbit/s of payload), {figures['sent_hz']:.2f} Hz sent, "
              f"delay {figures['delay_steps']:.2f} steps, lost {figures['lost_share']:.1%}")
        # Through the env: the stream policy with the whole budget on the same episodes. The k-th
        # answer of an episode is its k-th request that was not lost.
        env = offbench.make_env(env_id, num_envs=n, split="test")
        env.set_schedule(rows, torch.full((n,), horizon), link_keys=keys)
        data = env.rollout(horizon, StreamPolicy(env), break_when_any_done=False)
        env.clear_schedule()
        info = data["next", "info"]
        answers = info["cloud_answer"].sum(-1)
        sent_ok = info["cloud_query"] & ~info["lost"]
        rank = sent_ok.long().cumsum(-1)
        answered = sent_ok & (rank <= answers.unsqueeze(-1))
        seconds = horizon * link.step_seconds
        wire = (info["bytes_sent"] * answered).sum(-1).double() * 8 * float(getattr(link, "overhead", 1.0)) / seconds / 1e6
        hz = answers.double() / seconds
        print(f"{env_id}, stream through the env: {hz.mean():.2f} +- {hz.std():.2f} Hz received, "
              f"{wire.mean():.2f} +- {wire.std():.2f} Mbit/s on the wire")
    print("target (Lidar-v0, the paper's WiFi measurement): 3.9 +- 0.3 Hz, 16.4 +- 1.0 Mbit/s")
    print(load_average())


def bench_oracle(repeats: int) -> None:
    import offbench
    from offbench.evaluation import EvalProtocol

    protocol = EvalProtocol()
    for env_id in ("Lidar-v0", "Lidar-Shared-v0"):
        env = offbench.make_env(env_id, num_envs=protocol.episodes_per_trial, split="test", privileged=True)
        tables = []
        seconds = best_of(partial(_evaluate_oracle, env, protocol, tables), repeats)
        table = tables[-1]
        print(f"{env_id}: oracle on {len(table)} episodes (T={env.horizon}) through the collector: {seconds:.2f} s "
              f"(target <= 30 s); mean return {table['return'].mean():.1f}, cloud queries {table['cloud_queries'].mean():.2f}")
    print(load_average())


def _evaluate_oracle(env, protocol, tables: list) -> None:
    from offbench.baselines.oracle import OraclePolicy
    from offbench.evaluation import evaluate_policy

    tables.append(evaluate_policy(env, OraclePolicy(env), protocol))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", choices=("speed", "calibration", "oracle"))
    parser.add_argument("--num-envs", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=240)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(load_average())
    with torch_threads():  # as every offbench cell runs
        if args.only in (None, "speed"):
            bench_speed(args.num_envs, args.steps, args.repeats)
        if args.only in (None, "calibration"):
            bench_calibration()
        if args.only in (None, "oracle"):
            bench_oracle(args.repeats)


if __name__ == "__main__":
    main()
