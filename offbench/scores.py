"""The one aggregation: episodes -> paired references -> per-run scores -> one row per policy.

Every episode is paired with all-robot's and the oracle's returns on the same episode. An episode
is identified by its *block* (env id, env options, evaluation protocol) and its trace, budget
fraction and trial; episodes pair only within one block, and every table here keeps blocks apart,
so nothing is pooled across env options or protocols.

A *run* (one env, policy, seed cell) scores its **normalised mean return** over its paired
episodes::

    score = (mean R - mean R_all_robot) / (mean R_oracle - mean R_all_robot)

the fraction of the oracle's gain over the robot alone that the policy captures: 0 = no better
than the robot alone, 1 = the hindsight optimum. Every run of a block plays the same episodes, so
the score is an increasing affine function of the mean return and, within a block, ranking by
score is ranking by mean return. (The mean of per-episode ratios, offbench's score before, weighs
an episode where the oracle gains little as much as one where it gains a lot, and could rank a
policy below all-robot while its mean return was higher.) When the oracle's mean return is no more
than :data:`offbench.paired.MIN_GAIN` above all-robot's, there is no gain to normalise by: the
score is undefined (NaN), the run is left out of the aggregates and the tables say so.

A policy's IQM and mean score are over its runs, with stratified bootstrap intervals
(:mod:`offbench.stats`). The per-episode ratio survives as ``episode_score``, for performance
profiles only. The CLI summary, the report and the quality benchmark all read :func:`summary_table`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from offbench import stats
from offbench.contract import REFERENCE_IDS
from offbench.paired import normalize
from offbench.stat_tables import aggregate_table, normalized_run_scores

__all__ = [
    "REFERENCE_ALGOS",
    "BLOCK_KEYS",
    "PAIR_KEYS",
    "PAIRED_COLUMNS",
    "SUMMARY_COLUMNS",
    "TrainingBudget",
    "training_budget",
    "with_block_columns",
    "block_label",
    "add_normalized_score",
    "run_table",
    "summary_table",
    "overall_table",
]

#: The two policies every score is normalised by (:data:`offbench.contract.REFERENCE_IDS`).
REFERENCE_ALGOS = REFERENCE_IDS
#: Columns of a block: episodes pair, and policies compare, only within one.
BLOCK_KEYS = ["env_id", "env_config", "protocol"]
#: Columns that identify one episode across policies.
PAIR_KEYS = [*BLOCK_KEYS, "trace_id", "budget_frac", "trial"]
#: Columns :func:`add_normalized_score` adds: the references' returns on the same episode and the
#: per-episode normalised return (for performance profiles; the score is of mean returns).
PAIRED_COLUMNS = ("robot_return", "oracle_return", "episode_score")
#: Columns of :func:`summary_table`, in order.
SUMMARY_COLUMNS = (
    "env_id", "env_config", "protocol", "algo",
    "runs", "seeds", "seed_list", "episodes", "scored",
    "mean_return", "median_return", "loss_term", "cost_term",
    "score", "score_low", "score_high", "iqm", "iqm_low", "iqm_high",
    "cloud_queries", "accuracy", "masked", "masked_actions", "masked_episodes",
    "learned", "train_budget", "train_frames", "train_seconds", "train_frames_per_s",
    "time_limit_hit", "time_limit_known",
)


# ------------------------------------------------------------------------- blocks
def with_block_columns(episodes: pd.DataFrame) -> pd.DataFrame:
    """A copy with ``env_config`` and ``protocol`` as strings, "" where a table lacks them.

    Tables written before a column existed count as one value of it: no env options, and one
    unrecorded protocol ``""``.
    """
    frame = episodes.copy()
    for column in ("env_config", "protocol"):
        frame[column] = frame[column].fillna("").astype(str) if column in frame else ""
    return frame


def block_label(env_id: str, env_config: str = "", protocol: str = "") -> str:
    """A block's title: the env id, its options (canonical JSON) and its protocol, when it is
    known and not the paper's (100 traces x budgets {0.1, 0.2, 0.5, 0.7, 1.0} x 4 trials)."""
    # Imported here: the evaluation imports torch and TorchRL (seconds), which reading and scoring
    # tables (the report, the summary) never needs.
    from offbench.evaluation import EvalProtocol

    label = f"{env_id} {env_config}" if env_config else str(env_id)
    return f"{label}, protocol {protocol}" if protocol and protocol != EvalProtocol().label else label


def _labels(frame: pd.DataFrame) -> list[str]:
    return [block_label(*key) for key in zip(frame["env_id"], frame["env_config"], frame["protocol"])]


# -------------------------------------------------------------------------- scores
def add_normalized_score(episodes: pd.DataFrame) -> pd.DataFrame:
    """A copy of the episodes table with every episode paired with its references, within its block.

    Args:
        episodes: rows of episodes tables (``env_config``/``protocol`` may be missing: see
            :func:`with_block_columns`).

    Returns:
        The rows with ``env_config`` and ``protocol`` filled and :data:`PAIRED_COLUMNS`:
        ``robot_return`` and ``oracle_return`` (all-robot's and the oracle's return on the same
        episode) and ``episode_score``, the per-episode normalised return
        ``(R - R_all_robot) / (R_oracle - R_all_robot)`` (NaN where the oracle gains nothing on
        that episode). ``episode_score`` is not the score: a run's score is its normalised mean
        return (:func:`run_table`); the per-episode value feeds performance profiles only.

    Raises:
        ValueError: if a block with other policies lacks all-robot or oracle episodes, or some
            episodes have no reference episode to pair with (naming the block).
    """
    frame = with_block_columns(episodes).drop(columns=["score", *PAIRED_COLUMNS], errors="ignore")
    for key, block in frame.groupby(BLOCK_KEYS, sort=True):
        for algo in REFERENCE_ALGOS:
            if not (block["algo"] == algo).any():
                raise ValueError(
                    f"no {algo} episodes for {block_label(*key)}: the normalised score needs both "
                    f"{' and '.join(REFERENCE_ALGOS)} on the same episodes (same env options and protocol)"
                )
    joined = frame
    for algo, column in zip(REFERENCE_ALGOS, PAIRED_COLUMNS[:2]):
        ref = frame[frame["algo"] == algo]
        # Both references are deterministic, so seeds agree; the mean just collapses them.
        joined = joined.join(ref.groupby(PAIR_KEYS, dropna=False)["return"].mean().rename(column), on=PAIR_KEYS)
    missing = joined["robot_return"].isna() | joined["oracle_return"].isna()
    if missing.any():
        blocks = sorted(set(_labels(joined[missing])))
        raise ValueError(
            f"all-robot or oracle episodes are missing for some episodes of {'; '.join(blocks)}: "
            "the references were evaluated on other traces, budgets or trials"
        )
    for column in PAIRED_COLUMNS[:2]:
        frame[column] = joined[column].to_numpy()
    frame["episode_score"] = normalize(frame["return"], frame["robot_return"], frame["oracle_return"])
    return frame


# ------------------------------------------------------------------ training budget
@dataclass(frozen=True)
class TrainingBudget:
    """What a run's run.json says about its training (None where it does not say).

    Attributes:
        learned: whether the run trained a policy.
        name: the budget's name (``quick``, ``default`` or ``custom``).
        frames: frames reached.
        seconds: seconds of training.
        frames_per_s: training speed.
        time_limit_hit: whether the time limit stopped training before its frames.
    """

    learned: bool
    name: str | None = None
    frames: float | None = None
    seconds: float | None = None
    frames_per_s: float | None = None
    time_limit_hit: bool | None = None


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if np.isfinite(value) else None


def training_budget(run: Mapping[str, Any] | None) -> TrainingBudget:
    """The training facts of one run.json; keys old runs lack come back as None (unknown).

    Args:
        run: a run.json, or None for a run without one.

    Returns:
        A :class:`TrainingBudget`; ``learned`` is False for runs that did not train.
    """
    if not run:
        return TrainingBudget(learned=False)
    train, budget = run.get("train"), run.get("train_budget")
    if not isinstance(train, Mapping) and not isinstance(budget, Mapping):
        return TrainingBudget(learned=False)
    train = train if isinstance(train, Mapping) else {}
    budget = budget if isinstance(budget, Mapping) else {}
    hit = train.get("time_limit_hit")
    name = budget.get("name")
    return TrainingBudget(
        learned=True,
        name=str(name) if name is not None else None,
        frames=_number(train.get("frames")),
        seconds=_number(train.get("seconds")),
        frames_per_s=_number(train.get("frames_per_s")),
        time_limit_hit=bool(hit) if isinstance(hit, bool) else None,
    )


def _training_columns(run_ids: list[str], runs: Mapping[str, Mapping[str, Any]] | None) -> dict[str, Any]:
    """The training columns of one policy's row, from the run.json of each of its runs."""
    budgets = [training_budget((runs or {}).get(run_id)) for run_id in run_ids]
    learned = [b for b in budgets if b.learned]
    if not learned:
        return {"learned": False, "train_budget": "", "train_frames": np.nan, "train_seconds": np.nan,
                "train_frames_per_s": np.nan, "time_limit_hit": 0, "time_limit_known": 0}

    def mean(values: list[float | None]) -> float:
        known = [v for v in values if v is not None]
        return float(np.mean(known)) if known else np.nan

    names = sorted({b.name or "unknown" for b in learned})
    known = [b.time_limit_hit for b in learned if b.time_limit_hit is not None]
    return {
        "learned": True,
        "train_budget": ", ".join(names),
        "train_frames": mean([b.frames for b in learned]),
        "train_seconds": mean([b.seconds for b in learned]),
        "train_frames_per_s": mean([b.frames_per_s for b in learned]),
        "time_limit_hit": int(sum(known)),
        "time_limit_known": len(known),
    }


# -------------------------------------------------------------------------- tables
def run_table(scored: pd.DataFrame) -> pd.DataFrame:
    """One row per run: its block, policy, seed and score, the normalised mean return.

    Args:
        scored: episodes paired with their references (from :func:`add_normalized_score`).

    Returns:
        Columns ``run_id``, the block keys, ``algo``, ``seed``, ``block`` (the block's label),
        ``score`` (``(mean R - mean R_all_robot) / (mean R_oracle - mean R_all_robot)`` over the
        run's episodes), ``mean_return``, ``mean_robot_return``, ``mean_oracle_return`` and
        ``episodes``. Runs whose score is undefined (the oracle's mean return no more than
        :data:`offbench.paired.MIN_GAIN` above all-robot's on their episodes) are left out.
    """
    runs = normalized_run_scores(scored, keep=(*BLOCK_KEYS, "algo", "seed"))
    runs = runs[np.isfinite(runs["score"].to_numpy(dtype=float))].reset_index(drop=True)
    runs.insert(len(BLOCK_KEYS) + 3, "block", _labels(runs) if len(runs) else [])
    return runs


def _seed_list(seeds: pd.Series) -> str:
    values = sorted(set(seeds.dropna().tolist()), key=lambda v: (str(type(v)), v))
    return ",".join(str(int(v)) if float(v).is_integer() else str(v) for v in values)


def _masked(frame: pd.DataFrame) -> tuple[float, float]:
    """Mean masked actions per episode and the episodes with any (NaN when not recorded)."""
    if "masked_actions" not in frame or frame["masked_actions"].isna().all():
        return np.nan, np.nan
    values = frame["masked_actions"].astype(float)
    return float(values.mean()), float((values > 0).sum())


def summary_table(
    episodes: pd.DataFrame,
    runs: Mapping[str, Mapping[str, Any]] | None = None,
    *,
    seed: int = 0,
    reps: int = stats.DEFAULT_REPS,
    confidence: float = 0.95,
) -> pd.DataFrame:
    """One row per (env, env options, protocol, policy): the numbers every leaderboard shows.

    Args:
        episodes: rows of episodes tables (e.g. ``load_results(DIR).episodes``).
        runs: ``run_id -> run.json`` (``load_results(DIR).runs``) for the training columns;
            without it every policy counts as not learned.
        seed: seed of the bootstrap intervals (each row's stream derives from it and the row).
        reps: bootstrap resamples per interval.
        confidence: interval coverage.

    Returns:
        :data:`SUMMARY_COLUMNS`: ``runs``, ``seeds`` (distinct seeds), ``seed_list``, ``episodes``,
        ``scored`` (episodes of the runs whose score is defined); mean and median return, mean loss
        and cost terms; ``score`` (mean over runs of each run's normalised mean return: ordered as
        the mean returns within a block) and ``iqm`` (interquartile mean over runs), each with
        ``_low``/``_high`` bootstrap intervals over runs (NaN when no run's score is defined); mean cloud queries and accuracy per episode; ``masked_actions`` (mean per
        episode; NaN when the tables do not record it), ``masked_episodes`` and ``masked`` (the flag:
        some action was masked); and for learned
        policies the training budget name(s), mean frames reached, seconds and frames/s,
        ``time_limit_hit`` (runs the time limit stopped) of ``time_limit_known`` (runs that record
        it). Sorted by block, then best IQM first.

    Raises:
        ValueError: if a block lacks its references (see :func:`add_normalized_score`), or
            ``episodes`` is not a DataFrame or is empty.
    """
    if not isinstance(episodes, pd.DataFrame) or episodes.empty:
        got = "an empty table" if isinstance(episodes, pd.DataFrame) else f"{type(episodes).__name__} {episodes!r:.40}"
        raise ValueError(f"episodes must be a non-empty episodes table (a DataFrame), got {got}: nothing to summarise")
    scored = add_normalized_score(episodes)
    per_run = run_table(scored)
    scored_episodes = per_run.groupby([*BLOCK_KEYS, "algo"])["episodes"].sum()
    estimates = aggregate_table(
        per_run, by=[*BLOCK_KEYS, "algo"], stratum="block", value="score", metrics=("iqm", "mean"),
        reps=reps, confidence=confidence, seed=seed,
    ).set_index([*BLOCK_KEYS, "algo"])
    rows = []
    for key, frame in scored.groupby([*BLOCK_KEYS, "algo"], sort=True):
        masked_mean, masked_count = _masked(frame)
        row = {
            **dict(zip([*BLOCK_KEYS, "algo"], key)),
            "runs": frame["run_id"].nunique() if "run_id" in frame else np.nan,
            "seeds": frame["seed"].nunique(),
            "seed_list": _seed_list(frame["seed"]),
            "episodes": len(frame),
            "scored": int(scored_episodes.get(key, 0)),
            "mean_return": frame["return"].mean(),
            "median_return": frame["return"].median(),
            "loss_term": frame["loss_term"].mean() if "loss_term" in frame else np.nan,
            "cost_term": frame["cost_term"].mean() if "cost_term" in frame else np.nan,
            "cloud_queries": frame["cloud_queries"].mean() if "cloud_queries" in frame else np.nan,
            "accuracy": frame["accuracy"].mean() if "accuracy" in frame else np.nan,
            "masked": bool(np.isfinite(masked_mean) and masked_mean > 0),
            "masked_actions": masked_mean,
            "masked_episodes": masked_count,
        }
        if key in estimates.index:
            est = estimates.loc[key]
            row.update({"score": est["mean"], "score_low": est["mean_low"], "score_high": est["mean_high"],
                        "iqm": est["iqm"], "iqm_low": est["iqm_low"], "iqm_high": est["iqm_high"]})
        run_ids = sorted(frame["run_id"].astype(str).unique()) if "run_id" in frame else []
        row.update(_training_columns(run_ids, runs))
        rows.append(row)
    table = pd.DataFrame(rows).reindex(columns=list(SUMMARY_COLUMNS))
    table = table.sort_values(
        [*BLOCK_KEYS, "iqm", "score", "algo"], ascending=[True, True, True, False, False, True],
        na_position="last", kind="stable",
    )
    return table.reset_index(drop=True)


def overall_table(
    runs: pd.DataFrame,
    *,
    seed: int = 0,
    reps: int = stats.DEFAULT_REPS,
    confidence: float = 0.95,
) -> pd.DataFrame | None:
    """IQM, mean and median score over blocks, stratified by block, for policies in every block.

    Args:
        runs: per-run scores from :func:`run_table`.
        seed: bootstrap seed.
        reps: bootstrap resamples.
        confidence: interval coverage.

    Returns:
        One row per policy (``algo``, ``runs``, ``strata`` and the three estimates with their
        intervals), best IQM first; None when there are fewer than two blocks or no policy is
        in all of them.
    """
    blocks = sorted(set(runs["block"])) if len(runs) else []
    if len(blocks) < 2:
        return None
    shared = set.intersection(*(set(runs.loc[runs["block"] == b, "algo"]) for b in blocks))
    runs = runs[runs["algo"].isin(shared)]
    if runs.empty:
        return None
    table = aggregate_table(
        runs, by="algo", stratum="block", value="score", reps=reps, confidence=confidence,
        seed=int(stats.derive_rng(seed, "overall").integers(2**31 - 1)),
    )
    return table.sort_values(["iqm", "mean", "algo"], ascending=[False, False, True], kind="stable").reset_index(drop=True)
