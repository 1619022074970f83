"""Analysis for reports: the shared aggregation of :mod:`offbench.scores`, split into blocks.

A block is one (env, env options, evaluation protocol): episodes pair, and policies compare, only
within one. Every score the report prints about policies comes from
:func:`offbench.scores.summary_table`; this module adds what only a report shows: probability of
improvement on paired episode returns per block, the overall table stratified over blocks, learning curves, the link
section, and the score against link capacity across the link settings of one env.
"""

from __future__ import annotations

import hashlib
import re
import shlex
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from offbench import stat_tables, stats
from offbench.report.curves import learning_curves
from offbench.report.links import LinkSummary, capacity_of, link_summary, link_varies
from offbench.report.loading import ReportError
from offbench.results import Results
from offbench.scores import (
    BLOCK_KEYS,
    PAIR_KEYS,
    REFERENCE_ALGOS,
    add_normalized_score,
    block_label,
    overall_table,
    run_table,
    summary_table,
    with_block_columns,
)

__all__ = ["CONFIDENCE", "Figure", "BlockResult", "CapacitySweep", "Analysis", "analyse", "int_seed"]

CONFIDENCE = 0.95


@dataclass
class Figure:
    """One PNG figure: its file name, caption and bytes."""

    name: str
    caption: str
    png: bytes


@dataclass
class BlockResult:
    """Everything the report shows about one block.

    Attributes:
        env_id: the env id.
        env_config: canonical JSON of the env options ("" for none).
        protocol: the protocol string ("" when the tables do not record it).
        label: the block's title.
        slug: file-name prefix of the block's figures.
        episodes: the block's episodes, paired with their references (``robot_return``,
            ``oracle_return``, ``episode_score``: :func:`offbench.scores.add_normalized_score`).
        runs: per-run scores (normalised mean returns).
        table: the block's rows of the summary table, best IQM first.
        order: policies in table order.
        poi: probability of improvement on paired episode returns for every ordered pair of policies.
        run_records: the run.json of each run of the block.
        curves: ``algo ->`` aggregated learning curve.
        curve_seeds: ``algo ->`` number of seed curves.
        links: the link section, when the link did something.
        notes: remarks to print under the block's table.
    """

    env_id: str
    env_config: str
    protocol: str
    label: str
    slug: str
    episodes: pd.DataFrame
    runs: pd.DataFrame
    table: pd.DataFrame
    order: list[str]
    poi: pd.DataFrame
    run_records: dict[str, dict[str, Any]]
    curves: dict[str, pd.DataFrame] = field(default_factory=dict)
    curve_seeds: dict[str, int] = field(default_factory=dict)
    links: LinkSummary | None = None
    notes: list[str] = field(default_factory=list)
    figures: list[Figure] = field(default_factory=list)

    @property
    def single_seed(self) -> list[str]:
        """Policies that ran with a single seed."""
        return [a for a, n in zip(self.table["algo"], self.table["seeds"]) if n == 1]

    @property
    def masked(self) -> list[str]:
        """Policies that took masked (invalid) actions."""
        return [a for a, m in zip(self.table["algo"], self.table["masked"]) if m]


@dataclass
class CapacitySweep:
    """Several link settings (env options) of one env and protocol, for score against capacity.

    Attributes:
        env_id: the env.
        protocol: the protocol string.
        slug: file-name prefix.
        settings: one row per setting: ``env_config``, ``capacity`` (NaN when the run.json does
            not state one), ``capacity_key``, and per policy ``algo``, ``iqm``, ``iqm_low``,
            ``iqm_high``.
    """

    env_id: str
    protocol: str
    slug: str
    settings: pd.DataFrame
    figures: list[Figure] = field(default_factory=list)


@dataclass
class Analysis:
    """The whole report's numbers: blocks in page order, the overall table, capacity sweeps."""

    results: Results
    blocks: list[BlockResult]
    overall: pd.DataFrame | None
    sweeps: list[CapacitySweep]
    seed: int
    reps: int


def int_seed(seed: int, *names: object) -> int:
    """An int seed for one named part of the report, derived from the report's seed."""
    return int(stats.derive_rng(seed, *names).integers(2**31 - 1))


def _short_hash(text: str) -> str:
    return hashlib.blake2b(text.encode(), digest_size=3).hexdigest()


def _slug(env_id: str, env_config: str, protocol: str, protocol_needed: bool) -> str:
    """A file-name prefix: the env id, plus short hashes of its options and (only when the same
    env options come with several protocols) of its protocol, so default reports keep plain names."""
    base = re.sub(r"[^A-Za-z0-9._-]+", "-", env_id)
    if env_config:
        base += "-" + _short_hash(env_config)
    if protocol_needed:
        base += "-p" + _short_hash(protocol)
    return base


def _block_order(keys: list[tuple[str, str, str]]) -> list[tuple[str, str, str]]:
    """The default benchmark's envs first, in their order, then the rest sorted."""
    from offbench.grid import DEFAULT_ENVS

    rank = {env: i for i, env in enumerate(DEFAULT_ENVS)}
    return sorted(keys, key=lambda k: (rank.get(k[0], len(rank)), k))


def _protocol_flags(run: dict[str, Any]) -> str:
    """``offbench run`` flags that reproduce a run's env options and evaluation protocol."""
    config = run.get("config") or {}
    flags = []
    for key, value in sorted((config.get("env_options") or {}).items()):
        flags.append(f"--env-opt {shlex.quote(f'{key}={value}')}")
    protocol = config.get("protocol") or {}
    if protocol:
        flags.append(f"--num-traces {protocol.get('num_traces')}")
        flags.append("--budget-fracs " + ",".join(str(float(f)) for f in protocol.get("budget_fracs", [])))
        flags.append(f"--trials {protocol.get('trials')}")
    return (" " + " ".join(flags)) if flags else ""


def _check_references(results: Results, episodes: pd.DataFrame) -> None:
    """Every block has the two runs the normalised score is relative to, or a one-line way to add them."""
    for key, frame in episodes.groupby(BLOCK_KEYS, sort=True):
        missing = [ref for ref in REFERENCE_ALGOS if not (frame["algo"] == ref).any()]
        if not missing:
            continue
        run = results.runs.get(str(frame["run_id"].iloc[0]), {})
        raise ReportError(
            f"{block_label(*key)} has no {' or '.join(missing)} runs: the normalised score needs "
            f"{' and '.join(REFERENCE_ALGOS)} runs on the same episodes; add them with "
            f"`offbench run --env {key[0]} --algo {','.join(REFERENCE_ALGOS)}{_protocol_flags(run)} "
            f"--out {results.root}`"
        )


def _block(results: Results, key: tuple[str, str, str], scored: pd.DataFrame, runs: pd.DataFrame,
           summary: pd.DataFrame, *, slug: str, seed: int, reps: int) -> BlockResult:
    env_id, env_config, protocol = key
    label = block_label(*key)
    mask = (scored["env_id"] == env_id) & (scored["env_config"] == env_config) & (scored["protocol"] == protocol)
    episodes = scored[mask].reset_index(drop=True)
    block_runs = runs[runs["block"] == label].reset_index(drop=True)
    table = summary[(summary["env_id"] == env_id) & (summary["env_config"] == env_config)
                    & (summary["protocol"] == protocol)].reset_index(drop=True)
    order = list(table["algo"])
    poi = stat_tables.episode_improvement_matrix(
        episodes, by="algo", pair=PAIR_KEYS[len(BLOCK_KEYS):], run="run_id", value="return", order=order,
        reps=reps, confidence=CONFIDENCE, seed=int_seed(seed, "poi", label),
    )
    run_ids = sorted(episodes["run_id"].astype(str).unique())
    records = {r: results.runs[r] for r in run_ids if r in results.runs}
    block = BlockResult(env_id, env_config, protocol, label, slug, episodes, block_runs, table, order, poi, records)
    all_runs = episodes[["run_id", "algo", "seed"]].drop_duplicates("run_id")
    block.curves, block.curve_seeds, notes = learning_curves(all_runs, results.run_dirs)
    block.notes.extend(notes)
    if link_varies(episodes):
        block.links = link_summary(episodes, list(records.values()))
    return block


def _sweeps(blocks: list[BlockResult]) -> list[CapacitySweep]:
    """Score against link capacity for every (env, protocol) with several link settings."""
    groups: dict[tuple[str, str], list[BlockResult]] = {}
    for block in blocks:
        groups.setdefault((block.env_id, block.protocol), []).append(block)
    sweeps = []
    for (env_id, protocol), members in groups.items():
        if len(members) < 2 or not any(b.links is not None for b in members):
            continue
        rows = []
        for block in members:
            capacities = {capacity_of(r) for r in block.run_records.values()}
            capacity = next(iter(capacities)) if len(capacities) == 1 else None
            for row in block.table.itertuples(index=False):
                rows.append({
                    "env_config": block.env_config,
                    "capacity": capacity[1] if capacity else np.nan,
                    "capacity_key": capacity[0] if capacity else "",
                    "algo": row.algo, "iqm": row.iqm, "iqm_low": row.iqm_low, "iqm_high": row.iqm_high,
                })
        slug = _slug(env_id, "", protocol, len({b.protocol for b in blocks if b.env_id == env_id}) > 1)
        sweeps.append(CapacitySweep(env_id, protocol, slug + "-capacity", pd.DataFrame(rows)))
    return sweeps


def analyse(results: Results, *, seed: int, reps: int) -> Analysis:
    """Score every block of a results directory.

    Args:
        results: from :func:`offbench.report.loading.load`.
        seed: the report's seed; every bootstrap draws from a stream derived from it.
        reps: bootstrap resamples per interval.

    Returns:
        The :class:`Analysis`.

    Raises:
        ReportError: if a block has no all-robot or oracle runs (saying how to add them).
    """
    episodes = _scored(results)
    summary = summary_table(results.episodes, results.runs, seed=int_seed(seed, "summary"), reps=reps,
                            confidence=CONFIDENCE)
    runs = run_table(episodes)
    keys = _block_order([tuple(k) for k in episodes[BLOCK_KEYS].drop_duplicates().itertuples(index=False)])
    protocols: dict[tuple[str, str], set[str]] = {}
    for env_id, env_config, protocol in keys:
        protocols.setdefault((env_id, env_config), set()).add(protocol)
    blocks = [
        _block(results, key, episodes, runs, summary, seed=seed, reps=reps,
               slug=_slug(*key, protocol_needed=len(protocols[key[:2]]) > 1))
        for key in keys
    ]
    overall = overall_table(runs, seed=seed, reps=reps, confidence=CONFIDENCE)
    return Analysis(results, blocks, overall, _sweeps(blocks), seed, reps)


def _scored(results: Results) -> pd.DataFrame:
    """The paired episodes with a ``block`` label, after checking every block has its references."""
    episodes = with_block_columns(results.episodes)
    _check_references(results, episodes)
    try:
        scored = add_normalized_score(episodes)
    except ValueError as exc:
        raise ReportError(
            f"{exc}; rerun `offbench run --algo {','.join(REFERENCE_ALGOS)}` with the protocol of the other runs"
        ) from exc
    scored["block"] = [block_label(*k) for k in zip(scored["env_id"], scored["env_config"], scored["protocol"])]
    return scored
