"""The fleet section of a report: one leaderboard per fleet block (:mod:`offbench.fleet_scores`), and
per fleet scenario run at several fleet sizes, the scores against the number of robots."""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass

import pandas as pd

from offbench.fleet_scores import FEASIBLE_LABEL, FleetBlock
from offbench.report.analysis import Figure
from offbench.report.render import Block, Table

__all__ = ["fleet_section", "fleet_table", "delay_table", "FLEET_INTRO", "ScalingGroup", "scaling_groups", "scaling_figure"]

FLEET_INTRO = (
    "Fleet scenarios: every robot of a fleet decides, on one shared uplink. A fleet episode's return is the sum "
    "of its robots' returns; a run's score is (mean R - mean R_all-robot) / (mean B - mean R_all-robot) over the "
    "block's paired fleet episodes, B the upper bound on each fleet episode's hindsight optimum (a Lagrangian "
    "relaxation of the shared capacity, docs/dynamics.md): 0 is the robots alone, 1 the bound, and the order of the "
    "scores is the order of mean fleet returns. The exact optimum lies between the feasible plan made from the "
    f"bound (the row '{FEASIBLE_LABEL}', each robot's relaxed plan replayed through the real uplink) and 1. IQM "
    "over runs (seeds) with 95% stratified bootstrap intervals. Goodput: cloud answers the fleet received per step; "
    "fairness: Jain's index over the robots' received answers (1: equal, 1/N: one robot got them all), over the "
    "fleet episodes where any arrived; lost: lost requests per cloud query; delay: mean steps from request to "
    "answer; queries: cloud queries per robot-episode."
)


def _num(value: float, digits: int = 3) -> str:
    return "—" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def _score(row) -> str:
    if math.isnan(row.iqm):
        return "—"
    if math.isnan(row.iqm_low):
        return f"{row.iqm:.3f}"
    return f"{row.iqm:.3f} [{row.iqm_low:.3f}, {row.iqm_high:.3f}]"


def fleet_table(block: FleetBlock) -> Table:
    """A fleet block's leaderboard as a table."""
    columns = ["policy", "runs", "seeds", "fleet episodes", "IQM score [95% CI]", "mean fleet return", "goodput",
               "fairness", "lost", "delay (steps)", "queries"]
    rows = [[r.algo, str(r.runs), r.seeds or "—", f"{r.fleet_episodes:,}", _score(r), _num(r.mean_fleet_return, 1),
             _num(r.goodput), _num(r.fairness), _num(r.lost_share), _num(r.mean_delay, 2), _num(r.cloud_queries, 2)]
            for r in block.table.itertuples(index=False)]
    return Table(columns, rows, ["l", "r", "r", "r", "r", "r", "r", "r", "r", "r", "r"])


@dataclass
class ScalingGroup:
    """The blocks of one fleet scenario that differ only in their number of robots.

    ``scores`` has one row per (policy, robots): ``algo``, ``robots``, ``iqm``, ``iqm_low``,
    ``iqm_high``, ``mean_robot_return`` (the mean fleet return per robot).
    """

    env_id: str
    env_config: str
    protocol: str
    scores: pd.DataFrame

    @property
    def title(self) -> str:
        from offbench.scores import block_label

        return block_label(self.env_id, self.env_config, self.protocol)

    @property
    def slug(self) -> str:
        return "fleet-scaling-" + re.sub(r"[^A-Za-z0-9]+", "-", self.title).strip("-").lower()


def _without_robots(env_config: str) -> str:
    options = json.loads(env_config) if env_config else {}
    options.pop("robots", None)
    return json.dumps(options, sort_keys=True, separators=(",", ":")) if options else ""


def scaling_groups(blocks: list[FleetBlock]) -> list[ScalingGroup]:
    """Fleet blocks grouped by scenario, options but ``robots`` and protocol; the groups with two
    fleet sizes or more (a block's size is its robots per fleet episode, whatever the default)."""
    grouped: dict[tuple[str, str, str], list[FleetBlock]] = {}
    for block in blocks:
        grouped.setdefault((block.env_id, _without_robots(block.env_config), block.protocol), []).append(block)
    out = []
    for (env_id, config, protocol), members in sorted(grouped.items()):
        rows = []
        for block in members:
            robots = int(block.table["robots"].max())
            for r in block.table.itertuples(index=False):
                rows.append({"algo": r.algo, "robots": robots, "iqm": r.iqm, "iqm_low": r.iqm_low,
                             "iqm_high": r.iqm_high, "mean_robot_return": r.mean_fleet_return / robots})
        scores = pd.DataFrame(rows)
        if scores["robots"].nunique() >= 2:
            out.append(ScalingGroup(env_id, config, protocol, scores.sort_values(["algo", "robots"]).reset_index(drop=True)))
    return out


def scaling_figure(group: ScalingGroup, plots) -> Figure:
    """IQM score per policy against the number of robots (log scale), the bound at 1."""
    scores = group.scores[group.scores["algo"] != "bound"]
    algos = sorted(set(scores["algo"]), key=lambda a: (a != FEASIBLE_LABEL, a))
    sizes = sorted(set(group.scores["robots"]))

    def draw(ax) -> None:
        for algo in algos:
            mine = scores[scores["algo"] == algo].sort_values("robots")
            low = (mine["iqm"] - mine["iqm_low"]).fillna(0.0)
            high = (mine["iqm_high"] - mine["iqm"]).fillna(0.0)
            style = {"linestyle": "--"} if algo == FEASIBLE_LABEL else {}
            ax.errorbar(mine["robots"], mine["iqm"], yerr=[low, high], color=plots.palette.get(algo, (0.2, 0.2, 0.2)),
                        marker="o", markersize=3, linewidth=1.2, capsize=2, label=algo, **style)
        ax.axhline(1.0, color="black", linewidth=0.8, linestyle=":", label="bound (1)")
        ax.axhline(0.0, color="black", linewidth=0.6)
        ax.set_xscale("log", base=2)
        ax.set_xticks(sizes, [str(n) for n in sizes])
        ax.set_title(f"{group.title}: score against fleet size (IQM over runs, 95% CI)")
        ax.set_xlabel("robots on the uplink")
        ax.set_ylabel("score (0 = all-robot, 1 = the bound)")
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), title="policy")

    caption = (f"{group.title}: IQM over runs of each fleet policy's score at every fleet size it ran at, each size "
               "scored against its own all-robot runs and bound; the dashed line is the feasible plan made from the "
               "bound (a lower bound on the hindsight optimum).")
    return Figure(f"{group.slug}.png", caption, plots._render(draw, 7.5, 3.8))


def scaling_table(group: ScalingGroup) -> Table:
    """Mean return per robot-episode of each policy at each fleet size, with its score."""
    sizes = sorted(set(group.scores["robots"]))
    algos = (group.scores.groupby("algo")["mean_robot_return"].mean().sort_values(ascending=False).index.tolist())
    rows = []
    for algo in algos:
        mine = group.scores[group.scores["algo"] == algo].set_index("robots")
        cells = []
        for n in sizes:
            if n not in mine.index:
                cells.append("—")
                continue
            row = mine.loc[n]
            cells.append(f"{row['mean_robot_return']:.1f} ({_num(row['iqm'])})")
        rows.append([algo, *cells])
    return Table(["policy", *[f"{n} robots" for n in sizes]], rows, ["l", *["r"] * len(sizes)])


def delay_table(block: FleetBlock) -> Table:
    """Each robot's mean answer delay per policy."""
    delays = block.robot_delays
    robots = list(delays.columns)
    rows = [[algo, *[_num(float(v), 2) for v in delays.loc[algo]]] for algo in delays.index]
    return Table(["policy", *[f"robot {r}" for r in robots]], rows, ["l", *["r"] * len(robots)])


def fleet_section(blocks: list[FleetBlock], scaling: list[tuple[ScalingGroup, Figure]] | None = None) -> list[Block]:
    """The report's fleet blocks: the definitions, one leaderboard per block, then the scaling of
    each scenario run at several fleet sizes (its figure and its table)."""
    if not blocks:
        return []
    out: list[Block] = [("h2", "Fleets"), ("p", FLEET_INTRO)]
    # A scenario's blocks together, in order of fleet size.
    ordered = sorted(blocks, key=lambda b: (b.env_id, _without_robots(b.env_config), b.protocol,
                                            int(b.table["robots"].max()), b.label))
    for block in ordered:
        robots = int(block.table["robots"].max())
        out += [("h3", f"{block.label} ({robots} robots)"), ("table", fleet_table(block))]
        out += [("p", note) for note in block.notes]
        if block.robot_delays is not None and len(block.robot_delays):
            out += [("p", "Mean delay (steps from request to answer) of each robot's answers, averaged over runs; "
                          "policies whose robots received answers:"), ("table", delay_table(block))]
    for group, figure in scaling or []:
        out += [("h3", f"{group.title}: by fleet size"),
                ("p", "Mean return per robot-episode at each fleet size, the score in brackets (0 = all-robot, "
                      "1 = the bound of that size)."),
                ("table", scaling_table(group)), ("figure", figure)]
    return out
