"""The independent random streams of the Faces data, derived from one seed.

Every random draw of the scenario (embeddings, the robot's training images, libsvm's internal
cross-validation, the traces of each split) comes from its own stream, spawned from the seed with a
fixed integer key. Keys are constants, never ``hash()`` of anything, so a seed means the same numbers
in every process, and streams with different keys never overlap. Changing a key changes every
number the scenario produces: treat them as part of the env's version.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "STREAM_EMBEDDINGS",
    "STREAM_ROBOT_ROWS",
    "STREAM_ROBOT_SVC",
    "STREAM_CLOUD_SVC",
    "STREAM_TRACES",
    "SPLIT_STREAM_KEYS",
    "random_stream",
    "svc_seed",
    "check_seed",
]

#: Spawn key of the embedding generator.
STREAM_EMBEDDINGS = 1
#: Spawn key of the robot's choice of training images.
STREAM_ROBOT_ROWS = 2
#: Spawn key of the robot SVC's ``random_state``.
STREAM_ROBOT_SVC = 3
#: Spawn key of the cloud SVC's ``random_state``.
STREAM_CLOUD_SVC = 4
#: Spawn key of the trace streams (followed by the split's key).
STREAM_TRACES = 5
#: Second spawn key of each split's trace stream. Fixed integers rather than positions in a tuple,
#: so that reordering the split names can never change a trace.
SPLIT_STREAM_KEYS = {"train": 0, "val": 1, "test": 2}


def random_stream(seed: int, *key: int) -> np.random.Generator:
    """A generator for one named stream of ``seed`` (streams with different keys are disjoint).

    Args:
        seed: the user's seed (a non-negative integer).
        *key: the stream's spawn key, e.g. ``(STREAM_TRACES, SPLIT_STREAM_KEYS["val"])``.

    Returns:
        A fresh ``numpy.random.Generator``.
    """
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=key))


def svc_seed(seed: int, stream: int) -> int:
    """An ``int`` ``random_state`` for libsvm's internal cross-validation, derived from ``seed``.

    Args:
        seed: the user's seed.
        stream: the spawn key of the model (:data:`STREAM_ROBOT_SVC` or :data:`STREAM_CLOUD_SVC`).

    Returns:
        A non-negative 31-bit integer (what scikit-learn accepts as a ``random_state``).
    """
    state = np.random.SeedSequence(entropy=seed, spawn_key=(stream,)).generate_state(1)
    return int(state[0] & 0x7FFFFFFF)


def check_seed(seed: Any, name: str = "seed") -> int:
    """``seed`` as an ``int``.

    Args:
        seed: the value to check.
        name: what to call it in the error message.

    Raises:
        ValueError: if it is not a non-negative integer (booleans are not integers here).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {seed!r}")
    return int(seed)
