"""The Faces scenario: the paper's synthetic stream of faces, seen and unseen by the robot.

``Faces-v0`` plays it under the paper's protocol (one decision per step), ``Faces-Staged-v0`` under
the published code's staged protocol. The embeddings, the robot's SVM and the traces are generated
by offbench (see :mod:`offbench.envs.faces_data`); a user can bring their own embeddings file
(``embeddings=...``) or recorded traces (``traces=...``).
"""

from __future__ import annotations

import inspect
import warnings
from pathlib import Path
from typing import Any

from ..registry import EnvEntry
from .faces_data import FaceDataConfig, build_face_banks
from .offload import DEFAULT_BUDGET_FRACS, OffloadEnv
from .rewards import reward_preset
from .traces import TraceBank

__all__ = ["make_faces", "FACES_V0", "FACES_STAGED_V0", "DEFAULT_SPLIT_SIZES"]

#: Traces per split: the paper's 100 test traces, as many validation traces, a training bank.
DEFAULT_SPLIT_SIZES = {"train": 2000, "val": 100, "test": 100}


def _load_traces(traces: str | Path, split: str) -> TraceBank:
    text = str(traces)
    if "{split}" in text:
        return TraceBank.from_parquet(text.format(split=split))
    if split != "test":
        warnings.warn(
            f"traces={text!r} has no '{{split}}' placeholder, so the {split} split replays the same "
            "traces as the test split; give one file per split (e.g. traces_{split}.parquet) to "
            "keep tuning and training off the test traces",
            stacklevel=3,
        )
    return TraceBank.from_parquet(text)


def make_faces(
    *,
    num_envs: int = 1,
    seed: int = 0,
    split: str = "test",
    protocol: str = "paper",
    reward: str = "paper-code",
    loss: str | None = None,
    alpha: float | None = None,
    beta: float | None = None,
    costs: tuple[float, float, float, float] | None = None,
    budget_fracs: tuple[float, ...] = DEFAULT_BUDGET_FRACS,
    num_traces: int | None = None,
    horizon: int = 80,
    segment_mean: float = 7.0,
    p_seen: float = 0.6,
    refresh_every: int = 3,
    cloud: str = "oracle",
    data_seed: int = 0,
    embeddings: str | None = None,
    traces: str | None = None,
    privileged: bool = False,
    initial_cloud_label: bool = False,
    env_id: str | None = None,
) -> OffloadEnv:
    """Build a Faces env.

    Args:
        num_envs: batch size.
        seed: seed of the env's reset generator.
        split: ``train``, ``val`` or ``test`` traces (disjoint seeds; test faces are disjoint images).
        protocol: ``paper`` or ``staged``.
        reward: reward preset (``paper-code``, the default, or ``paper-text``).
        loss, alpha, beta, costs: override parts of the preset.
        budget_fracs: the budget fractions training resets sample from.
        num_traces: traces in this split's bank (default :data:`DEFAULT_SPLIT_SIZES`).
        horizon: steps per episode T.
        segment_mean: mean of the Poisson segment length (a segment lasts Poisson + 1 steps).
        p_seen: probability that a segment shows an identity the robot was trained on.
        refresh_every: a new image of the same identity every this many steps.
        cloud: ``oracle`` (ground truth, the paper's human oracle) or ``svm-all``.
        data_seed: seed of the identities, images, robot model and traces.
        embeddings: a user's embeddings file instead of generated identities.
        traces: a traces file (``offbench traces export`` format) to replay instead; a
            ``{split}`` placeholder in the path selects one file per split.
        privileged: emit the whole episode under ``"privileged"`` (for the oracle only).
        initial_cloud_label: staged quirk of the published code (cloud cache starts with y_0).
        env_id: registry id to record.

    Returns:
        An :class:`OffloadEnv`.
    """
    rewards = reward_preset(reward, loss=loss, alpha=alpha, beta=beta, costs=costs)
    if traces is not None:
        bank = _load_traces(traces, split)
    else:
        size = (num_traces if num_traces is not None else DEFAULT_SPLIT_SIZES[split])
        config = FaceDataConfig(seed=data_seed)
        banks = build_face_banks(
            config,
            splits={split: int(size)},
            horizon=horizon,
            seed=data_seed,
            segment_mean=segment_mean,
            p_seen=p_seen,
            refresh_every=refresh_every,
            cloud=cloud,
            embeddings_path=embeddings,
        )
        bank = banks[split]
    return OffloadEnv(
        bank,
        num_envs=num_envs,
        protocol=protocol,
        reward=rewards,
        budget_fracs=tuple(budget_fracs),
        privileged=privileged,
        initial_cloud_label=initial_cloud_label,
        env_id=env_id or ("Faces-Staged-v0" if protocol == "staged" else "Faces-v0"),
        seed=seed,
    )


def _make_paper(**kwargs: Any) -> OffloadEnv:
    return make_faces(protocol="paper", env_id="Faces-v0", **kwargs)


def _make_staged(**kwargs: Any) -> OffloadEnv:
    return make_faces(protocol="staged", env_id="Faces-Staged-v0", **kwargs)


# The registered makers take make_faces's keywords (minus protocol), so make_env can check them.
_SIGNATURE = inspect.signature(make_faces)
_make_paper.__signature__ = _make_staged.__signature__ = _SIGNATURE.replace(
    parameters=[p for name, p in _SIGNATURE.parameters.items() if name not in ("protocol", "env_id")]
)

FACES_V0 = EnvEntry(
    id="Faces-v0",
    description="synthetic face stream (12 identities, 2 unseen), paper protocol: one decision per step",
    make=_make_paper,
)
FACES_STAGED_V0 = EnvEntry(
    id="Faces-Staged-v0",
    description="synthetic face stream, the published code's staged protocol: queries do not end a step",
    make=_make_staged,
)
