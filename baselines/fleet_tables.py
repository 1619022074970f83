"""Fleet results: one row per robot-episode, and what a fleet report adds to it.

A fleet episode is ``robots`` single-robot episodes played at once on one uplink, so its table is
the single-robot episodes table (the same columns, the same definitions as
:func:`offbench.evaluation.play_schedule`) with one row per robot, keyed by ``fleet_episode`` and
``robot``. One row per robot-episode rather than one row per fleet episode with per-robot columns:
every column then means what it means for one robot, a fleet of any size has the same columns,
and the fleet's own figures are sums and spreads over the rows of one ``fleet_episode``
(:func:`fleet_summary`).

What a fleet adds:

* **goodput**: the cloud answers the fleet received per step of the episode (answers, not bytes
  sent: a lost request or a timeout uses the link and delivers nothing);
* **Jain's fairness index** over the robots' received answers in a fleet episode,
  ``(sum x)^2 / (N sum x^2)``: 1 when every robot received as many answers, ``1/N`` when one robot
  received them all, undefined (NaN) when none did;
* **per-robot delays**: each robot's mean steps from request to answer.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from offbench.envs.fleet.env import FLEET_GROUP, FleetEnv
from offbench.schema import EPISODE_COLUMNS

__all__ = ["FLEET_COLUMNS", "FLEET_ID_COLUMNS", "fleet_episodes", "jain_index", "fleet_summary"]

#: The columns that key a fleet table's rows, before the single-robot episode columns.
FLEET_ID_COLUMNS = ("fleet_episode", "robot", "trace_id", "budget")
#: Every column of a fleet table: the keys, then the single-robot episode columns in their order.
FLEET_COLUMNS = (*FLEET_ID_COLUMNS, *(c for c in EPISODE_COLUMNS if c not in ("episode", "trial", "trace_id",
                                                                               "budget_frac", "budget")))

_SUMS = ("reward", "loss", "cost", "n_reuse_robot", "n_reuse_cloud", "robot_queries", "cloud_queries",
         "decisions", "correct", "bytes_sent", "masked_actions", "cloud_answers", "cloud_answer_delay",
         "lost_requests")
_COUNTS = ("n_reuse_robot", "n_reuse_cloud", "robot_queries", "cloud_queries", "decisions", "masked_actions",
           "cloud_answers", "lost_requests")


def fleet_episodes(env: FleetEnv, policy: Any, rows: torch.Tensor, budgets: torch.Tensor,
                   link_keys: torch.Tensor, *, greedy: bool = True) -> pd.DataFrame:
    """Play the fleet episodes ``rows`` (``[F, robots]`` bank rows) and tabulate every robot-episode.

    Args:
        env: the fleet env (episodes play in waves of ``env.num_envs`` fleets).
        policy: a fleet policy (reads and writes the ``"agents"`` group).
        rows: ``[F, robots]`` bank rows; ``budgets``: ``[F]`` or ``[F, robots]`` cloud queries.
        link_keys: ``[F]`` keys of each fleet episode's link randomness.
        greedy: a learner's policy acts by its mode.

    Returns:
        ``F * robots`` rows: :data:`FLEET_ID_COLUMNS`, then the single-robot episode columns
        (``return``, ``loss_term``, ``cost_term``, the counts, ``accuracy``, ``bytes_sent``,
        ``mean_cloud_delay``), fleet episode by fleet episode, robot by robot.
    """
    rows = torch.as_tensor(rows, dtype=torch.int64)
    F, N = rows.shape
    budgets = torch.as_tensor(budgets, dtype=torch.int64)
    budgets = budgets[:, None].expand(F, N) if budgets.ndim == 1 else budgets
    env.set_schedule(rows, budgets, link_keys=link_keys)
    totals = {k: torch.zeros(F, N, dtype=torch.float64) for k in _SUMS}
    done = torch.zeros(F, dtype=torch.int64)
    mode = ExplorationType.MODE if greedy else ExplorationType.RANDOM
    try:
        with torch.no_grad(), set_exploration_type(mode):
            for _ in range(-(-F // env.num_envs)):
                td = env.reset()
                episode = td.get("episode").clone()
                live = episode >= 0
                for _ in range(env.horizon):
                    acted = policy(td)
                    chosen = acted.get((FLEET_GROUP, "action"))
                    mask = acted.get((FLEET_GROUP, "action_mask"))
                    td = env.step(acted)["next"]
                    info = td.get((FLEET_GROUP, "info"))
                    action = info.get("action")
                    step = {
                        "reward": td.get((FLEET_GROUP, "reward")).squeeze(-1),
                        "loss": info.get("loss"),
                        "cost": info.get("cost"),
                        "n_reuse_robot": action == 0,
                        "n_reuse_cloud": action == 1,
                        "robot_queries": info.get("robot_query"),
                        "cloud_queries": info.get("cloud_query"),
                        "decisions": torch.ones_like(action),
                        "correct": info.get("correct"),
                        "bytes_sent": info.get("bytes_sent"),
                        "masked_actions": ~mask.gather(-1, chosen.unsqueeze(-1)).squeeze(-1),
                        "cloud_answers": info.get("cloud_answer"),
                        "cloud_answer_delay": info.get("cloud_answer_delay"),
                        "lost_requests": info.get("lost"),
                    }
                    for key, value in step.items():
                        totals[key].index_add_(0, episode[live], value[live].to(torch.float64))
                done.index_add_(0, episode[live], td.get("done").reshape(-1)[live].to(torch.int64))
    finally:
        env.clear_schedule()
    if not bool((done == 1).all()):
        raise RuntimeError(f"{int((done != 1).sum())} scheduled fleet episode(s) did not finish exactly once")
    alpha = float(env.reward_model.alpha)
    flat = {k: v.reshape(-1).numpy() for k, v in totals.items()}
    fleet = np.repeat(np.arange(F), N)
    answers = flat["cloud_answers"]
    with np.errstate(invalid="ignore", divide="ignore"):
        delay = np.where(answers > 0, flat["cloud_answer_delay"] / answers, np.nan)
    frame = pd.DataFrame({
        "fleet_episode": fleet,
        "robot": np.tile(np.arange(N), F),
        "trace_id": rows.reshape(-1).numpy(),
        "budget": budgets.reshape(-1).numpy(),
        "return": flat["reward"],
        "loss_term": -alpha * flat["loss"],
        "cost_term": -flat["cost"],
        **{k: np.round(flat[k]).astype(np.int64) for k in _COUNTS},
        "accuracy": flat["correct"] / np.maximum(flat["decisions"], 1),
        "bytes_sent": flat["bytes_sent"],
        "mean_cloud_delay": delay,
    })
    return frame[list(FLEET_COLUMNS)]


def jain_index(values: Any) -> float:
    """Jain's fairness index of non-negative ``values``: ``(sum x)^2 / (n sum x^2)``, NaN if all are 0.

    Raises:
        ValueError: for no values or a negative one.
    """
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    if x.size == 0:
        raise ValueError("Jain's index needs at least one value")
    if bool((x < 0).any()) or not bool(np.isfinite(x).all()):
        raise ValueError("Jain's index is defined for finite non-negative values")
    square = float((x * x).sum())
    return float(x.sum() ** 2 / (x.size * square)) if square > 0 else float("nan")


def fleet_summary(table: pd.DataFrame, horizon: int) -> dict[str, Any]:
    """The fleet figures of a :func:`fleet_episodes` table.

    Returns:
        ``mean_return`` (per robot-episode), ``fleet_return`` (per fleet episode, summed over its
        robots), ``goodput`` (answers received per step, per fleet episode, averaged),
        ``fairness`` (Jain's index over the robots' answers, averaged over the fleet episodes where
        any arrived) with ``fairness_episodes`` (how many), ``lost_share`` (lost requests per cloud
        query), ``mean_delay`` (steps, over every answer) and ``robot_delay`` (each robot's mean
        steps over its answers, NaN where it received none).

    Raises:
        ValueError: if the table lacks a column this needs.
    """
    needed = {"fleet_episode", "robot", "return", "cloud_answers", "cloud_queries", "lost_requests", "mean_cloud_delay"}
    missing = sorted(needed - set(table.columns))
    if missing:
        raise ValueError(f"a fleet table needs the column(s) {', '.join(missing)}")
    by_fleet = table.groupby("fleet_episode")
    fairness = by_fleet["cloud_answers"].agg(jain_index).dropna()
    answers = table["cloud_answers"].to_numpy(dtype=np.float64)
    delay_sum = np.nan_to_num(table["mean_cloud_delay"].to_numpy(dtype=np.float64)) * answers
    per_robot = table.assign(_delay=delay_sum).groupby("robot")[["_delay", "cloud_answers"]].sum()
    queries = float(table["cloud_queries"].sum())
    return {
        "mean_return": float(table["return"].mean()),
        "fleet_return": float(by_fleet["return"].sum().mean()),
        "goodput": float(by_fleet["cloud_answers"].sum().mean() / horizon),
        "fairness": float(fairness.mean()) if len(fairness) else float("nan"),
        "fairness_episodes": int(len(fairness)),
        "lost_share": float(table["lost_requests"].sum() / queries) if queries else float("nan"),
        "mean_delay": float(delay_sum.sum() / answers.sum()) if answers.sum() else float("nan"),
        "robot_delay": [float(d / a) if a else float("nan")
                        for d, a in zip(per_robot["_delay"], per_robot["cloud_answers"])],
    }
