"""The fleet section of a report: one leaderboard per fleet block (:mod:`offbench.fleet_scores`)."""

from __future__ import annotations

import math

from offbench.fleet_scores import FEASIBLE_LABEL, FleetBlock
from offbench.report.render import Block, Table

__all__ = ["fleet_section", "FLEET_INTRO"]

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


def fleet_section(blocks: list[FleetBlock]) -> list[Block]:
    """The report's fleet blocks: the definitions, then one leaderboard per block."""
    if not blocks:
        return []
    out: list[Block] = [("h2", "Fleets"), ("p", FLEET_INTRO)]
    for block in blocks:
        robots = int(block.table["robots"].max())
        out += [("h3", f"{block.label} ({robots} robots)"), ("table", fleet_table(block))]
        out += [("p", note) for note in block.notes]
    return out
