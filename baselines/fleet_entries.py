"""The built-in fleet policies of the registry (entry-point group ``offbench.fleet_algorithms``).

* every single-robot heuristic run by each robot (:class:`~offbench.baselines.fleet.PerRobot`):
  ``all-robot`` (the score's 0), ``stream``, ``periodic`` and ``on-change`` (their setting swept on
  the validation fleets), ``budget-aware`` (swept likewise), ``calibrated`` (fitted and swept on the
  single-robot scenario the fleet is made of, its train and val splits);
* ``staggered``: robot ``i`` of ``N`` may send only at the steps ``t mod N == i``;
* ``bound``: the reference of the score's 1. Its table's ``fleet_bound`` column is the upper bound
  on each fleet episode's hindsight optimum (:func:`~offbench.baselines.fleet_bound.fleet_bound`);
  its rows are the feasible hindsight plan made from it (each robot's relaxed optimal plan
  replayed through the real shared uplink), a lower bound on that optimum;
* ``mappo`` and ``ippo``: the learners of :mod:`offbench.algorithms.fleet_ppo`.

A sweep on validation plays the fleet protocol's budget fractions on every validation trace, one
trial, each candidate on the same fleet episodes, and keeps the best mean fleet return (ties go
to the first candidate).
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Sequence
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import torch
from torch import nn

from offbench.baselines.fleet import PerRobot, StaggeredPolicy
from offbench.baselines.heuristics import AllRobotPolicy, BudgetAwarePolicy, HeuristicPolicy
from offbench.baselines.link_policies import OnChangePolicy, PeriodicPolicy, StreamPolicy, change_thresholds
from offbench.contract import AlgoEntry, BuildContext
from offbench.evaluation import EvalProtocol
from offbench.fleet_eval import evaluate_fleet_policy
from offbench.options import Option
from offbench.schema import TRAIN_FILE, WEIGHTS_FILE

__all__ = [
    "fleet_sweep", "HindsightFleetPlan", "FleetLearner",
    "FLEET_ALL_ROBOT", "FLEET_STREAM", "FLEET_PERIODIC", "FLEET_ON_CHANGE", "FLEET_BUDGET_AWARE",
    "FLEET_CALIBRATED", "FLEET_STAGGERED", "FLEET_BOUND", "FLEET_MAPPO", "FLEET_IPPO",
]


def fleet_sweep(ctx: BuildContext, make: Callable[[Any, float], HeuristicPolicy],
                values: Sequence[float]) -> tuple[float, dict[float, float]]:
    """The candidate with the best mean fleet return on the validation fleets, and every score.

    Every candidate runs on each robot (:class:`PerRobot`) on the same validation fleet episodes:
    the fleet protocol on every val trace, the cell protocol's budget fractions, one trial.
    """
    base = ctx.protocol or EvalProtocol()
    probe = ctx.make_env(split="val", num_envs=1)
    protocol = EvalProtocol(num_traces=probe.bank.num_traces, budget_fracs=base.budget_fracs, trials=1)
    env = ctx.make_env(split="val", num_envs=protocol.episodes_per_trial)
    values = [float(v) for v in values]
    scores: dict[float, float] = {}
    for value in values:
        table = evaluate_fleet_policy(env, PerRobot(make(env, value)), protocol)
        scores[value] = float(table.groupby("fleet_episode")["return"].sum().mean())
    best = max(values, key=lambda v: (scores[v], -values.index(v)))
    return best, scores


def _swept(cls: Callable[[Any, float], HeuristicPolicy], key: str, candidates: Callable[[dict[str, Any]], list[float]]):
    def build(ctx: BuildContext) -> PerRobot:
        if ctx.config.get(key) is not None:
            return PerRobot(cls(ctx.env, float(ctx.config[key])))
        best, scores = fleet_sweep(ctx, cls, candidates(ctx.config))
        policy = PerRobot(cls(ctx.env, best))
        policy.tuning = {"parameter": key, "best": best, "validation_fleet_returns": scores}
        return policy

    return build


def _grid(low: float, high: float, step: float) -> list[float]:
    count = int(round((high - low) / step))
    return [round(low + i * step, 10) for i in range(count + 1)]


def _build_calibrated(ctx: BuildContext) -> PerRobot:
    from offbench.baselines.fleet import calibrated_per_robot

    single = getattr(ctx.env, "single_robot_id", None)
    if single is None:
        raise ValueError(f"{ctx.env_id} names no single-robot scenario to fit calibrated on")
    options = {k: v for k, v in getattr(ctx.env, "single_robot_options", {}).items()}
    policy = calibrated_per_robot(ctx.env, single, **options)
    policy.tuning = policy.policy.tuning
    return policy


class HindsightFleetPlan(nn.Module):
    """The ``bound`` reference: the bound of each fleet episode, and the feasible plan made from it.

    ``prepare`` (called by :func:`~offbench.fleet_eval.evaluate_fleet_policy` with a trial's
    schedule) computes the bound of every fleet episode and each robot's relaxed optimal plan;
    playing it replays those plans through the real fleet env (an action the real link refuses
    becomes a robot query).
    """

    def __init__(self) -> None:
        super().__init__()
        self.plans: torch.Tensor | None = None

    def prepare(self, env: Any, rows: torch.Tensor, budgets: torch.Tensor, link_keys: torch.Tensor) -> dict[str, Any]:
        from offbench.baselines.fleet_bound import fleet_bound

        bound = fleet_bound(env, rows, budgets, link_keys, plans=True)
        self.plans = bound.plans
        return {"fleet_bound": bound.bound.numpy(), "price": bound.price.numpy()}

    def forward(self, tensordict):
        from offbench.baselines.fleet_bound import PlannedFleetPolicy

        if self.plans is None:
            raise RuntimeError("the hindsight plan plays only the episodes it was prepared for")
        return PlannedFleetPolicy(self.plans)(tensordict)


class FleetLearner(nn.Module):
    """A fleet learner's shared policy (its actor), trained in place by the entry's ``train``."""

    def __init__(self, actor: nn.Module, config: Any) -> None:
        super().__init__()
        self.actor = actor
        self.config = config

    def forward(self, tensordict):
        return self.actor(tensordict)


def _ppo_config(ctx: BuildContext, centralized: bool):
    from offbench.algorithms.fleet_ppo import FleetPPOConfig

    names = {f.name for f in fields(FleetPPOConfig)} - {"centralized", "seed"}
    return FleetPPOConfig(centralized=centralized, seed=int(ctx.seed),
                          **{k: v for k, v in ctx.config.items() if k in names})


def _fleet_ppo_entry(centralized: bool) -> AlgoEntry:
    from offbench.algorithms.fleet_ppo import FleetPPOConfig

    name = "mappo" if centralized else "ippo"

    def build(ctx: BuildContext) -> FleetLearner:
        from offbench.algorithms.fleet_ppo import fleet_actor_critic

        config = _ppo_config(ctx, centralized)
        actor, _ = fleet_actor_critic(ctx.env, config)
        return FleetLearner(actor, config)

    def train(ctx: BuildContext, policy: FleetLearner, run_dir: Path) -> dict[str, Any]:
        from offbench.algorithms.fleet_ppo import train_fleet_ppo

        env = ctx.make_env(split="train", num_envs=int(ctx.config["num_envs"]))
        actor, history = train_fleet_ppo(env, policy.config)
        policy.actor = actor
        run_dir = Path(run_dir)
        horizon = env.horizon
        with open(run_dir / TRAIN_FILE, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=["frames", "mean_return", "wall_time", "robot_steps",
                                                        "loss_objective", "loss_critic", "loss_entropy"])
            writer.writeheader()
            for row in history:
                writer.writerow({"frames": row["frames"], "mean_return": row["mean_reward"] * horizon,
                                 "wall_time": row["seconds"], "robot_steps": row["robot_steps"],
                                 **{k: row.get(k) for k in ("loss_objective", "loss_critic", "loss_entropy")}})
        torch.save(actor.state_dict(), run_dir / WEIGHTS_FILE)
        last = history[-1] if history else {}
        return {"frames": int(last.get("frames", 0)), "seconds": float(last.get("seconds", 0.0)),
                "config": asdict(policy.config)}

    def load(policy: FleetLearner, run_dir: Path) -> dict[str, Any]:
        policy.actor.load_state_dict(torch.load(Path(run_dir) / WEIGHTS_FILE, weights_only=True))
        return {}

    defaults = {k: v for k, v in asdict(FleetPPOConfig()).items() if k not in ("centralized", "seed")}
    defaults["num_envs"] = 32
    return AlgoEntry(
        id=name,
        description=("MAPPO: a shared masked policy, a centralised critic (every robot's observation)"
                     if centralized else "IPPO: a shared masked policy, each robot's critic on its own observation"),
        build=build,
        train=train,
        load=load,
        defaults=defaults,
        options={"num_envs": Option("int", default=32, low=1, high=4096, doc="fleets trained side by side")},
        splits=("train",),
        quick_frames=50_000,
        frames_per_second=2_000.0,
    )


FLEET_ALL_ROBOT = AlgoEntry(
    id="all-robot", description="every robot queries its on-board model at every step (score 0)",
    build=lambda ctx: PerRobot(AllRobotPolicy(ctx.env)), splits=(), seed_invariant=True,
)
FLEET_STREAM = AlgoEntry(
    id="stream", description="every robot sends every scan its link can take",
    build=lambda ctx: PerRobot(StreamPolicy(ctx.env)), splits=(), seed_invariant=True,
)
FLEET_PERIODIC = AlgoEntry(
    id="periodic", description="every robot sends a keyframe every k steps; k swept on the validation fleets",
    build=_swept(PeriodicPolicy, "period", lambda c: [float(p) for p in range(1, int(c["max_period"]) + 1)]),
    defaults={"period": None, "max_period": 12},
    options={
        "period": Option("int", doc="fixed keyframe period in steps (no sweep)", low=1, nullable=True),
        "max_period": Option("int", default=12, doc="the sweep tries periods 1..max_period", low=1, high=80),
    },
    splits=("val",), seed_invariant=True,
    sweep_size=lambda c: 0 if c.get("period") is not None else int(c["max_period"]),
)
FLEET_ON_CHANGE = AlgoEntry(
    id="on-change", description="every robot sends when its scene changed; the threshold swept on the validation fleets",
    build=_swept(OnChangePolicy, "threshold", lambda c: change_thresholds(float(c["step"]))),
    defaults={"threshold": None, "step": 0.05},
    options={
        "threshold": Option("float", doc="fixed change threshold (no sweep)", low=0.0, high=1.0, nullable=True),
        "step": Option("float", default=0.05, doc="sweep step over thresholds 0..0.5", low=0.0, low_open=True, high=0.5),
    },
    splits=("val",), seed_invariant=True,
    sweep_size=lambda c: 0 if c.get("threshold") is not None else len(change_thresholds(float(c["step"]))),
)
FLEET_BUDGET_AWARE = AlgoEntry(
    id="budget-aware", description="every robot asks the cloud when its input changed, spending its budget evenly; swept on validation",
    build=_swept(BudgetAwarePolicy, "distance", lambda c: _grid(0.05, 0.5, float(c["step"]))),
    defaults={"distance": None, "step": 0.05},
    options={
        "distance": Option("float", doc="fixed distance threshold (no sweep)", low=0.0, high=1.0, nullable=True),
        "step": Option("float", default=0.05, doc="sweep step", low=0.0, low_open=True, high=0.45),
    },
    splits=("val",), seed_invariant=True,
    sweep_size=lambda c: 0 if c.get("distance") is not None else len(_grid(0.05, 0.5, float(c["step"]))),
)
FLEET_CALIBRATED = AlgoEntry(
    id="calibrated",
    description="calibrated on every robot: fitted and swept on the single-robot scenario's train and val splits",
    build=_build_calibrated, splits=("train", "val"), seed_invariant=True,
)
FLEET_STAGGERED = AlgoEntry(
    id="staggered", description="robot i of N may send only at the steps t mod N == i, on the budget's even pace",
    build=lambda ctx: PerRobot(StaggeredPolicy(ctx.env)), splits=(), seed_invariant=True,
)
FLEET_BOUND = AlgoEntry(
    id="bound",
    description="upper bound on the fleet's hindsight optimum (score 1), with the feasible plan made from it",
    build=lambda ctx: HindsightFleetPlan(), privileged=True, splits=(), seed_invariant=True,
)
FLEET_MAPPO = _fleet_ppo_entry(True)
FLEET_IPPO = _fleet_ppo_entry(False)
