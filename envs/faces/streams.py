"""Face streams and trace banks: which face every step shows, and what each model answers.

Traces (:func:`generate_face_traces`) follow the published code's stream: a new identity whenever
the current segment ends, segment lengths ``Poisson(segment_mean) + 1``, the identity seen with
probability ``p_seen`` and uniform within its group, and a new image of the same identity every
``refresh_every`` steps counted from the segment start, drawn with replacement from that
identity's images of the split. Unlike the published code, test traces use only test-split images,
the streams of the three splits come from disjoint seeds, and nothing depends on the interpreter's
hash seed or global RNG state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from offbench.envs.faces.config import FacesConfig, cloud_model_name, jsonable
from offbench.envs.faces.embeddings import FaceEmbeddings
from offbench.envs.faces.models import CloudSVM, FaceModel
from offbench.envs.faces.seeding import SPLIT_STREAM_KEYS, STREAM_TRACES, check_seed, random_stream
from offbench.envs.traces import SPLITS, TraceBank

__all__ = [
    "FaceStreams",
    "GENERATOR",
    "VERSION",
    "sample_face_streams",
    "generate_face_traces",
    "check_trace_args",
]

#: ``provenance["generator"]`` of every face bank.
GENERATOR = "offbench.faces"
#: ``provenance["version"]`` of every face bank (bumped when the same arguments give other traces).
VERSION = 1


@dataclass(frozen=True, eq=False)
class FaceStreams:
    """What a batch of face traces shows, step by step (for analysis; the env reads the bank).

    Attributes:
        identity: ``[N, T]`` int64 identity on screen (the label).
        seen: ``[N, T]`` bool, whether that identity is seen.
        image: ``[N, T]`` int64 row of the :class:`FaceEmbeddings` shown.
        segment_start: ``[N, T]`` bool, a new segment (new identity draw) starts here.
        refresh: ``[N, T]`` bool, a new image is drawn here (segment starts included).
    """

    identity: np.ndarray
    seen: np.ndarray
    image: np.ndarray
    segment_start: np.ndarray
    refresh: np.ndarray


def check_trace_args(
    split: str,
    num_traces: int,
    horizon: int,
    seed: int,
    segment_mean: float,
    p_seen: float,
    refresh_every: int,
) -> None:
    """Check the arguments of a face trace stream (see :func:`sample_face_streams`).

    Raises:
        ValueError: naming the first argument that is out of range.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    counts = (("num_traces", num_traces), ("horizon", horizon), ("refresh_every", refresh_every))
    for name, value in counts:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    check_seed(seed)
    if not (np.isfinite(segment_mean) and segment_mean >= 0.0):
        raise ValueError(f"segment_mean must be a finite number >= 0, got {segment_mean!r}")
    if not 0.0 <= p_seen <= 1.0:
        raise ValueError(f"p_seen must lie in [0, 1], got {p_seen!r}")


def sample_face_streams(
    data: FaceEmbeddings,
    *,
    split: str,
    num_traces: int,
    horizon: int = FacesConfig.horizon,
    seed: int = 0,
    segment_mean: float = FacesConfig.segment_mean,
    p_seen: float = FacesConfig.p_seen,
    refresh_every: int = FacesConfig.refresh_every,
) -> FaceStreams:
    """Draw which identity and image every step of every trace shows.

    :func:`generate_face_traces` with the same arguments builds its bank from exactly these
    streams, so this is how to get per-step identities and seen flags of a bank.

    Args:
        data: the face embeddings.
        split: ``"train"`` or ``"val"`` (replay train-split images) or ``"test"`` (test-split
            images, so test faces are disjoint from everything the models were fitted on).
        num_traces: ``N``.
        horizon: ``T``.
        seed: with ``split``, selects the random stream; splits never share a stream.
        segment_mean: segment lengths are ``Poisson(segment_mean) + 1``.
        p_seen: probability that a segment shows a seen identity. Identities are uniform within
            their group among those with images in the split; if one group has none, every segment
            comes from the other.
        refresh_every: a new image of the same identity every this many steps of a segment.

    Returns:
        The streams, all arrays ``[num_traces, horizon]``.
    """
    check_trace_args(split, num_traces, horizon, seed, segment_mean, p_seen, refresh_every)
    image_split = "test" if split == "test" else "train"
    pool = data.rows(image_split)
    pool = pool[np.argsort(data.identity[pool], kind="stable")]
    counts = np.bincount(data.identity[pool], minlength=data.num_identities)
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]])
    present = counts > 0
    seen_ids = np.flatnonzero(present & data.identity_seen)
    unseen_ids = np.flatnonzero(present & ~data.identity_seen)
    if len(seen_ids) == 0 and len(unseen_ids) == 0:
        raise ValueError(f"no {image_split!r} images to build {split!r} traces from")

    n, t_len = int(num_traces), int(horizon)
    rng = random_stream(int(seed), STREAM_TRACES, SPLIT_STREAM_KEYS[split])
    # Draw every array in full and in a fixed order, so the streams depend only on the arguments.
    lengths = rng.poisson(segment_mean, size=(n, t_len)) + 1
    seen_draw = rng.random((n, t_len)) < p_seen
    seen_pick = rng.integers(0, max(len(seen_ids), 1), size=(n, t_len))
    unseen_pick = rng.integers(0, max(len(unseen_ids), 1), size=(n, t_len))
    image_u = rng.random((n, t_len))

    if len(unseen_ids) == 0:
        seen_draw[:] = True
    elif len(seen_ids) == 0:
        seen_draw[:] = False
    seg_identity = np.where(
        seen_draw,
        seen_ids[seen_pick] if len(seen_ids) else 0,
        unseen_ids[unseen_pick] if len(unseen_ids) else 0,
    )

    # At most T segments fit in T steps (lengths >= 1), so T drawn lengths always cover a trace.
    starts = np.cumsum(lengths, axis=1) - lengths
    segment_start = np.zeros((n, t_len), dtype=bool)
    rows, cols = np.nonzero(starts < t_len)
    segment_start[rows, starts[rows, cols]] = True
    segment = np.cumsum(segment_start, axis=1) - 1
    identity = np.take_along_axis(seg_identity, segment, axis=1).astype(np.int64)
    offset = np.arange(t_len) - np.take_along_axis(starts, segment, axis=1)
    refresh = offset % int(refresh_every) == 0

    # Image of each step if it were a refresh step: uniform over the identity's pool (the min
    # guards against u * count rounding up to count).
    within = np.minimum((image_u * counts[identity]).astype(np.int64), counts[identity] - 1)
    candidate = pool[offsets[identity] + within]
    last_refresh = np.maximum.accumulate(np.where(refresh, np.arange(t_len), 0), axis=1)
    image = np.take_along_axis(candidate, last_refresh, axis=1).astype(np.int64)
    return FaceStreams(
        identity=identity,
        seen=data.identity_seen[identity],
        image=image,
        segment_start=segment_start,
        refresh=refresh,
    )


def generate_face_traces(
    data: FaceEmbeddings,
    robot: FaceModel,
    *,
    split: str,
    num_traces: int,
    horizon: int = FacesConfig.horizon,
    seed: int = 0,
    segment_mean: float = FacesConfig.segment_mean,
    p_seen: float = FacesConfig.p_seen,
    refresh_every: int = FacesConfig.refresh_every,
    cloud: str = FacesConfig.cloud,
    cloud_model: FaceModel | None = None,
) -> TraceBank:
    """Build a bank of face traces (streams from :func:`sample_face_streams`).

    Every image shown is classified once by the robot (and cloud) model and the answers are
    indexed, so building a bank costs little more than the indexing.

    Args:
        data: the face embeddings.
        robot: the robot's model (usually a :class:`RobotModel`).
        split, num_traces, horizon, seed, segment_mean, p_seen, refresh_every: see
            :func:`sample_face_streams`.
        cloud: ``"ground-truth"`` (prediction = label, confidence 1, as in the published code;
            ``"oracle"`` is its old spelling) or ``"svm-all"`` (an SVM fitted on every
            train-split image of every identity).
        cloud_model: a fitted cloud model for ``"svm-all"`` (when omitted, one is fitted here
            with the robot's ``C`` and seed).

    Returns:
        The bank, with feature ``frame_diff`` (squared distance between the current and previous
        embedding over 4, 0 at ``t = 0``), the embeddings and ``num_classes = K``.
    """
    cloud = cloud_model_name(cloud)
    if cloud == "ground-truth" and cloud_model is not None:
        raise ValueError("cloud_model is only used with cloud='svm-all'")
    streams = sample_face_streams(
        data, split=split, num_traces=num_traces, horizon=horizon, seed=seed,
        segment_mean=segment_mean, p_seen=p_seen, refresh_every=refresh_every,
    )
    # Classify each image shown once and index the answers (a user's file may hold many images
    # that no trace shows).
    used, step_index = np.unique(streams.image, return_inverse=True)
    step_index = step_index.reshape(streams.image.shape)
    used_emb = data.embedding[used]
    robot_pred, robot_conf = robot.predict(used_emb)
    if cloud == "ground-truth":
        cloud_pred = data.identity[used]
        cloud_conf = np.ones(len(used), dtype=np.float32)
    else:
        if cloud_model is None:
            robot_c, robot_seed = getattr(robot, "c", 1.0), getattr(robot, "seed", 0)
            cloud_model = CloudSVM(data, c=robot_c, seed=robot_seed)
        cloud_pred, cloud_conf = cloud_model.predict(used_emb)

    embedding = np.ascontiguousarray(used_emb[step_index])
    frame_diff = np.zeros(streams.image.shape, dtype=np.float32)
    for lo in range(0, len(embedding), 512):  # chunks bound the temporary difference array
        step = embedding[lo : lo + 512, 1:] - embedding[lo : lo + 512, :-1]
        # Exactly 0 when the same image is shown again (the difference is exactly zero).
        frame_diff[lo : lo + 512, 1:] = np.einsum("ntd,ntd->nt", step, step) / 4.0
    np.clip(frame_diff, 0.0, 1.0, out=frame_diff)

    provenance: dict[str, Any] = {
        "generator": GENERATOR,
        "version": VERSION,
        "seed": int(seed),
        "split": split,
        "image_split": "test" if split == "test" else "train",
        "num_traces": int(num_traces),
        "horizon": int(horizon),
        "segment_mean": float(segment_mean),
        "p_seen": float(p_seen),
        "refresh_every": int(refresh_every),
        "cloud": cloud,
        "data": jsonable(data.source),
    }
    if hasattr(robot, "describe"):
        provenance["robot"] = jsonable(robot.describe())
    if cloud_model is not None and hasattr(cloud_model, "describe"):
        provenance["cloud_model"] = jsonable(cloud_model.describe())

    def grid(values: np.ndarray, dtype: type) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(np.asarray(values)[step_index], dtype=dtype))

    return TraceBank(
        label=grid(data.identity[used], np.int64),
        robot_pred=grid(robot_pred, np.int64),
        robot_conf=grid(robot_conf, np.float32),
        cloud_pred=grid(cloud_pred, np.int64),
        cloud_conf=grid(cloud_conf, np.float32),
        features=torch.from_numpy(frame_diff[:, :, None]),
        feature_names=("frame_diff",),
        num_classes=data.num_identities,
        embedding=torch.from_numpy(embedding),
        distance_scale=4.0,
        trace_ids=torch.arange(int(num_traces), dtype=torch.int64),
        provenance=provenance,
    )
