"""Link scenarios: what a congested uplink did to each policy's cloud requests.

Link scenarios add episode columns: ``cloud_answers`` (answers that arrived within the episode),
``lost_requests``, ``mean_cloud_delay`` (steps from request to answer, over the episode's answers)
and ``bytes_sent``; their run.json describes the link (``env.link``) and may give the seconds
per step (``env.step_seconds``). A block gets a link section only when these columns exist and the
link did something (a delay, a loss, or an answer that did not arrive): with the paper's instant
link every answer arrives at once and there is nothing to show.

Rates are per second of episode time, ``T * step_seconds``: the received rate is answers per
second, the goodput is the bytes of answered requests x 8 / episode seconds in Mbit/s. Tables
that record only ``bytes_sent`` give the upload rate of every request sent, answered or not, and
the report says so.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

__all__ = ["LINK_COLUMNS", "LinkSummary", "link_varies", "link_summary", "capacity_of"]

#: Episode columns link scenarios add.
LINK_COLUMNS = ("cloud_answers", "lost_requests", "mean_cloud_delay", "bytes_sent")
#: Episode column with the bytes of the requests whose answer arrived, when a scenario records it.
ANSWERED_BYTES = "bytes_answered"
_CAPACITY_KEY = re.compile(r"capacity|bandwidth", re.IGNORECASE)


@dataclass
class LinkSummary:
    """The link section of one block.

    Attributes:
        table: one row per policy: ``algo``, ``requests``, ``answers``, ``lost``, ``delay_steps``,
            ``delay_s``, ``answers_per_s``, ``mbit_per_s`` (per episode means; NaN where unknown).
        delays: per episode with an answer: ``algo`` and ``delay`` (steps, or seconds when known).
        step_seconds: seconds per step, None when the runs do not say.
        delay_unit: ``"s"`` or ``"steps"``.
        rate: ``"goodput"`` (bytes of answered requests) or ``"upload"`` (bytes sent) or None.
        notes: what the section could not compute and why.
    """

    table: pd.DataFrame
    delays: pd.DataFrame
    step_seconds: float | None
    delay_unit: str
    rate: str | None
    notes: list[str]


def link_varies(episodes: pd.DataFrame) -> bool:
    """Whether the link columns exist and show a link at work (delays, losses, missing answers)."""
    present = [c for c in ("cloud_answers", "lost_requests", "mean_cloud_delay") if c in episodes]
    if not present:
        return False
    for column in ("mean_cloud_delay", "lost_requests"):
        if column in episodes:
            values = episodes[column].dropna()
            if values.nunique() > 1 or (len(values) and float(values.iloc[0]) != 0.0):
                return True
    if "cloud_answers" in episodes and "cloud_queries" in episodes:
        pair = episodes[["cloud_answers", "cloud_queries"]].dropna()
        return bool((pair["cloud_answers"] != pair["cloud_queries"]).any())
    return False


def _link_description(env: Mapping[str, Any]) -> Mapping[str, Any]:
    """The link part of a run.json's ``env`` (``env.link``; ``env.network`` in older runs)."""
    for key in ("link", "network"):
        if isinstance(env.get(key), Mapping):
            return env[key]
    return {}


def _env_facts(runs: list[Mapping[str, Any]], key: str) -> set:
    values = set()
    for run in runs:
        env = run.get("env") if isinstance(run.get("env"), Mapping) else {}
        network = _link_description(env)
        value = env.get(key, network.get(key))
        values.add(float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None)
    return values


def link_summary(episodes: pd.DataFrame, runs: list[Mapping[str, Any]]) -> LinkSummary:
    """The link numbers of one block's episodes, per policy.

    Args:
        episodes: the block's episodes (with at least one of the link columns).
        runs: the block's run.json records (for ``env.step_seconds`` and ``env.horizon``).

    Returns:
        A :class:`LinkSummary`.
    """
    notes = []
    steps = _env_facts(runs, "step_seconds")
    horizons = _env_facts(runs, "horizon")
    step_seconds = next(iter(steps)) if len(steps) == 1 else None
    horizon = next(iter(horizons)) if len(horizons) == 1 else None
    if step_seconds is None:
        notes.append("the runs do not agree on (or do not record) env.step_seconds, so delays are in steps and "
                     "rates per second are not shown")
    if horizon is None:
        notes.append("the runs do not agree on (or do not record) env.horizon, so rates per second are not shown")
    seconds = step_seconds * horizon if step_seconds and horizon else None
    rate = ANSWERED_BYTES if ANSWERED_BYTES in episodes else "bytes_sent" if "bytes_sent" in episodes else None
    rows = []
    for algo, frame in episodes.groupby("algo", sort=True):
        def mean(column: str) -> float:
            return float(frame[column].mean()) if column in frame else np.nan  # noqa: B023 (called in this iteration)

        answered = frame[frame["cloud_answers"] > 0] if "cloud_answers" in frame else frame
        delay = float(answered["mean_cloud_delay"].mean()) if "mean_cloud_delay" in frame and len(answered) else np.nan
        rows.append({
            "algo": algo,
            "requests": mean("cloud_queries"),
            "answers": mean("cloud_answers"),
            "lost": mean("lost_requests"),
            "delay_steps": delay,
            "delay_s": delay * step_seconds if step_seconds else np.nan,
            "answers_per_s": mean("cloud_answers") / seconds if seconds else np.nan,
            "mbit_per_s": mean(rate) * 8 / 1e6 / seconds if seconds and rate else np.nan,
        })
    delays = pd.DataFrame(columns=["algo", "delay"])
    if "mean_cloud_delay" in episodes:
        answered = episodes[episodes["cloud_answers"] > 0] if "cloud_answers" in episodes else episodes
        answered = answered[np.isfinite(answered["mean_cloud_delay"].to_numpy(dtype=float))]
        delays = pd.DataFrame({
            "algo": answered["algo"].to_numpy(),
            "delay": answered["mean_cloud_delay"].to_numpy(dtype=float) * (step_seconds or 1.0),
        })
    return LinkSummary(
        table=pd.DataFrame(rows), delays=delays, step_seconds=step_seconds,
        delay_unit="s" if step_seconds else "steps",
        rate=None if rate is None else ("goodput" if rate == ANSWERED_BYTES else "upload"), notes=notes,
    )


def capacity_of(run: Mapping[str, Any]) -> tuple[str, float] | None:
    """The link capacity a run.json's ``env.link`` states: ``(key, value)``, or None.

    The first numeric entry whose name mentions capacity or bandwidth, at the top level of the
    description or one level down, in key order.
    """
    env = run.get("env") if isinstance(run.get("env"), Mapping) else {}
    network = _link_description(env)
    capacity = network.get("capacity")
    if isinstance(capacity, Mapping) and isinstance(capacity.get("mean_mbps"), (int, float)):
        return "capacity.mean_mbps", float(capacity["mean_mbps"])
    levels = [("", network)] + [(f"{k}.", v) for k, v in sorted(network.items()) if isinstance(v, Mapping)]
    for prefix, level in levels:
        for key in sorted(level):
            value = level[key]
            if _CAPACITY_KEY.search(str(key)) and isinstance(value, (int, float)) and not isinstance(value, bool):
                return prefix + str(key), float(value)
    return None
