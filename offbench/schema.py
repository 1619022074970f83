"""The layout of a results directory: every file name and column list, in one place.

A results directory (``offbench run --out``) holds one run directory per cell, named by the cell's
run id, and a hidden staging area::

    results/
        Faces-v0__ppo__seed0/
            run.json            resolved config, status, fingerprint, timings, versions (last written)
            episodes.parquet    one row per evaluation episode: ID_COLUMNS, "protocol", EPISODE_COLUMNS
            train.csv           the learning curve (learners): TRAIN_COLUMNS, wall_time, the losses
            policy.pt           the trained weights (learners)
            last_failure.json   a rerun that failed and left this finished result in place
        .staging/               cells in progress; each replaces its run directory when it finishes

Everything that reads or writes these files takes the names from here.
"""

from __future__ import annotations

__all__ = [
    "RUN_FILE",
    "EPISODES_FILE",
    "TRAIN_FILE",
    "WEIGHTS_FILE",
    "FAILURE_FILE",
    "STAGING_DIR",
    "ID_COLUMNS",
    "PROTOCOL_COLUMN",
    "EPISODE_COLUMNS",
    "TRAIN_COLUMNS",
    "REPORT_COLUMNS",
]

#: The run's record: config as resolved, status (``ok`` / ``failed`` with the error), fingerprint,
#: timings and versions. Written last, so its presence with ``ok`` marks a finished run.
RUN_FILE = "run.json"
#: The run's episodes table (Parquet).
EPISODES_FILE = "episodes.parquet"
#: A learner's learning curve (CSV).
TRAIN_FILE = "train.csv"
#: A learner's trained weights (``torch.save`` of a checked payload).
WEIGHTS_FILE = "policy.pt"
#: Written beside a kept ``ok`` result when a rerun of its cell failed.
FAILURE_FILE = "last_failure.json"
#: The hidden directory under a results directory where cells run before they are published.
STAGING_DIR = ".staging"

#: Columns the pipeline puts in front of every episodes table: which run the episode belongs to.
ID_COLUMNS = ("run_id", "env_id", "env_config", "algo", "seed")
#: The column between the ids and the episode columns: the evaluation protocol's label.
PROTOCOL_COLUMN = "protocol"
#: Columns of the per-episode table the evaluation writes (after the ids and the protocol).
EPISODE_COLUMNS = (
    "episode",
    "trial",
    "trace_id",
    "budget_frac",
    "budget",
    "return",
    "loss_term",
    "cost_term",
    "n_reuse_robot",
    "n_reuse_cloud",
    "robot_queries",
    "cloud_queries",
    "accuracy",
    "decisions",
    "bytes_sent",
    "masked_actions",
    "cloud_answers",
    "lost_requests",
    "mean_cloud_delay",
)
#: Columns of train.csv that a learning curve reads (learners also write wall_time and their
#: losses).
TRAIN_COLUMNS = ("frames", "mean_return")
#: Episode columns a report reads.
REPORT_COLUMNS = (
    "run_id", "env_id", "algo", "seed", "trace_id", "budget_frac", "trial",
    "return", "loss_term", "cost_term", "cloud_queries", "accuracy",
)
