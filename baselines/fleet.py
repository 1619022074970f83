"""Fleet policies: a single-robot heuristic run by every robot, and a coordinated one.

A fleet policy reads ``("agents", "observation")`` and ``("agents", "action_mask")`` of a
:class:`~offbench.envs.fleet.env.FleetEnv` (``[num_envs, robots, ...]``) and writes
``("agents", "action")``. The fleet env's observation holds the single-robot env's entries under
the same names (plus ``robot_index`` and ``others_uploading``), so every heuristic of
:mod:`offbench.baselines.heuristics` and :mod:`offbench.baselines.link_policies` runs unchanged on
each robot's row (:class:`PerRobot`).

:class:`StaggeredPolicy` coordinates without talking: robot ``i`` of ``N`` may send a keyframe
only at the steps ``t`` with ``t mod N == i`` (when its link is free and the budget's even pace
allows it), so that the fleet's uploads start one robot at a time instead of colliding; between
keyframes it holds its cloud answer (the robot's before the first one).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from offbench.baselines.heuristics import QUERY_CLOUD, QUERY_ROBOT, REUSE_CLOUD, HeuristicPolicy
from offbench.envs.fleet.env import FLEET_GROUP, FleetEnv

__all__ = ["PerRobot", "StaggeredPolicy", "fleet_returns", "calibrated_per_robot"]


class PerRobot(TensorDictModuleBase):
    """Every robot of the fleet runs ``policy`` on its own observation and mask.

    Args:
        policy: a single-robot :class:`~offbench.baselines.heuristics.HeuristicPolicy` built on the
            fleet env (its ``act`` takes ``[..., n_obs]`` observations, here ``[num_envs, robots, n_obs]``).
    """

    in_keys = [(FLEET_GROUP, "observation"), (FLEET_GROUP, "action_mask")]
    out_keys = [(FLEET_GROUP, "action")]

    def __init__(self, policy: HeuristicPolicy) -> None:
        super().__init__()
        if not isinstance(policy, HeuristicPolicy):
            raise TypeError(f"PerRobot runs a HeuristicPolicy on each robot, got {type(policy).__name__}")
        self.policy = policy

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get((FLEET_GROUP, "observation"))
        mask = tensordict.get((FLEET_GROUP, "action_mask"))
        action = self.policy.act(obs, mask)
        # A masked action is a bug of the policy: stop rather than let the env convert it.
        if not bool(mask.gather(-1, action.unsqueeze(-1)).all()):
            raise RuntimeError(f"{type(self.policy).__name__} chose a masked action for a robot of the fleet")
        tensordict.set((FLEET_GROUP, "action"), action)
        return tensordict


class StaggeredPolicy(HeuristicPolicy):
    """Robot ``i`` sends keyframes only at the steps ``t mod N == i``; run it with :class:`PerRobot`.

    Args:
        env: the fleet env (for ``robots``, the names and the horizon).
    """

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self.robots = int(env.robots)

    def act(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        t, budget, used = self.counts(obs)
        robot = torch.round(self.col(obs, "robot_index") * max(self.robots - 1, 1))
        turn = torch.remainder(t, self.robots) == robot
        on_pace = used * self.horizon <= t * budget
        send = mask[..., QUERY_CLOUD] & turn & on_pace
        hold = torch.where(mask[..., REUSE_CLOUD], REUSE_CLOUD, QUERY_ROBOT)
        return torch.where(send, QUERY_CLOUD, hold)


def fleet_returns(env: FleetEnv, policy: Any, rows: torch.Tensor, budgets: torch.Tensor,
                  link_keys: torch.Tensor, *, greedy: bool = True) -> torch.Tensor:
    """``[F, robots]`` returns of ``policy`` on the fleet episodes ``rows`` (``[F, robots]``).

    The episodes play in waves of ``env.num_envs`` fleets; a learner's policy acts by its mode
    (``greedy``) unless told otherwise.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    F = rows.shape[0]
    env.set_schedule(rows, budgets, link_keys=link_keys)
    totals = torch.zeros(F, env.robots, dtype=torch.float64)
    waves = -(-F // env.num_envs)
    mode = ExplorationType.MODE if greedy else ExplorationType.RANDOM
    with torch.no_grad(), set_exploration_type(mode):
        for _ in range(waves):
            td = env.reset()
            episode = td.get("episode").clone()
            for _ in range(env.horizon):
                td = env.step(policy(td))["next"]
                reward = td.get((FLEET_GROUP, "reward")).squeeze(-1).to(torch.float64)
                live = episode >= 0
                totals.index_add_(0, episode[live], reward[live])
    env.clear_schedule()
    return totals


def calibrated_per_robot(env: FleetEnv, env_id: str = "Lidar-Shared-v0", **options: Any) -> PerRobot:
    """``calibrated`` on every robot of a LIDAR fleet, fitted and tuned as on the single-robot scenario.

    Its error models and the link's delay law are fitted on ``env_id``'s train split and its two
    settings swept on that scenario's val split (the fleet's traces are that scenario's, so the
    situations a robot meets are the same; the delay law is the single robot's, with exogenous
    cross-traffic where the fleet has its own robots), exactly as the single-robot entry builds
    it; then the fitted policy acts on each robot of ``env``. ``options`` are ``env_id``'s (the
    ones ``env`` was made with).

    Returns:
        The fleet policy; ``.policy.tuning`` says what the fit and the sweep chose.
    """
    import offbench
    from offbench.baselines.calibrated import CALIBRATED
    from offbench.contract import BuildContext
    from offbench.evaluation import EvalProtocol

    def make_env(*, split: str = "train", num_envs: int = 1, seed: int | None = None, **extra: Any) -> Any:
        if split not in ("train", "val"):
            raise ValueError(f"calibrated_per_robot reads the train and val splits only, not {split!r}")
        return offbench.make_env(env_id, split=split, num_envs=num_envs, seed=0 if seed is None else seed,
                                 **{**options, **extra})

    ctx = BuildContext(env_id=env_id, env=env, seed=0, config=dict(CALIBRATED.defaults), make_env=make_env,
                       protocol=EvalProtocol(), entry=CALIBRATED)
    return PerRobot(CALIBRATED.build(ctx))
