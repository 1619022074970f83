"""Small synthetic trace banks for tests, examples and plugin authors.

:func:`synthetic_bank` makes a coherent stream without any model: segments of one label, a robot
that is right with a given probability (confident when right, unsure when wrong), a perfect cloud
and a unit-norm embedding per segment. It is not a benchmark scenario; it exercises the env core.
"""

from __future__ import annotations

import math

import torch

from offbench.envs.traces import TraceBank

__all__ = ["synthetic_bank"]


def synthetic_bank(
    num_traces: int = 8,
    horizon: int = 12,
    num_classes: int = 4,
    *,
    seed: int = 0,
    robot_accuracy: float = 0.6,
    segment_mean: float = 3.0,
    embedding_dim: int = 8,
    with_embedding: bool = True,
) -> TraceBank:
    """A random but coherent trace bank.

    Args:
        num_traces: traces N.
        horizon: steps T.
        num_classes: label values K.
        seed: seed of the generator (the same seed gives the same bank in any process).
        robot_accuracy: probability that the robot's prediction is right.
        segment_mean: mean segment length (geometric).
        embedding_dim: size of the per-step embedding.
        with_embedding: whether the bank has an embedding.

    Returns:
        A :class:`TraceBank` whose provenance says ``generator="offbench.synthetic"``.

    Raises:
        ValueError: naming the first argument out of range.
    """
    _check_args(num_traces, horizon, num_classes, seed, robot_accuracy, segment_mean, embedding_dim)
    g = torch.Generator().manual_seed(seed)
    new_segment = torch.rand(num_traces, horizon, generator=g) < 1.0 / segment_mean
    new_segment[:, 0] = True
    segment = new_segment.long().cumsum(1) - 1
    seg_labels = torch.randint(num_classes, (num_traces, horizon), generator=g)
    label = seg_labels.gather(1, segment)
    right = torch.rand(num_traces, horizon, generator=g) < robot_accuracy
    wrong = (label + torch.randint(1, max(num_classes, 2), (num_traces, horizon), generator=g)) % num_classes
    robot_pred = torch.where(right, label, wrong)
    robot_conf = torch.where(
        right,
        0.6 + 0.4 * torch.rand(num_traces, horizon, generator=g),
        0.2 + 0.4 * torch.rand(num_traces, horizon, generator=g),
    )
    embedding = None
    features = torch.zeros(num_traces, horizon, 1)
    if with_embedding:
        centers = torch.nn.functional.normalize(
            torch.randn(num_traces, horizon, embedding_dim, generator=g), dim=-1
        )
        noise = 0.2 * torch.randn(num_traces, horizon, embedding_dim, generator=g)
        emb = centers.gather(1, segment.unsqueeze(-1).expand(-1, -1, embedding_dim)) + noise
        embedding = torch.nn.functional.normalize(emb, dim=-1)
        diff = (embedding[:, 1:] - embedding[:, :-1]).pow(2).sum(-1) / 4.0
        features[:, 1:, 0] = diff.clamp(0.0, 1.0)
    return TraceBank(
        label=label,
        robot_pred=robot_pred,
        robot_conf=robot_conf.to(torch.float32),
        cloud_pred=label.clone(),
        cloud_conf=torch.ones(num_traces, horizon),
        features=features,
        feature_names=("frame_diff",),
        num_classes=num_classes,
        embedding=embedding,
        provenance={"generator": "offbench.synthetic", "version": 1, "seed": seed},
    )


def _check_args(
    num_traces: int,
    horizon: int,
    num_classes: int,
    seed: int,
    robot_accuracy: float,
    segment_mean: float,
    embedding_dim: int,
) -> None:
    for name, value, low in (
        ("num_traces", num_traces, 1),
        ("horizon", horizon, 1),
        ("num_classes", num_classes, 1),
        ("seed", seed, 0),
        ("embedding_dim", embedding_dim, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if not 0.0 <= robot_accuracy <= 1.0:
        raise ValueError(f"robot_accuracy must lie in [0, 1], got {robot_accuracy!r}")
    # A new segment starts with probability 1 / segment_mean, so the mean length is at least 1.
    if not (math.isfinite(segment_mean) and segment_mean >= 1.0):
        raise ValueError(f"segment_mean must be a finite number >= 1, got {segment_mean!r}")
