"""Baselines for congested links: stream every scan, send keyframes periodically or on change.

Over a congested link a cloud query is a request that occupies the uplink until its answer
arrives (the env masks action 3 while one is in flight, or while no budget is left), so these
policies decide *when the link is free* whether to use it:

* ``stream``: send whenever the link is free, as a ROS publisher that drops messages while one
  is in flight; otherwise output the freshest answer held (the robot's or the cloud's, whichever
  was asked for more recently). It never spends on the robot model except before the first answer.
* ``periodic``: a keyframe every ``period`` steps (the paper's all-cloud baseline generalised to
  a link: the ``n``-th keyframe goes out at the first step ``t >= n * period`` at which the link
  is free, never faster than the budget spread evenly, ``T / N_budget``); between keyframes it
  holds the cloud's answer. ``period`` is swept on validation traces unless given.
* ``on-change``: send a keyframe when the scan has changed since the cloud's last answer, i.e. the
  distance between the current path descriptor and the one that answer was made on
  (``cloud_dist``) exceeds a threshold swept on validation traces; while the scan has changed but
  the link is busy, ask the robot; while it has not changed, hold the cloud's answer.

Like the heuristics of :mod:`offbench.baselines.heuristics`, each is a tensordict module that reads
``observation`` (by name) and ``action_mask`` and never takes a masked action. In the staged
protocol, once a step's queries are made they output the freshest valid answer to end the step.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from offbench.baselines.heuristics import (
    QUERY_CLOUD,
    QUERY_ROBOT,
    REUSE_CLOUD,
    REUSE_ROBOT,
    HeuristicPolicy,
    sweep_on_validation,
)
from offbench.contract import AlgoEntry, BuildContext
from offbench.options import Option

__all__ = [
    "StreamPolicy",
    "PeriodicPolicy",
    "OnChangePolicy",
    "STREAM",
    "PERIODIC",
    "ON_CHANGE",
    "change_thresholds",
]


def change_thresholds(step: float) -> list[float]:
    """The thresholds the ``on-change`` sweep tries: ``0, step, 2 step, ...`` up to 0.5."""
    n = int(math.floor(0.5 / step + 1e-9)) + 1
    return [round(i * step, 6) for i in range(n)]


class _LinkPolicy(HeuristicPolicy):
    """Shared decoding: the freshest held answer, and how to end a staged step."""

    def freshest(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Reuse the more recent of the two cached answers (the cloud's on a tie); query the robot
        when neither cache holds one."""
        robot_newer = self.col(obs, "robot_age") < self.col(obs, "cloud_age")
        use_robot = mask[..., REUSE_ROBOT] & (robot_newer | ~mask[..., REUSE_CLOUD])
        action = torch.where(use_robot, REUSE_ROBOT, REUSE_CLOUD)
        return torch.where(mask[..., REUSE_ROBOT] | mask[..., REUSE_CLOUD], action, QUERY_ROBOT)

    def finish_staged(self, obs: torch.Tensor, mask: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Staged protocol: once this step's queries are made, end the step with a valid reuse."""
        if not self.staged:
            return action
        queried = (self.col(obs, "robot_queried") > 0.5) | (self.col(obs, "cloud_queried") > 0.5)
        # With nothing cached yet (only the cloud was asked, its answer still on the way) the
        # freshest answer is the robot's, which this step may still ask for.
        return torch.where(queried, self.freshest(obs, mask), action)


class StreamPolicy(_LinkPolicy):
    """Send whenever the link is free; otherwise output the freshest answer held."""

    def act(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        action = torch.where(mask[..., QUERY_CLOUD], QUERY_CLOUD, self.freshest(obs, mask))
        return self.finish_staged(obs, mask, action)


class PeriodicPolicy(_LinkPolicy):
    """A keyframe every ``period`` steps, sent at the first free step once due; hold the cloud.

    The ``n``-th keyframe (``n`` = cloud queries used so far) is due at step ``n * period`` and,
    as the paper's all-cloud baseline, never before step ``n * T / N_budget``. Before the first
    answer it falls back to the robot.

    Args:
        env: the env.
        period: steps between keyframes, ``>= 1`` (or one value per env slot, for sweeps).
    """

    def __init__(self, env: Any, period: float | torch.Tensor = 4) -> None:
        super().__init__(env)
        self.period = period if isinstance(period, torch.Tensor) else float(period)
        if not isinstance(self.period, torch.Tensor) and self.period < 1:
            raise ValueError(f"period must be >= 1 step, got {period}")

    def act(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        t, budget, used = self.counts(obs)
        period = torch.as_tensor(self.period, dtype=obs.dtype).expand(t.shape)
        due = mask[..., QUERY_CLOUD] & (used * period <= t) & (used * self.horizon <= t * budget)
        hold = torch.where(mask[..., REUSE_CLOUD], REUSE_CLOUD, QUERY_ROBOT)
        return self.finish_staged(obs, mask, torch.where(due, QUERY_CLOUD, hold))


class OnChangePolicy(_LinkPolicy):
    """Send a keyframe when the scan changed since the cloud's answer by more than a threshold.

    Args:
        env: the env (its observation needs ``cloud_dist``: a bank with an embedding).
        threshold: ``cloud_dist`` above which the scan counts as changed, in [0, 1] (or one value
            per env slot, for sweeps); an empty cloud cache always counts as changed.
    """

    def __init__(self, env: Any, threshold: float | torch.Tensor = 0.05) -> None:
        super().__init__(env)
        if "cloud_dist" not in self.names:
            raise ValueError(
                "on-change needs the observation entry 'cloud_dist', which this env's traces do not "
                "provide (they need an input embedding)"
            )
        self.threshold = threshold if isinstance(threshold, torch.Tensor) else float(threshold)

    def act(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        threshold = torch.as_tensor(self.threshold, dtype=obs.dtype).expand(obs.shape[:-1])
        changed = ~mask[..., REUSE_CLOUD] | (self.col(obs, "cloud_dist") > threshold)
        fallback = torch.where(changed, QUERY_ROBOT, REUSE_CLOUD)
        action = torch.where(changed & mask[..., QUERY_CLOUD], QUERY_CLOUD, fallback)
        return self.finish_staged(obs, mask, action)


# ----------------------------------------------------------------------------------- entries
def _build_periodic(ctx: BuildContext) -> PeriodicPolicy:
    if ctx.config.get("period") is not None:
        return PeriodicPolicy(ctx.env, float(ctx.config["period"]))
    candidates = [float(p) for p in range(1, int(ctx.config["max_period"]) + 1)]
    best, scores = sweep_on_validation(ctx, PeriodicPolicy, candidates)
    policy = PeriodicPolicy(ctx.env, best)
    policy.tuning = {"parameter": "period", "best": best, "validation_returns": scores}
    return policy


def _build_on_change(ctx: BuildContext) -> OnChangePolicy:
    if ctx.config.get("threshold") is not None:
        return OnChangePolicy(ctx.env, float(ctx.config["threshold"]))
    candidates = change_thresholds(float(ctx.config["step"]))
    best, scores = sweep_on_validation(ctx, OnChangePolicy, candidates)
    policy = OnChangePolicy(ctx.env, best)
    policy.tuning = {"parameter": "threshold", "best": best, "validation_returns": scores}
    return policy


STREAM = AlgoEntry(
    id="stream",
    description="send every scan the link can take (whenever it is free); else the freshest answer",
    build=lambda ctx: StreamPolicy(ctx.env),
    splits=(),
    seed_invariant=True,
)
PERIODIC = AlgoEntry(
    id="periodic",
    description="a keyframe every k steps once the link is free (all-cloud on a link); k swept on validation",
    build=_build_periodic,
    defaults={"period": None, "max_period": 12},
    options={
        "period": Option("int", doc="fixed keyframe period in steps (no sweep)", low=1, nullable=True),
        "max_period": Option("int", default=12, doc="the sweep tries periods 1..max_period", low=1, high=80),
    },
    splits=("val",),
    sweep_size=lambda config: 0 if config.get("period") is not None else int(config["max_period"]),
    seed_invariant=True,
)
ON_CHANGE = AlgoEntry(
    id="on-change",
    description="send a keyframe when the scan changed since the cloud's answer; threshold swept on validation",
    build=_build_on_change,
    defaults={"threshold": None, "step": 0.02},
    options={
        "threshold": Option("float", doc="fixed change threshold on cloud_dist (no sweep)", low=0.0, high=1.0, nullable=True),
        "step": Option("float", default=0.02, doc="sweep step over thresholds 0..0.5", low=0.0, low_open=True, high=0.5),
    },
    splits=("val",),
    sweep_size=lambda config: 0 if config.get("threshold") is not None else len(change_thresholds(float(config["step"]))),
    seed_invariant=True,
)
