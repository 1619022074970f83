"""The Faces scenarios: the paper's synthetic stream of faces, seen and unseen by the robot.

``Faces-v0`` plays it under the paper's protocol (one decision per step), ``Faces-Staged-v0`` under
the published code's staged protocol. The embeddings, the robot's SVM and the traces are generated
by offbench (:mod:`offbench.envs.faces.embeddings`, :mod:`~offbench.envs.faces.models`,
:mod:`~offbench.envs.faces.streams`); a user can bring their own embeddings file
(``embeddings=...``) or recorded traces (``traces=...``). Every option of both entries is declared
in :data:`FACES_OPTIONS`.
"""

from __future__ import annotations

import inspect
import re
from typing import Any

from offbench.options import Option
from offbench.registry import EnvEntry
from offbench.envs.links import make_link, network_option
from offbench.envs.offload import DEFAULT_BUDGET_FRACS, OffloadEnv
from offbench.envs.rewards import LOSSES, REWARD_PRESETS, reward_preset
from offbench.envs.traces import SPLIT_PLACEHOLDER, check_trace_path, load_split_traces
from offbench.envs.faces.cache import build_face_banks
from offbench.envs.faces.config import DEFAULT_SPLIT_SIZES, FaceDataConfig
from offbench.envs.faces.models import CLOUD_MODELS

_PLACEHOLDER = re.compile(r"\{[^{}]*\}")

__all__ = ["make_faces", "FACES_V0", "FACES_STAGED_V0", "FACES_OPTIONS", "FACE_PAYLOAD_BYTES"]

#: Bytes a Faces cloud query uploads: one 640x480 camera frame as a quality-75 JPEG is about
#: 40 KB (an assumption of offbench's; the paper gives no figure). Only a congested link
#: (``network=...``) turns it into delay; with the paper's instant link it is accounting only.
FACE_PAYLOAD_BYTES = 40_000.0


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
    network: Any = "instant",
    payload_bytes: float = FACE_PAYLOAD_BYTES,
    step_seconds: float = 0.1,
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
        num_traces: traces in this split's bank (default
            :data:`~offbench.envs.faces.config.DEFAULT_SPLIT_SIZES`).
        horizon: steps per episode T.
        segment_mean: mean of the Poisson segment length (a segment lasts Poisson + 1 steps).
        p_seen: probability that a segment shows an identity the robot was trained on.
        refresh_every: a new image of the same identity every this many steps.
        cloud: ``oracle`` (ground truth, the paper's human oracle) or ``svm-all``.
        data_seed: seed of the identities, images, robot model and traces.
        embeddings: a user's embeddings file instead of generated identities.
        traces: a traces file (``offbench traces export`` format) to replay instead; a
            ``{split}`` placeholder in the path selects one file per split
            (:func:`~offbench.envs.traces.load_split_traces`).
        privileged: emit the whole episode under ``"privileged"`` (for the oracle only).
        initial_cloud_label: staged quirk of the published code (cloud cache starts with y_0).
        network: the link to the cloud (``offbench.envs.links.make_link`` spec; default the
            paper's instant link, with which a cloud answer arrives at once).
        payload_bytes: bytes one cloud query uploads (one camera frame).
        step_seconds: seconds per time step (the link's clock).
        env_id: registry id to record.

    Returns:
        An :class:`OffloadEnv`.
    """
    rewards = reward_preset(reward, loss=loss, alpha=alpha, beta=beta, costs=costs)
    if traces is not None:
        bank = load_split_traces(traces, split)
    else:
        size = num_traces if num_traces is not None else DEFAULT_SPLIT_SIZES[split]
        banks = build_face_banks(
            FaceDataConfig(seed=data_seed),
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
        link=make_link(network, step_seconds=step_seconds),
        payload_bytes=float(payload_bytes),
        env_id=env_id or ("Faces-Staged-v0" if protocol == "staged" else "Faces-v0"),
        seed=seed,
    )


def _embeddings_path(value: str) -> str:
    """Option validator of ``embeddings``: one file holds every split, so it takes no placeholder."""
    placeholder = _PLACEHOLDER.search(value)
    if placeholder:
        raise ValueError(
            f"{value!r} has the placeholder {placeholder.group()}, but one embeddings file holds "
            f"every split (its 'split' column); {SPLIT_PLACEHOLDER} is for traces=..."
        )
    return value


#: The options of ``Faces-v0`` and ``Faces-Staged-v0``: every keyword of :func:`make_faces` but
#: ``num_envs``, ``seed`` and ``split`` (set by offbench) and ``protocol``, ``env_id`` (fixed by
#: each entry), with :func:`make_faces`'s defaults.
FACES_OPTIONS: dict[str, Option] = {
    "reward": Option(
        "str", default="paper-code", choices=tuple(REWARD_PRESETS),
        doc="reward preset: the published code's weights (paper-code) or the paper's text (paper-text)",
    ),
    "loss": Option(
        "str", default=None, choices=tuple(LOSSES), nullable=True,
        doc="loss of a prediction (default: the preset's, zero-one)",
    ),
    "alpha": Option(
        "float", default=None, low=0.0, nullable=True,
        doc="weight of the loss (default: the preset's)",
    ),
    "beta": Option(
        "float", default=None, low=0.0, nullable=True,
        doc="weight of the action cost (default: the preset's)",
    ),
    "costs": Option(
        "list[float]", default=None, length=4, low=0.0, nullable=True,
        doc="costs of actions 0-3: reuse robot, reuse cloud, query robot, query cloud (default: preset's)",
    ),
    "budget_fracs": Option(
        "list[float]", default=DEFAULT_BUDGET_FRACS, low=0.0, low_open=True, high=1.0, unique=True,
        doc="budget fractions of the horizon that training resets sample from",
    ),
    "num_traces": Option(
        "int", default=None, low=1, nullable=True,
        doc="traces in the split's bank (default: 2000 train, 100 val, 100 test)",
    ),
    "horizon": Option(
        "int", default=80, low=1,
        doc="steps per episode T",
    ),
    "segment_mean": Option(
        "float", default=7.0, low=0.0,
        doc="mean of the Poisson segment length (a segment lasts Poisson + 1 steps)",
    ),
    "p_seen": Option(
        "float", default=0.6, low=0.0, high=1.0,
        doc="probability that a segment shows an identity the robot knows",
    ),
    "refresh_every": Option(
        "int", default=3, low=1,
        doc="a new image of the same identity every this many steps",
    ),
    "cloud": Option(
        "str", default="oracle", choices=CLOUD_MODELS,
        doc="cloud model: ground truth (oracle) or an SVM trained on every identity (svm-all)",
    ),
    "data_seed": Option(
        "int", default=0, low=0,
        doc="seed of the identities, images, robot model and traces",
    ),
    "embeddings": Option(
        "path", default=None, nullable=True, validator=_embeddings_path,
        doc="a face embeddings file (Parquet or CSV, one row per image) instead of generated faces",
    ),
    "traces": Option(
        "path", default=None, nullable=True, validator=check_trace_path,
        doc="a traces file to replay instead; {split} in the path selects one file per split",
    ),
    "privileged": Option(
        "bool", default=False,
        doc="emit the whole episode under 'privileged' (for the oracle only)",
    ),
    "initial_cloud_label": Option(
        "bool", default=False,
        doc="staged quirk of the published code: the cloud cache starts with y_0 for free",
    ),
    "network": network_option("instant"),
    "payload_bytes": Option(
        "float", default=FACE_PAYLOAD_BYTES, low=0.0,
        doc="bytes one cloud query uploads (default: one 640x480 JPEG camera frame, about 40 KB)",
    ),
    "step_seconds": Option(
        "float", default=0.1, low=0.0, low_open=True,
        doc="seconds per time step (10 Hz video by default): the link's clock",
    ),
}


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
    options=FACES_OPTIONS,
)
FACES_STAGED_V0 = EnvEntry(
    id="Faces-Staged-v0",
    description="synthetic face stream, the published code's staged protocol: queries do not end a step",
    make=_make_staged,
    options=FACES_OPTIONS,
)
