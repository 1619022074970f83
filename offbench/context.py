"""How a cell meets its envs and its policy: the build context, the seeding, the episodes table.

This is the part of running a cell that decides its numbers (the rest is bookkeeping), shared by
:func:`offbench.pipeline.run_cell` and :func:`offbench.pipeline.reevaluate` so that a
re-evaluation plays exactly what the run played. Its code is part of every entry's code digest
(:data:`offbench.provenance.RESULT_MODULES`).
"""

from __future__ import annotations

from typing import Any

import pandas as pd
import torch

from offbench.building import make_env
from offbench.cells import Cell
from offbench.contract import AlgoEntry, BuildContext
from offbench.evaluation import ActionCheck, evaluate_policy
from offbench.schema import ID_COLUMNS

__all__ = ["build_context", "build_policy", "episodes_table"]


def build_context(cell: Cell, entry: AlgoEntry, algo_config: dict[str, Any], progress: bool) -> BuildContext:
    """The build context of a cell: its test env (privileged for the oracle) and an env maker
    for the splits the entry declared (never the test split)."""
    allowed = set(entry.used_splits)

    def env_maker(*, split: str = "train", num_envs: int = 1, seed: int | None = None, **extra: Any):
        if split == "test":
            raise ValueError(f"{entry.id} asked for the test split: tune on 'val' and train on 'train'")
        if split not in allowed:
            declared = ", ".join(sorted(allowed)) or "none"
            raise ValueError(
                f"{entry.id} asked for the {split!r} split but declares splits={declared}; "
                f"add {split!r} to its AlgoEntry.splits"
            )
        options = {**cell.env_options, **extra}
        return make_env(
            cell.env_id, num_envs=num_envs, seed=cell.seed if seed is None else seed, split=split, **options
        )

    env = make_env(
        cell.env_id,
        num_envs=cell.protocol.episodes_per_trial,
        seed=cell.seed,
        split="test",
        privileged=entry.privileged,
        **cell.env_options,
    )
    return BuildContext(
        env_id=cell.env_id,
        env=env,
        seed=cell.seed,
        config=algo_config,
        make_env=env_maker,
        protocol=cell.protocol,
        progress=progress,
        entry=entry,
    )


def build_policy(cell: Cell, entry: AlgoEntry, ctx: BuildContext) -> Any:
    """The cell's policy, built with torch's global generator seeded by the cell's seed."""
    torch.manual_seed(cell.seed)
    return entry.build(ctx)


def episodes_table(cell: Cell, entry: AlgoEntry, ctx: BuildContext, policy: Any) -> pd.DataFrame:
    """The cell's episodes table: the protocol played by ``policy`` on the test env, with the
    cell's :data:`~offbench.schema.ID_COLUMNS` in front."""
    env = entry.wrap_env(ctx.env, policy) if entry.wrap_env is not None else ctx.env
    checked = ActionCheck(policy, entry.id, ctx.env.batch_size)
    reseed = (lambda _wrapper, seed: entry.reseed(policy, seed)) if entry.reseed is not None else None
    episodes = evaluate_policy(env, checked, cell.protocol, seed=cell.seed, reseed=reseed)
    for name, value in reversed(list(zip(ID_COLUMNS, (cell.run_id, cell.env_id, cell.env_config, cell.algo, cell.seed)))):
        episodes.insert(0, name, value)
    return episodes
