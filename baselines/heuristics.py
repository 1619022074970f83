"""Heuristic offloading policies: the paper's baselines and two stronger ones.

Every policy is a tensordict module reading ``"observation"`` and ``"action_mask"`` and writing
``"action"``; it is built from the env (its ``observation_names`` and horizon), never from
hand-copied shapes, and never takes a masked action. Parameters that need tuning (a confidence
threshold, a distance threshold) are chosen by a sweep on validation traces, never on test traces.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from offbench.contract import AlgoEntry, BuildContext
from offbench.options import Option

__all__ = [
    "HeuristicPolicy",
    "RandomPolicy",
    "AllRobotPolicy",
    "AllCloudPolicy",
    "ThresholdPolicy",
    "PercentilePolicy",
    "BudgetAwarePolicy",
    "sweep_on_validation",
]

REUSE_ROBOT, REUSE_CLOUD, QUERY_ROBOT, QUERY_CLOUD = 0, 1, 2, 3


class HeuristicPolicy(TensorDictModuleBase):
    """Base of the heuristics: decodes the observation by name and writes a valid action.

    Subclasses define ``act(obs, mask) -> actions``: observations ``[..., n_obs]`` to int64
    actions ``[...]``.

    Args:
        env: an offloading env (for ``observation_names``, ``horizon`` and ``protocol``).
    """

    in_keys = ["observation", "action_mask"]
    out_keys = ["action"]

    def __init__(self, env: Any) -> None:
        super().__init__()
        self.names = tuple(env.observation_names)
        self.horizon = int(env.horizon)
        self.staged = env.protocol == "staged"

    def col(self, obs: torch.Tensor, name: str) -> torch.Tensor:
        """The named observation entry, ``[..., ]``."""
        return obs[..., self.names.index(name)]

    def counts(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(t, budget, used)`` as integers recovered from the scaled observation."""
        horizon = self.horizon
        t = torch.round((1.0 - self.col(obs, "time_left")) * horizon)
        budget = torch.round(self.col(obs, "budget_frac") * horizon)
        used = budget - torch.round(self.col(obs, "budget_left") * horizon)
        return t, budget, used

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        mask = tensordict.get("action_mask")
        action = self.act(obs, mask)
        # A heuristic that picks a masked action has a bug; fail loudly rather than skew a table.
        chosen = mask.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        if not bool(chosen.all()):
            raise RuntimeError(f"{type(self).__name__} chose a masked action")
        tensordict.set("action", action)
        return tensordict


class RandomPolicy(HeuristicPolicy):
    """Uniform over the valid actions (the paper's random baseline, mask-respecting).

    Args:
        env: the env.
        seed: seed of the policy's own generator; the pipeline reseeds it per trial.
    """

    def __init__(self, env: Any, seed: int = 0) -> None:
        super().__init__(env)
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        """Restart the policy's random stream."""
        self.generator = torch.Generator().manual_seed(int(seed))

    def act(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        u = torch.rand(mask.shape, generator=self.generator)
        # Gumbel-free trick: a uniform key per action, masked ones pushed below every valid one.
        return torch.where(mask, u, -1.0).argmax(-1)


class AllRobotPolicy(HeuristicPolicy):
    """Query the robot model at every time step (the de-facto robotics strategy)."""

    def act(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if self.staged:
            return torch.where(mask[..., QUERY_ROBOT], QUERY_ROBOT, REUSE_ROBOT)
        return torch.full(mask.shape[:-1], QUERY_ROBOT, dtype=torch.int64)


class AllCloudPolicy(HeuristicPolicy):
    """Query the cloud every T / N_budget steps and hold its answer in between (the paper's).

    The k-th query (k = 0..N_budget-1) goes out at the first step t >= k T / N_budget. Before the
    first answer, or with a zero budget, it falls back to the robot.
    """

    def act(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        t, budget, used = self.counts(obs)
        due = mask[..., QUERY_CLOUD] & (used * self.horizon <= t * budget)
        hold = torch.where(mask[..., REUSE_CLOUD], REUSE_CLOUD, QUERY_ROBOT)
        if self.staged:
            cloud_queried = self.col(obs, "cloud_queried") > 0.5
            robot_queried = self.col(obs, "robot_queried") > 0.5
            hold = torch.where(
                mask[..., REUSE_CLOUD],
                REUSE_CLOUD,
                torch.where(robot_queried, REUSE_ROBOT, QUERY_ROBOT),
            )
            # A delayed answer may not be in the cloud cache yet: then hold the robot's.
            hold = torch.where(cloud_queried & mask[..., REUSE_CLOUD], REUSE_CLOUD, hold)
        return torch.where(due, QUERY_CLOUD, hold)


class ThresholdPolicy(HeuristicPolicy):
    """Offload when the robot model is unsure: confidence below a threshold.

    Staged protocol: query the robot, read its confidence; below the threshold (and with budget
    left) query the cloud and output the cloud's answer, else output the robot's. Paper protocol
    (one decision per step, so the current confidence is unknown before deciding): query the cloud
    when the robot's last confidence was below the threshold, else query the robot.

    Args:
        env: the env.
        threshold: confidence threshold in [0, 1] (or one per env slot, for sweeps).
    """

    def __init__(self, env: Any, threshold: float | torch.Tensor = 0.5) -> None:
        super().__init__(env)
        self.threshold = threshold if isinstance(threshold, torch.Tensor) else float(threshold)

    def thresholds(self, obs: torch.Tensor) -> torch.Tensor:
        """The threshold to compare each confidence with."""
        return torch.as_tensor(self.threshold, dtype=obs.dtype).expand(obs.shape[:-1])

    def act(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        unsure = self.col(obs, "robot_conf") < self.thresholds(obs)
        if not self.staged:
            # An empty robot cache has confidence 0: the first step asks the cloud if it can.
            return torch.where(unsure & mask[..., QUERY_CLOUD], QUERY_CLOUD, QUERY_ROBOT)
        robot_queried = self.col(obs, "robot_queried") > 0.5
        cloud_queried = self.col(obs, "cloud_queried") > 0.5
        action = torch.where(unsure & mask[..., QUERY_CLOUD], QUERY_CLOUD, REUSE_ROBOT)
        # A delayed answer may not be in the cloud cache yet: then output the robot's.
        action = torch.where(cloud_queried & mask[..., REUSE_CLOUD], REUSE_CLOUD, action)
        return torch.where(robot_queried, action, QUERY_ROBOT)


class PercentilePolicy(ThresholdPolicy):
    """The paper's robot-uncertainty sampling: offload the q-th percentile least-confident inputs.

    With budget fraction f = N_budget / T, the threshold is the f-quantile of the robot's
    confidence on validation traces, so about the fraction of inputs the budget allows is offloaded
    (as long as budget remains).

    Args:
        env: the env.
        confidences: robot confidences observed on validation traces (any shape).
    """

    def __init__(self, env: Any, confidences: torch.Tensor) -> None:
        super().__init__(env, threshold=0.0)
        self.register_buffer("sorted_conf", confidences.reshape(-1).to(torch.float32).sort().values)

    def thresholds(self, obs: torch.Tensor) -> torch.Tensor:
        frac = self.col(obs, "budget_frac").clamp(0.0, 1.0)
        n = self.sorted_conf.numel()
        # The f-quantile: the confidence below which a fraction f of validation inputs fall.
        pos = (frac * n).long().clamp(max=n - 1)
        return torch.where(frac >= 1.0, 1.01, self.sorted_conf[pos])


class BudgetAwarePolicy(HeuristicPolicy):
    """Ask the cloud when the input changed, spending the remaining budget evenly.

    At each step: if the input is still close to the one the cloud answered (embedding distance
    below ``distance``), reuse the cloud's answer. Otherwise ask the cloud if the budget is not
    being spent faster than evenly over the episode (queries used < (t + 1) N_budget / T + 1).
    Otherwise reuse the robot's answer if the input is close to the one it answered, else query the
    robot. Needs an env whose observation has ``robot_dist`` and ``cloud_dist``.

    Args:
        env: the env.
        distance: scaled squared distance above which the input counts as changed (or one per
            env slot, for sweeps).
    """

    def __init__(self, env: Any, distance: float | torch.Tensor = 0.25) -> None:
        super().__init__(env)
        missing = {"robot_dist", "cloud_dist"} - set(self.names)
        if missing:
            raise ValueError(
                f"budget-aware needs the observation entries {sorted(missing)}, which this env's "
                "traces do not provide (they need an input embedding)"
            )
        self.distance = distance if isinstance(distance, torch.Tensor) else float(distance)

    def act(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        t, budget, used = self.counts(obs)
        same_cloud = mask[..., REUSE_CLOUD] & (self.col(obs, "cloud_dist") <= self.distance)
        same_robot = mask[..., REUSE_ROBOT] & (self.col(obs, "robot_dist") <= self.distance)
        on_pace = used * self.horizon < (t + 1) * budget + self.horizon
        ask = mask[..., QUERY_CLOUD] & on_pace
        if self.staged:
            robot_queried = self.col(obs, "robot_queried") > 0.5
            cloud_queried = self.col(obs, "cloud_queried") > 0.5
            fallback = torch.where(same_robot | robot_queried, REUSE_ROBOT, QUERY_ROBOT)
            action = torch.where(ask, QUERY_CLOUD, fallback)
            # A delayed answer may not be in the cloud cache yet: then fall back as above.
            return torch.where(same_cloud | (cloud_queried & mask[..., REUSE_CLOUD]), REUSE_CLOUD, action)
        fallback = torch.where(same_robot, REUSE_ROBOT, QUERY_ROBOT)
        action = torch.where(ask, QUERY_CLOUD, fallback)
        return torch.where(same_cloud, REUSE_CLOUD, action)


# ----------------------------------------------------------------------------- tuning
def sweep_on_validation(
    ctx: BuildContext,
    make_policy: Callable[[Any, torch.Tensor], HeuristicPolicy],
    values: Sequence[float],
    *,
    max_envs: int = 4096,
) -> tuple[float, dict[float, float]]:
    """Pick the parameter value with the best mean return on validation traces.

    Every candidate plays the same validation episodes (the evaluation protocol's budget
    fractions, one trial), so the comparison is paired; candidates run side by side in one batched
    env, each slot with its own parameter value.

    Args:
        ctx: the build context (its ``make_env`` gives the validation split).
        make_policy: ``make_policy(env, param)`` with ``param`` a ``[num_envs]`` tensor of values.
        values: the candidate values.
        max_envs: the most env slots played at once.

    Returns:
        ``(best value, {value: mean validation return})``; ties go to the first value.
    """
    from offbench.evaluation import EvalProtocol, play_schedule

    base = ctx.protocol or EvalProtocol()
    probe = ctx.make_env(split="val", num_envs=1)
    protocol = EvalProtocol(num_traces=probe.bank.num_traces, budget_fracs=base.budget_fracs, trials=1)
    rows, _, budgets = protocol.trial_schedule(probe.horizon)
    per_candidate = rows.numel()
    chunk = max(1, max_envs // per_candidate)
    values = [float(v) for v in values]
    scores: dict[float, float] = {}
    for start in range(0, len(values), chunk):
        part = values[start : start + chunk]
        env = ctx.make_env(split="val", num_envs=len(part) * per_candidate)
        # Slot i plays episode i, so candidate i // per_candidate owns it.
        param = torch.tensor(part).repeat_interleave(per_candidate)
        frame = play_schedule(env, make_policy(env, param), rows.repeat(len(part)), budgets.repeat(len(part)))
        means = frame["return"].to_numpy().reshape(len(part), per_candidate).mean(axis=1)
        scores.update({v: float(m) for v, m in zip(part, means)})
    best = max(values, key=lambda v: (scores[v], -values.index(v)))
    return best, scores


def _grid(start: float, stop: float, step: float) -> list[float]:
    n = int(math.floor((stop - start) / step + 1e-9)) + 1
    return [round(start + i * step, 6) for i in range(n)]


def _tuned_builder(cls: type[HeuristicPolicy], parameter: str, low: float, high: float):
    """A build function: ``cls(env, value)`` with ``value`` from the config or a validation sweep.

    The sweep covers ``low..high`` in steps of the config's ``step``; what it chose and every
    candidate's validation return are kept on the policy as ``tuning`` (run.json records them).
    """

    def build(ctx: BuildContext) -> HeuristicPolicy:
        if ctx.config.get(parameter) is not None:
            return cls(ctx.env, float(ctx.config[parameter]))
        best, scores = sweep_on_validation(ctx, cls, _grid(low, high, float(ctx.config["step"])))
        policy = cls(ctx.env, best)
        policy.tuning = {"parameter": parameter, "best": best, "validation_returns": scores}
        return policy

    return build


def _build_percentile(ctx: BuildContext) -> PercentilePolicy:
    env = ctx.make_env(split="val")
    return PercentilePolicy(ctx.env, env.bank.robot_conf)


RANDOM = AlgoEntry(
    id="random",
    description="uniform over the valid actions (seeded, reseeded per trial)",
    build=lambda ctx: RandomPolicy(ctx.env, seed=ctx.seed),
    stochastic=True,
    reseed=lambda policy, seed: policy.reseed(seed),
    splits=(),
)
ALL_ROBOT = AlgoEntry(
    id="all-robot",
    description="query the on-board model at every step (score 0 of the normalised score)",
    build=lambda ctx: AllRobotPolicy(ctx.env),
    splits=(),
    seed_invariant=True,
)
ALL_CLOUD = AlgoEntry(
    id="all-cloud",
    description="query the cloud every T/N_budget steps and hold its answer (the paper's)",
    build=lambda ctx: AllCloudPolicy(ctx.env),
    splits=(),
    seed_invariant=True,
)
THRESHOLD = AlgoEntry(
    id="threshold",
    description="offload when robot confidence < threshold; threshold swept on validation traces",
    build=_tuned_builder(ThresholdPolicy, "threshold", 0.0, 1.0),
    defaults={"threshold": None, "step": 0.05},
    options={
        "threshold": Option("float", doc="fixed threshold (no sweep)", low=0.0, high=1.0, nullable=True),
        "step": Option("float", default=0.05, doc="sweep step", low=0.0, low_open=True, high=1.0),
    },
    splits=("val",),
    sweep_size=lambda config: 0 if config.get("threshold") is not None else len(_grid(0.0, 1.0, float(config["step"]))),
    seed_invariant=True,
)
PERCENTILE = AlgoEntry(
    id="percentile",
    description="the paper's heuristic: offload the budget-fraction least-confident inputs",
    build=_build_percentile,
    splits=("val",),
    seed_invariant=True,
)
BUDGET_AWARE = AlgoEntry(
    id="budget-aware",
    description="ask the cloud when the input changed, spending the budget evenly; swept on validation",
    build=_tuned_builder(BudgetAwarePolicy, "distance", 0.05, 0.5),
    defaults={"distance": None, "step": 0.025},
    options={
        "distance": Option("float", doc="fixed distance threshold (no sweep)", low=0.0, high=1.0, nullable=True),
        "step": Option("float", default=0.025, doc="sweep step", low=0.0, low_open=True, high=0.45),
    },
    splits=("val",),
    sweep_size=lambda config: 0 if config.get("distance") is not None else len(_grid(0.05, 0.5, float(config["step"]))),
    seed_invariant=True,
)
