"""Parameters of the Faces scenario: its options (:class:`FacesConfig`) and its data (:class:`FaceDataConfig`).

:class:`FacesConfig` is the scenario's config, the single source of the defaults of its options
(the stream's horizon 80, segment mean 7, p_seen 0.6 and refresh every 3 steps among them): the
option table of ``Faces-v0`` and ``Faces-Staged-v0`` is derived from its fields, and the stream and
bank functions take their defaults from it. :class:`FaceDataConfig` holds the calibrated data and
robot parameters (see :mod:`offbench.envs.faces.embeddings` for what they reproduce); every field
is checked on construction, so a bad value fails before any data is made.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from offbench.envs.faces.seeding import check_seed
from offbench.envs.scenario import ScenarioConfig, option, shared
from offbench.envs.traces import SPLIT_PLACEHOLDER
from offbench.options import DeprecatedSpellingWarning

__all__ = [
    "FacesConfig",
    "FaceDataConfig",
    "DEFAULT_SPLIT_SIZES",
    "CLOUD_MODELS",
    "CLOUD_ALIASES",
    "FACE_PAYLOAD_BYTES",
    "cloud_model_name",
    "jsonable",
]

#: Traces per split: the paper's 100 test traces, as many validation traces, a training bank.
DEFAULT_SPLIT_SIZES: Mapping[str, int] = MappingProxyType({"train": 2000, "val": 100, "test": 100})

#: Cloud models: ground truth (the published code's human labeller) or an SVM on all identities'
#: train images.
CLOUD_MODELS = ("ground-truth", "svm-all")
#: Old spellings of :data:`CLOUD_MODELS` that still work: ``"oracle"`` meant ground truth (not the
#: hindsight oracle policy).
CLOUD_ALIASES: Mapping[str, str] = MappingProxyType({"oracle": "ground-truth"})

#: Bytes a Faces cloud query uploads: one 640x480 camera frame as a quality-75 JPEG is about
#: 40 KB (an assumption of offbench's; the paper gives no figure). Only a congested link
#: (``network=...``) turns it into delay; with the paper's instant link it is accounting only.
FACE_PAYLOAD_BYTES = 40_000.0

_PLACEHOLDER = re.compile(r"\{[^{}]*\}")


def cloud_model_name(cloud: str) -> str:
    """The cloud model's name in today's spelling (``"oracle"`` gives ``"ground-truth"``, with a warning).

    Raises:
        ValueError: for a name that is not a cloud model.
    """
    renamed = CLOUD_ALIASES.get(cloud)
    if renamed is not None:
        warnings.warn(
            f"cloud={cloud!r} is the old spelling of cloud={renamed!r} (same traces); write cloud={renamed!r}",
            DeprecatedSpellingWarning,
            stacklevel=3,
        )
        return renamed
    if cloud not in CLOUD_MODELS:
        raise ValueError(f"cloud must be one of {CLOUD_MODELS}, got {cloud!r}")
    return cloud


def _embeddings_path(value: str) -> str:
    """Option validator of ``embeddings``: one file holds every split, so it takes no placeholder."""
    placeholder = _PLACEHOLDER.search(value)
    if placeholder:
        raise ValueError(
            f"{value!r} has the placeholder {placeholder.group()}, but one embeddings file holds "
            f"every split (its 'split' column); {SPLIT_PLACEHOLDER} is for traces=..."
        )
    return value


@dataclass(frozen=True)
class FacesConfig(ScenarioConfig):
    """The options of ``Faces-v0`` and ``Faces-Staged-v0`` (``--env-opt KEY=VALUE``), with their defaults.

    Besides the options every scenario shares (:class:`~offbench.envs.scenario.ScenarioConfig`):
    the stream (horizon, segments, seen share, image refresh), the cloud model, the data seed, a
    user's embeddings file, the staged protocol's quirk and the link's payload and clock.
    """

    num_traces: int | None = shared("num_traces", doc="traces in the split's bank (default: 2000 train, 100 val, 100 test)")
    horizon: int = shared("horizon", 80)
    segment_mean: float = option(
        "float", 7.0, low=0.0, doc="mean of the Poisson segment length (a segment lasts Poisson + 1 steps)"
    )
    p_seen: float = option("float", 0.6, low=0.0, high=1.0, doc="probability that a segment shows an identity the robot knows")
    refresh_every: int = option("int", 3, low=1, doc="a new image of the same identity every this many steps")
    cloud: str = option(
        "str", "ground-truth", choices=CLOUD_MODELS, aliases=CLOUD_ALIASES,
        doc="cloud model: ground truth (ground-truth; oracle is its old spelling) or an SVM trained on every identity (svm-all)",
    )
    data_seed: int = option("int", 0, low=0, doc="seed of the identities, images, robot model and traces")
    embeddings: str | None = option(
        "path", None, nullable=True, validator=_embeddings_path,
        doc="a face embeddings file (Parquet or CSV, one row per image) instead of generated faces",
    )
    initial_cloud_label: bool = option(
        "bool", False, doc="staged quirk of the published code: the cloud cache starts with y_0 for free"
    )
    payload_bytes: float = option(
        "float", FACE_PAYLOAD_BYTES, low=0.0,
        doc="bytes one cloud query uploads (default: one 640x480 JPEG camera frame, about 40 KB)",
    )
    step_seconds: float = option(
        "float", 0.1, low=0.0, low_open=True, doc="seconds per time step (10 Hz video by default): the link's clock"
    )


@dataclass(frozen=True)
class FaceDataConfig:
    """Parameters of the synthetic face data and of the robot's model.

    Attributes:
        num_identities: number of people.
        num_seen: identities ``0..num_seen-1`` are "seen" (the robot is trained on them); the rest
            are unseen, which the robot always gets wrong.
        dim: embedding dimension.
        images_per_identity: images generated per identity.
        train_images_per_identity: how many of them form the train split (the rest are test).
        robot_train_images: train-split images per seen identity the robot's SVM is fitted on (all
            of an identity's train images if it has fewer, e.g. in a user's file).
        svm_c: the SVC's regularisation constant ``C``.
        seed: seeds the embeddings and the robot's training (not the traces).
        mean_weight: weight of the shared mean direction.
        identity_weight: weight of the identity centre.
        noise_weight: typical weight of the per-image noise.
        noise_spread: sd of the log of the per-image noise level.
        identity_noise_spread: sd of the log of the per-identity noise factor.
        lookalike_seen: range of the look-alike weight ``r`` of a seen identity on its parent.
        lookalike_unseen: range of ``r`` of an unseen identity on its (seen) parent.
    """

    num_identities: int = 12
    num_seen: int = 10
    dim: int = 128
    images_per_identity: int = 48
    train_images_per_identity: int = 24
    robot_train_images: int = 22
    svm_c: float = 1.0
    seed: int = 0
    mean_weight: float = 0.17
    identity_weight: float = 1.0
    noise_weight: float = 0.445
    noise_spread: float = 0.51
    identity_noise_spread: float = 0.23
    lookalike_seen: tuple[float, float] = (0.01, 0.51)
    lookalike_unseen: tuple[float, float] = (0.15, 0.40)

    def __post_init__(self) -> None:
        def integer(name: str, low: int, high: int | None = None) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name} must be an integer, got {value!r}")
            if value < low or (high is not None and value > high):
                bound = f"in [{low}, {high}]" if high is not None else f">= {low}"
                raise ValueError(f"{name} must be {bound}, got {value}")

        integer("num_identities", 2)
        # The robot's SVM needs two classes to tell apart.
        integer("num_seen", 2, self.num_identities)
        integer("dim", 2)
        integer("images_per_identity", 2)
        # Both splits need images: train for the models and the train/val traces, test for the
        # test traces.
        integer("train_images_per_identity", 1, self.images_per_identity - 1)
        integer("robot_train_images", 1)
        check_seed(self.seed)
        for name in ("svm_c", "identity_weight"):
            if not float(getattr(self, name)) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("mean_weight", "noise_weight", "noise_spread", "identity_noise_spread"):
            value = float(getattr(self, name))
            if not (value >= 0.0 and np.isfinite(value)):
                raise ValueError(f"{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        for name in ("lookalike_seen", "lookalike_unseen"):
            value = getattr(self, name)
            if len(value) != 2 or not 0.0 <= value[0] <= value[1] < 1.0:
                raise ValueError(
                    f"{name} must be a range (low, high) with 0 <= low <= high < 1, got {value!r}"
                )
            # Keep the field hashable (lru_cache keys) even if a list was passed.
            object.__setattr__(self, name, (float(value[0]), float(value[1])))


def jsonable(value: Any) -> Any:
    """``value`` with tuples as lists and numpy scalars as Python numbers (for JSON metadata).

    Args:
        value: a config, a model description or a data source, possibly nested.

    Returns:
        The same structure, made of dicts, lists and plain Python scalars.
    """
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value
