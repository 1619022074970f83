"""The fleet leaderboard: fleet policies scored between the robots alone (0) and the bound (1).

A fleet block is one fleet scenario with its options and its protocol, as for single robots.
Within it, a fleet episode's return ``R`` is the sum of its robots' returns, and a run's score is

    (mean R - mean R_all-robot) / (mean B - mean R_all-robot)

over the block's paired fleet episodes, ``B`` the bound on the episode's hindsight optimum (the
``bound`` reference's ``fleet_bound`` column): 0 is the robots alone, 1 the bound, and ranking by
score is ranking by mean fleet return. The exact joint optimum lies between the feasible plan
(the ``bound`` run's own returns, a lower bound on it) and 1, so the feasible plan's score says how
loose the bound is. IQM over runs (seeds) with 95% stratified bootstrap intervals, as for single
robots; beside the score: goodput, Jain's fairness index over the robots' answers, lost share and
the mean delay of an answer (:func:`~offbench.baselines.fleet_tables.fleet_summary`).

A fleet episode where any policy's return is above the bound is a defect of the bound or of the
env, not a result: :func:`fleet_leaderboard` refuses it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from offbench import stats
from offbench.fleets import FLEET_REFERENCE_IDS
from offbench.scores import block_label

__all__ = ["FleetBlock", "fleet_leaderboard", "FleetScoreError", "BOUND_TOLERANCE", "FEASIBLE_LABEL"]

#: Slack allowed above the bound (float sums of rewards); anything above it is refused.
BOUND_TOLERANCE = 1e-6
#: The leaderboard's name of the ``bound`` run's own returns.
FEASIBLE_LABEL = "bound: feasible plan"
_KEYS = ["env_id", "env_config", "protocol"]


class FleetScoreError(ValueError):
    """Fleet results that cannot be scored (a missing reference, a policy above the bound)."""


@dataclass
class FleetBlock:
    """One fleet block's leaderboard.

    Attributes:
        label: the block's label (env, options, protocol).
        table: one row per policy: ``algo``, ``runs``, ``seeds``, ``fleet_episodes``, ``robots``,
            ``iqm`` with ``iqm_low``/``iqm_high``, ``mean_fleet_return``, ``goodput``,
            ``fairness``, ``lost_share``, ``mean_delay``, ``cloud_queries`` (per robot-episode);
            sorted by score. The bound itself is the row ``bound`` (score 1) and its feasible plan
            the row :data:`FEASIBLE_LABEL`.
        mean_bound: the mean bound over the block's fleet episodes.
        notes: what the reader must know about the block (nothing scored, ...).
        env_id, env_config, protocol: the block's key (``env_config`` canonical JSON, "" for the
            scenario's defaults).
        robot_delays: per policy (index, the table's order) and robot (columns ``0..N-1``), the
            mean delay in steps of the robot's answers, averaged over runs (NaN: no answer).
    """

    label: str
    table: pd.DataFrame
    mean_bound: float
    notes: list[str] = field(default_factory=list)
    env_id: str = ""
    env_config: str = ""
    protocol: str = ""
    robot_delays: pd.DataFrame | None = None


def _run_rows(frame: pd.DataFrame) -> pd.DataFrame:
    from offbench.baselines.fleet_tables import fleet_summary

    rows = []
    for run_id, table in frame.groupby("run_id", sort=True):
        # Every robot decides at every step, so its decisions are the episode's horizon.
        figures = fleet_summary(table, int(table["decisions"].max()))
        rows.append({"run_id": run_id, "algo": table["algo"].iloc[0], "seed": int(table["seed"].iloc[0]),
                     "fleet_return": figures["fleet_return"], "goodput": figures["goodput"],
                     "fairness": figures["fairness"], "lost_share": figures["lost_share"],
                     "mean_delay": figures["mean_delay"], "robot_delay": figures["robot_delay"],
                     "cloud_queries": float(table["cloud_queries"].mean()),
                     "robots": int(table["robot"].nunique()), "fleet_episodes": int(table["fleet_episode"].nunique())})
    return pd.DataFrame(rows)


def fleet_leaderboard(fleet_episodes: pd.DataFrame, *, seed: int = 0, reps: int = stats.DEFAULT_REPS) -> list[FleetBlock]:
    """Score every fleet block of a results table.

    Args:
        fleet_episodes: fleet episodes tables (:data:`~offbench.fleet_eval.FLEET_TABLE_COLUMNS`).
        seed: the bootstrap's seed.
        reps: bootstrap resamples.

    Raises:
        FleetScoreError: a block without all-robot or bound runs, or a fleet episode where a
            policy's return is above the bound.
    """
    blocks = []
    for key, frame in fleet_episodes.groupby(_KEYS, sort=True):
        label = block_label(*key)
        missing = [ref for ref in FLEET_REFERENCE_IDS if ref not in set(frame["algo"])]
        if missing:
            raise FleetScoreError(f"{label}: no {' or '.join(missing)} runs; run `offbench run --env {key[0]} "
                                  f"--algo {','.join(FLEET_REFERENCE_IDS)}` with the protocol of the other runs")
        fleet = frame.groupby(["algo", "run_id", "fleet_episode"], sort=False)["return"].sum().reset_index()
        bound_rows = frame[frame["algo"] == "bound"]
        bound = bound_rows.groupby("fleet_episode")["fleet_bound"].first()
        robot = fleet[fleet["algo"] == "all-robot"].groupby("fleet_episode")["return"].mean()
        if not bound.index.equals(robot.index) or bound.isna().any():
            raise FleetScoreError(f"{label}: the bound and all-robot runs do not cover the same fleet episodes")
        above = fleet["return"].to_numpy() > bound.reindex(fleet["fleet_episode"]).to_numpy() + BOUND_TOLERANCE
        if above.any():
            bad = fleet[above].iloc[0]
            raise FleetScoreError(
                f"{label}: {bad['algo']} ({bad['run_id']}) returns {bad['return']:.3f} on fleet episode "
                f"{int(bad['fleet_episode'])}, above its bound {float(bound.loc[bad['fleet_episode']]):.3f}: "
                "a defect of the bound or of the env, not a result"
            )
        low, top = float(robot.mean()), float(bound.mean())
        gain = top - low
        per_run = _run_rows(frame)
        per_run["algo"] = per_run["algo"].where(per_run["algo"] != "bound", FEASIBLE_LABEL)
        per_run["score"] = (per_run["fleet_return"] - low) / gain if gain > 0 else np.nan
        rows = []
        for algo, group in per_run.groupby("algo", sort=False):
            scores = group["score"].to_numpy(dtype=np.float64)
            if np.isfinite(scores).all():
                estimate = stats.aggregate_estimates([scores], reps=reps, seed=stats.derive_rng(seed, "fleet", label, algo))
                iqm = estimate["iqm"]
                point, lo, hi = iqm.point, iqm.low, iqm.high
            else:
                point = lo = hi = float("nan")
            rows.append({"algo": algo, "runs": len(group), "seeds": ",".join(str(s) for s in sorted(group["seed"])),
                         "fleet_episodes": int(group["fleet_episodes"].iloc[0]), "robots": int(group["robots"].iloc[0]),
                         "iqm": point, "iqm_low": lo, "iqm_high": hi,
                         "mean_fleet_return": float(group["fleet_return"].mean()),
                         **{k: float(group[k].mean()) for k in ("goodput", "fairness", "lost_share", "mean_delay",
                                                                 "cloud_queries")}})
        rows.append({"algo": "bound", "runs": 1, "seeds": "", "fleet_episodes": int(bound.size),
                     "robots": int(frame["robot"].nunique()), "iqm": 1.0 if gain > 0 else np.nan, "iqm_low": np.nan,
                     "iqm_high": np.nan, "mean_fleet_return": top, "goodput": np.nan, "fairness": np.nan,
                     "lost_share": np.nan, "mean_delay": np.nan, "cloud_queries": np.nan})
        table = pd.DataFrame(rows).sort_values(["mean_fleet_return", "algo"], ascending=[False, True], kind="stable")
        delays = {algo: pd.DataFrame(group["robot_delay"].tolist(), dtype=np.float64).mean(axis=0)
                  for algo, group in per_run.groupby("algo", sort=False)}
        robot_delays = pd.DataFrame({algo: d for algo, d in delays.items() if d.notna().any()}).T
        robot_delays = robot_delays.reindex([a for a in table["algo"] if a in robot_delays.index])
        notes = [] if gain > 0 else [f"{label}: the bound is no higher than all-robot on average, so nothing is scored"]
        blocks.append(FleetBlock(label=label, table=table.reset_index(drop=True), mean_bound=top, notes=notes,
                                 env_id=str(key[0]), env_config=str(key[1]), protocol=str(key[2]),
                                 robot_delays=robot_delays))
    return blocks
