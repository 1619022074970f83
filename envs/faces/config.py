"""Parameters of the Faces data: :class:`FaceDataConfig`, its validation and the split sizes.

The defaults are the calibrated ones (see :mod:`offbench.envs.faces.embeddings` for what they
reproduce); every field is checked on construction, so a bad value fails before any data is made.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from offbench.envs.faces.seeding import check_seed

__all__ = ["FaceDataConfig", "DEFAULT_SPLIT_SIZES", "jsonable"]

#: Traces per split: the paper's 100 test traces, as many validation traces, a training bank.
DEFAULT_SPLIT_SIZES: Mapping[str, int] = MappingProxyType({"train": 2000, "val": 100, "test": 100})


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
