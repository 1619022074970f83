"""Synthetic (or user-supplied) face embeddings, the robot's SVM and the face trace banks.

The paper's synthetic face stream replays FaceNet embeddings of 12 public figures; that data set is
not ours to ship, so offbench generates its own unit-norm 128-d identity clusters, calibrated to the
statistics REFERENCE.md records for the original data, and trains the robot's model on them the
way the published code did: a linear SVC with libsvm's probability estimates. Users can replace the
synthetic embeddings with their own file (:func:`load_face_embeddings`).

Generator (:func:`generate_face_embeddings`). Every image is
``normalise(mean_weight * m + identity_weight * c_k + s_i * z / sqrt(dim))`` with

- ``m`` a shared mean direction (real face embeddings are not centred: it sets how far apart
  identities are on average);
- ``c_k`` the unit centre of identity ``k``, built as a "look-alike" tree from orthonormal fresh
  directions ``u_k`` (all orthogonal to ``m``): seen identity ``k > 0`` mixes ``u_k`` with the
  centre of a random earlier seen identity, ``c_k = normalise(sqrt(1 - r) u_k + sqrt(r)
  c_parent)``, and every unseen identity does the same with a random seen parent. The few close
  pairs this makes give the between-identity distances their left skew, and an unseen face that
  resembles a known one is why the robot is moderately (not uniformly) confident on strangers.
  The weights ``r`` are stratified over their range (one draw per equal-width bin, shuffled) so
  that the statistics vary less with the seed;
- ``s_i = noise_weight * g_k * exp(noise_spread * n_i)``, ``n_i ~ N(0, 1)``: a per-image noise
  level (pose, lighting), log-normal so that a few outlier images give the within-identity
  distances their right skew, times a per-identity factor ``g_k`` (stratified log-normal with
  spread ``identity_noise_spread``: some people vary more than others);
- ``z ~ N(0, I_dim)``.

The robot's confidence is set mostly by libsvm's Platt scaling, which is fitted by an internal
5-fold cross-validation: on separable clusters its probabilities grow with the number of training
images per class. 22 images per seen identity reproduce the reference's 0.79; with 10 the mean is
about 0.60 (unseen 0.30). The reference's figure thus suggests the published code was training on
(nearly) all of its ~24 train images per identity, so the default is 22 of 24.

Calibration (default :class:`FaceDataConfig`: 12 identities, 10 seen, 48 images each, 24 train /
24 test, ``mean_weight=0.17, identity_weight=1.0, noise_weight=0.445, noise_spread=0.51,
identity_noise_spread=0.23, lookalike_seen=(0.01, 0.51), lookalike_unseen=(0.15, 0.40),
robot_train_images=22, svm_c=1.0``), measured over all 576 images (pairs of distinct images for
the distances; "seen" confidence over the train and test images of the seen identities):

=============================================  ================  ================  ===============
statistic                                      reference         seed 0 (default)  seeds 0-19
=============================================  ================  ================  ===============
squared distance within identity, mean/median  0.43 / 0.37       0.427 / 0.362     0.432 / 0.369
squared distance between identities            1.69 / 1.77       1.704 / 1.800     1.694 / 1.778
robot accuracy train-seen / test-seen          1.000 / 0.996     1.000 / 1.000     1.000 / 0.999
robot accuracy unseen                          0                 0                 0
robot confidence seen, mean +- sd              0.79 +- 0.10      0.779 +- 0.074    0.786 +- 0.072
robot confidence seen, median                  0.81              0.792             0.799
robot confidence unseen, mean +- sd            0.37 +- 0.09      0.350 +- 0.057    0.373 +- 0.083
robot confidence unseen, median / max          0.35 / 0.66       0.348 / 0.459     0.361 / 0.532
=============================================  ================  ================  ===============

(The last column averages each statistic over seeds 0-19; across seeds the sd of the distance means
is 0.013 (within) and 0.022 (between), of the seen confidence mean 0.007 and of the unseen
confidence mean 0.048: with only two unseen identities that one depends on whom they resemble.)
What does not match: the spread of the seen confidence is about 0.07 rather than 0.10 (0.09 on the
test split alone, 0.04 on the train split the SVM was fitted on), the test-seen accuracy is usually
100% rather than 99.6%, and the largest unseen confidence is about 0.45-0.65 depending on the seed
(0.46 for the default) rather than 0.66.

Traces (:func:`generate_face_traces`) follow the published code's stream: a new identity whenever
the current segment ends, segment lengths ``Poisson(segment_mean) + 1``, the identity seen with
probability ``p_seen`` and uniform within its group, and a new image of the same identity every
``refresh_every`` steps counted from the segment start, drawn with replacement from that
identity's images of the split. Unlike the published code, test traces use only test-split images,
the streams of the three splits come from disjoint seeds, and nothing depends on the interpreter's
hash seed or global RNG state.

sklearn note: scikit-learn 1.9 deprecates ``SVC(probability=True)`` (removal planned for 1.11).
Its recommended replacement, ``CalibratedClassifierCV``, calibrates one-vs-rest and gives unseen
faces a confidence of about 0.8 instead of the reference's 0.37, so offbench keeps libsvm's
pairwise-coupled probabilities, silences that one warning and needs ``scikit-learn < 1.11``.
"""

from __future__ import annotations

import functools
import hashlib
import re
import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from scipy.special import ndtri
from sklearn.svm import SVC

from .traces import TraceBank

__all__ = [
    "FaceDataConfig",
    "FaceEmbeddings",
    "FaceStreams",
    "FaceModel",
    "RobotModel",
    "CloudSVM",
    "CLOUD_MODELS",
    "IMAGE_SPLITS",
    "TRACE_SPLITS",
    "generate_face_embeddings",
    "load_face_embeddings",
    "train_cloud_svm",
    "sample_face_streams",
    "generate_face_traces",
    "build_face_data",
    "build_face_banks",
]

#: Splits of the image set.
IMAGE_SPLITS = ("train", "test")
#: Splits of the trace banks; "train" and "val" traces replay train-split images.
TRACE_SPLITS = ("train", "val", "test")
#: Cloud model options: ground truth (the published code's human oracle) or an SVM on all
#: identities' train images.
CLOUD_MODELS = ("oracle", "svm-all")

_GENERATOR = "offbench.faces"
_VERSION = 1

# Spawn keys of the independent random streams. Fixed integers (never ``hash()``), so a seed
# means the same numbers in every process.
_STREAM_EMBEDDINGS = 1
_STREAM_ROBOT_ROWS = 2
_STREAM_ROBOT_SVC = 3
_STREAM_CLOUD_SVC = 4
_STREAM_TRACES = 5
_SPLIT_CODES = {"train": 0, "val": 1, "test": 2}

_EMB_PREFIX = "emb_"


def _rng(seed: int, *key: int) -> np.random.Generator:
    """A generator for one named stream of ``seed`` (streams with different keys are disjoint)."""
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=key))


def _svc_seed(seed: int, stream: int) -> int:
    """An ``int`` random_state for libsvm's internal cross-validation, derived from ``seed``."""
    state = np.random.SeedSequence(entropy=seed, spawn_key=(stream,)).generate_state(1)
    return int(state[0] & 0x7FFFFFFF)


def _check_seed(seed: Any, name: str = "seed") -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {seed!r}")
    return int(seed)


def _stratified_uniform(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` draws in [0, 1), one per equal-width bin, in random order (less seed-to-seed spread)."""
    u = (np.arange(n) + rng.random(n)) / max(n, 1)
    rng.shuffle(u)
    return u


# ---------------------------------------------------------------------------------------- config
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
        _check_seed(self.seed)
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


# ------------------------------------------------------------------------------------ embeddings
@dataclass(eq=False)
class FaceEmbeddings:
    """A set of face images as embeddings, one row per image.

    Attributes:
        identity: ``[n]`` int64 identity ids ``0..K-1`` (every id has at least one image).
        split: ``[n]`` str, ``"train"`` or ``"test"``.
        seen: ``[n]`` bool, whether the image's identity is one the robot is trained on (constant
            per identity).
        embedding: ``[n, dim]`` float32, re-normalised to unit norm on construction.
        identity_names: optional names of the identities, ``identity_names[k]`` for id ``k``.
        source: where the data came from (JSON-serialisable; copied into trace provenance).
    """

    identity: np.ndarray
    split: np.ndarray
    seen: np.ndarray
    embedding: np.ndarray
    identity_names: tuple[str, ...] | None = None
    source: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        identity = np.asarray(self.identity)
        if identity.ndim != 1 or len(identity) == 0:
            raise ValueError("identity must be a non-empty 1-d array")
        if not np.issubdtype(identity.dtype, np.integer):
            raise ValueError(f"identity must hold integers, got dtype {identity.dtype}")
        n = len(identity)
        identity = identity.astype(np.int64)
        ids = np.unique(identity)
        if ids[0] != 0 or not np.array_equal(ids, np.arange(len(ids))):
            raise ValueError(f"identity ids must be 0..K-1 with every id present, got {ids.tolist()}")
        split = np.asarray(self.split).astype(str)
        seen = np.asarray(self.seen)
        embedding = np.asarray(self.embedding, dtype=np.float64)
        if split.shape != (n,) or seen.shape != (n,):
            raise ValueError(f"identity, split and seen must have the same length ({n})")
        if embedding.ndim != 2 or embedding.shape[0] != n or embedding.shape[1] < 1:
            raise ValueError(f"embedding must be [{n}, dim], got shape {embedding.shape}")
        bad = sorted(set(np.unique(split).tolist()) - set(IMAGE_SPLITS))
        if bad:
            raise ValueError(f"split values must be 'train' or 'test', got {bad}")
        if seen.dtype != np.bool_:
            raise ValueError(f"seen must be boolean, got dtype {seen.dtype}")
        per_identity = np.zeros(len(ids), dtype=np.int64)
        np.add.at(per_identity, identity, seen.astype(np.int64))
        counts = np.bincount(identity, minlength=len(ids))
        mixed = np.flatnonzero((per_identity > 0) & (per_identity < counts))
        if len(mixed):
            raise ValueError(f"seen must be constant per identity; identities {mixed.tolist()} mix both")
        if not np.isfinite(embedding).all():
            raise ValueError("embedding contains NaN or infinite values")
        norms = np.linalg.norm(embedding, axis=1)
        if (norms <= 1e-12).any():
            raise ValueError(f"embedding rows {np.flatnonzero(norms <= 1e-12)[:5].tolist()} are zero")
        if self.identity_names is not None:
            names = tuple(str(name) for name in self.identity_names)
            if len(names) != len(ids):
                raise ValueError(f"{len(names)} identity names for {len(ids)} identities")
            self.identity_names = names
        self.identity = identity
        self.split = split
        self.seen = seen
        self.embedding = (embedding / norms[:, None]).astype(np.float32)

    @property
    def num_images(self) -> int:
        """Number of images ``n``."""
        return int(len(self.identity))

    @property
    def num_identities(self) -> int:
        """Number of identities ``K`` (the number of label values)."""
        return int(self.identity.max()) + 1

    @property
    def dim(self) -> int:
        """Embedding dimension."""
        return int(self.embedding.shape[1])

    @property
    def identity_seen(self) -> np.ndarray:
        """``[K]`` bool: whether each identity is seen."""
        out = np.zeros(self.num_identities, dtype=bool)
        out[self.identity[self.seen]] = True
        return out

    def rows(self, split: str | None = None, *, seen: bool | None = None) -> np.ndarray:
        """Row indices of the images in ``split`` (and of seen / unseen identities), ascending."""
        mask = np.ones(self.num_images, dtype=bool)
        if split is not None:
            if split not in IMAGE_SPLITS:
                raise ValueError(f"split must be one of {IMAGE_SPLITS}, got {split!r}")
            mask &= self.split == split
        if seen is not None:
            mask &= self.seen == bool(seen)
        return np.flatnonzero(mask)

    def to_frame(self) -> pd.DataFrame:
        """One row per image: ``identity, [identity_name,] split, seen, embedding`` (a list column)."""
        columns: dict[str, Any] = {"identity": self.identity}
        if self.identity_names is not None:
            columns["identity_name"] = np.asarray(self.identity_names, dtype=object)[self.identity]
        columns["split"] = self.split.astype(object)
        columns["seen"] = self.seen
        columns["embedding"] = list(self.embedding)
        return pd.DataFrame(columns)

    def to_parquet(self, path: str | Path) -> Path:
        """Write the embeddings in the format :func:`load_face_embeddings` reads.

        Columns: ``identity`` (int64), ``identity_name`` (only when names are known), ``split``
        (``"train"``/``"test"``), ``seen`` (bool) and ``embedding`` (a fixed-size list of float32).

        Returns:
            The path written.
        """
        path = Path(path)
        arrays: dict[str, pa.Array] = {"identity": pa.array(self.identity, type=pa.int64())}
        if self.identity_names is not None:
            arrays["identity_name"] = pa.array([self.identity_names[k] for k in self.identity])
        arrays["split"] = pa.array(self.split.tolist(), type=pa.string())
        arrays["seen"] = pa.array(self.seen, type=pa.bool_())
        flat = pa.array(self.embedding.reshape(-1), type=pa.float32())
        arrays["embedding"] = pa.FixedSizeListArray.from_arrays(flat, self.dim)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(arrays), path)
        return path


def generate_face_embeddings(cfg: FaceDataConfig | None = None) -> FaceEmbeddings:
    """Generate the synthetic face embeddings (see the module docstring for the model).

    Rows are ordered by identity; within an identity the first ``train_images_per_identity``
    images are the train split (the images are exchangeable, so this is a random split).

    Args:
        cfg: generator parameters; the default reproduces the reference's statistics.

    Returns:
        The embeddings, with identities ``0..num_seen-1`` seen.
    """
    cfg = cfg or FaceDataConfig()
    rng = _rng(cfg.seed, _STREAM_EMBEDDINGS)
    k_all, k_seen, dim = cfg.num_identities, cfg.num_seen, cfg.dim

    mean_dir = rng.standard_normal(dim)
    mean_dir /= np.linalg.norm(mean_dir)
    # Fresh identity directions: Gram-Schmidt of Gaussian draws against the mean and each other
    # (QR with the signs fixed), so that all similarity between identities comes from mean_weight
    # and the look-alike tree rather than from chance overlaps, which would add seed-to-seed
    # spread. A dimension too small for K + 1 orthogonal directions keeps the chance overlaps.
    fresh = rng.standard_normal((k_all, dim))
    if k_all + 1 <= dim:
        q, r = np.linalg.qr(np.column_stack([mean_dir, fresh.T]))
        fresh = (q * np.sign(np.diag(r)))[:, 1:].T
    else:
        fresh -= np.outer(fresh @ mean_dir, mean_dir)
    fresh /= np.linalg.norm(fresh, axis=1, keepdims=True)

    lo, hi = cfg.lookalike_seen
    r_seen = lo + (hi - lo) * _stratified_uniform(rng, k_seen - 1)
    lo, hi = cfg.lookalike_unseen
    r_unseen = lo + (hi - lo) * _stratified_uniform(rng, k_all - k_seen)
    centres = fresh.copy()
    for k in range(1, k_all):
        if k < k_seen:
            parent, r = int(rng.integers(0, k)), r_seen[k - 1]
        else:
            parent, r = int(rng.integers(0, k_seen)), r_unseen[k - k_seen]
        mixed = np.sqrt(1.0 - r) * fresh[k] + np.sqrt(r) * centres[parent]
        centres[k] = mixed / np.linalg.norm(mixed)

    n_per = cfg.images_per_identity
    identity = np.repeat(np.arange(k_all, dtype=np.int64), n_per)
    identity_factor = np.exp(cfg.identity_noise_spread * ndtri(_stratified_uniform(rng, k_all)))
    level = cfg.noise_weight * identity_factor[identity] * np.exp(
        cfg.noise_spread * rng.standard_normal(len(identity))
    )
    noise = rng.standard_normal((len(identity), dim)) / np.sqrt(dim)
    x = cfg.mean_weight * mean_dir + cfg.identity_weight * centres[identity] + level[:, None] * noise

    in_identity = np.tile(np.arange(n_per), k_all)
    split = np.where(in_identity < cfg.train_images_per_identity, "train", "test")
    return FaceEmbeddings(
        identity=identity,
        split=split,
        seen=identity < k_seen,
        embedding=x,
        source={"kind": "synthetic", "config": _jsonable(asdict(cfg))},
    )


def _jsonable(value: Any) -> Any:
    """``value`` with tuples as lists and numpy scalars as Python numbers (for JSON metadata)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _parse_seen(column: pd.Series, source: str) -> np.ndarray:
    if pd.api.types.is_bool_dtype(column.dtype):
        return column.to_numpy(dtype=bool)
    if pd.api.types.is_integer_dtype(column.dtype) and column.isin([0, 1]).all():
        return column.to_numpy() == 1
    text = column.astype(str).str.strip().str.lower()
    truthy, falsy = {"true", "1", "yes"}, {"false", "0", "no"}
    bad = sorted(set(text) - truthy - falsy)
    if bad:
        raise ValueError(f"{source}: column 'seen' must be boolean, got values {bad[:5]}")
    return text.isin(truthy).to_numpy()


def _parse_vector(value: Any) -> np.ndarray:
    # A CSV stores a list column as text such as "[0.1, 0.2, ...]".
    if isinstance(value, str):
        parts = [p for p in re.split(r"[\s,;]+", value.strip().strip("[]()")) if p]
        return np.asarray([float(p) for p in parts], dtype=np.float64)
    return np.asarray(value, dtype=np.float64).reshape(-1)


def _emb_sort_key(name: str) -> tuple[int, int | str]:
    suffix = name[len(_EMB_PREFIX) :]
    return (0, int(suffix)) if suffix.isdigit() else (1, suffix)


def load_face_embeddings(path: str | Path) -> FaceEmbeddings:
    """Read a user's face embeddings from a Parquet or CSV file.

    One row per image with the columns ``identity`` (integers, or names), ``split`` (``"train"``
    or ``"test"``), ``seen`` (boolean, constant per identity) and the embedding, either as a list
    column ``embedding`` or as numeric columns ``emb_0, emb_1, ...``. An optional
    ``identity_name`` column names integer identities. Identities that are not already
    ``0..K-1`` are renumbered in sorted order (their original values become the names). Rows are
    re-normalised to unit norm. :meth:`FaceEmbeddings.to_parquet` writes this format.

    Args:
        path: a ``.parquet`` / ``.pq`` or ``.csv`` file.

    Returns:
        The embeddings.

    Raises:
        ValueError: naming the missing column or the invalid values found.
    """
    path = Path(path)
    source = str(path)
    if not path.exists():
        raise ValueError(f"face embeddings file not found: {path}")
    suffix = path.suffix.lower()
    if suffix not in (".parquet", ".pq", ".csv"):
        raise ValueError(f"{source}: unknown file type {suffix!r} (use .parquet or .csv)")
    try:
        frame = pd.read_csv(path) if suffix == ".csv" else pd.read_parquet(path)
    except Exception as exc:  # the readers raise many types for a corrupt file
        raise ValueError(f"{source}: cannot read the file: {exc}") from exc
    if len(frame) == 0:
        raise ValueError(f"{source}: no rows")
    for column in ("identity", "split", "seen"):
        if column not in frame.columns:
            raise ValueError(f"{source}: missing column {column!r}")
        if frame[column].isna().any():
            raise ValueError(f"{source}: missing values in column {column!r}")

    emb_cols = sorted((c for c in frame.columns if str(c).startswith(_EMB_PREFIX)), key=_emb_sort_key)
    if "embedding" in frame.columns and emb_cols:
        raise ValueError(
            f"{source}: give the embedding either as column 'embedding' or as 'emb_*' columns, not both"
        )
    if "embedding" in frame.columns:
        try:
            vectors = [_parse_vector(v) for v in frame["embedding"]]
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source}: column 'embedding' must hold numeric lists: {exc}") from exc
        widths = sorted({len(v) for v in vectors})
        if len(widths) != 1 or widths[0] == 0:
            raise ValueError(f"{source}: column 'embedding' has rows of different lengths {widths[:5]}")
        embedding = np.stack(vectors)
    elif emb_cols:
        bad = [c for c in emb_cols if not pd.api.types.is_numeric_dtype(frame[c].dtype)]
        if bad:
            raise ValueError(f"{source}: embedding columns must be numeric, got {bad[:5]}")
        embedding = frame[emb_cols].to_numpy(dtype=np.float64)
    else:
        raise ValueError(
            f"{source}: missing column 'embedding' (or numeric 'emb_0', 'emb_1', ... columns)"
        )
    if not np.isfinite(embedding).all():
        rows = np.flatnonzero(~np.isfinite(embedding).all(axis=1))
        raise ValueError(
            f"{source}: embedding has missing or non-finite values in rows {rows[:5].tolist()}"
        )

    split = frame["split"].astype(str).to_numpy()
    bad = sorted(set(split.tolist()) - set(IMAGE_SPLITS))
    if bad:
        raise ValueError(f"{source}: column 'split' must be 'train' or 'test', got {bad[:5]}")
    seen = _parse_seen(frame["seen"], source)

    raw_identity = frame["identity"]
    if pd.api.types.is_float_dtype(raw_identity.dtype) and (raw_identity % 1 == 0).all():
        # CSV readers turn integer columns into floats easily; whole numbers are still ids.
        raw_identity = raw_identity.astype(np.int64)
    names: tuple[str, ...] | None = None
    if pd.api.types.is_integer_dtype(raw_identity.dtype):
        values = raw_identity.to_numpy(dtype=np.int64)
        uniq = np.unique(values)
        if np.array_equal(uniq, np.arange(len(uniq))):
            identity = values
        else:
            identity = np.searchsorted(uniq, values)
            names = tuple(str(v) for v in uniq)
    else:
        text = raw_identity.astype(str).to_numpy()
        uniq = np.unique(text)
        identity = np.searchsorted(uniq, text)
        names = tuple(uniq.tolist())
    if "identity_name" in frame.columns:
        pairs = pd.DataFrame({"id": identity, "name": frame["identity_name"].astype(str)})
        per_id = pairs.drop_duplicates().groupby("id")["name"]
        if (per_id.size() > 1).any():
            raise ValueError(f"{source}: column 'identity_name' must be constant per identity")
        names = tuple(per_id.first().sort_index().tolist())

    seen_train = np.unique(identity[seen & (split == "train")])
    if len(seen_train) == 0:
        raise ValueError(f"{source}: needs at least one seen identity with 'train' images")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    try:
        return FaceEmbeddings(
            identity=identity.astype(np.int64),
            split=split,
            seen=seen,
            embedding=embedding,
            identity_names=names,
            source={"kind": "file", "path": str(path.resolve()), "sha256": digest},
        )
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from exc


# -------------------------------------------------------------------------------------- models
class FaceModel(Protocol):
    """Anything that maps embeddings to ``(prediction, confidence)``."""

    def predict(self, embedding: np.ndarray | torch.Tensor) -> tuple[np.ndarray, np.ndarray]: ...


def _fit_probability_svc(x: np.ndarray, y: np.ndarray, c: float, random_state: int) -> SVC:
    """A linear SVC with libsvm's (Platt + pairwise coupling) probability estimates."""
    try:
        svc = SVC(kernel="linear", C=c, probability=True, random_state=random_state)
    except TypeError as exc:  # scikit-learn >= 1.11 removed the parameter
        raise RuntimeError(
            "offbench's face models need SVC(probability=True), which this scikit-learn no longer "
            "has; install scikit-learn < 1.11"
        ) from exc
    with warnings.catch_warnings():
        # Deprecated in scikit-learn 1.9; its replacement calibrates differently (module docstring).
        warnings.filterwarnings("ignore", message=r".*`probability` parameter", category=FutureWarning)
        svc.fit(x, y)
    return svc


def _as_matrix(embedding: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(embedding, torch.Tensor):
        embedding = embedding.detach().cpu().numpy()
    x = np.asarray(embedding, dtype=np.float64)
    return x.reshape(1, -1) if x.ndim == 1 else x


class _SVMModel:
    """Shared prediction code of the robot's and the cloud's SVM."""

    svc: SVC

    @property
    def classes(self) -> np.ndarray:
        """The identity ids the SVM knows (``int64``)."""
        return self.svc.classes_.astype(np.int64)

    def predict(self, embedding: np.ndarray | torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Classify embeddings.

        The prediction is the class of largest probability (libsvm's own ``predict`` can disagree
        with its probabilities; taking the argmax keeps the confidence the probability of the
        label output).

        Args:
            embedding: ``[n, dim]`` (or ``[dim]``) array or tensor.

        Returns:
            ``(pred, conf)``: ``[n]`` int64 identity ids and ``[n]`` float32 max probabilities.
        """
        x = _as_matrix(embedding)
        if x.shape[0] == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float32)
        proba = self.svc.predict_proba(x)
        best = proba.argmax(axis=1)
        conf = np.clip(proba[np.arange(len(best)), best], 0.0, 1.0)
        return self.classes[best], conf.astype(np.float32)


class RobotModel(_SVMModel):
    """The robot's on-board face classifier: a linear SVC on train images of the seen identities.

    Its classes are the global identity ids of the seen identities, so it is always wrong on an
    unseen face.

    Args:
        data: the face embeddings.
        train_images: train-split images per seen identity to fit on (all of them if fewer).
        c: the SVC's ``C``.
        seed: picks the images and seeds libsvm's internal cross-validation.

    Attributes:
        svc: the fitted ``sklearn.svm.SVC``.
        train_rows: rows of ``data`` it was fitted on (ascending).
        random_state: the ``random_state`` given to the SVC.
    """

    def __init__(
        self, data: FaceEmbeddings, *, train_images: int = 22, c: float = 1.0, seed: int = 0
    ) -> None:
        seed = _check_seed(seed)
        is_int = isinstance(train_images, (int, np.integer)) and not isinstance(train_images, bool)
        if not is_int or train_images < 1:
            raise ValueError(f"train_images must be an integer >= 1, got {train_images!r}")
        rng = _rng(seed, _STREAM_ROBOT_ROWS)
        rows = []
        pool = data.rows("train", seen=True)
        for k in np.unique(data.identity[pool]):
            own = pool[data.identity[pool] == k]
            if len(own) > train_images:
                own = rng.choice(own, int(train_images), replace=False)
            rows.append(own)
        if len(rows) < 2:
            raise ValueError(
                f"the robot's SVM needs at least two seen identities with train images, got {len(rows)}"
            )
        self.train_rows = np.sort(np.concatenate(rows))
        self.train_images = int(train_images)
        self.c = float(c)
        self.seed = seed
        self.random_state = _svc_seed(seed, _STREAM_ROBOT_SVC)
        self.svc = _fit_probability_svc(
            data.embedding[self.train_rows], data.identity[self.train_rows], self.c, self.random_state
        )

    @classmethod
    def from_config(cls, data: FaceEmbeddings, cfg: FaceDataConfig) -> RobotModel:
        """The robot model with the config's training parameters."""
        return cls(data, train_images=cfg.robot_train_images, c=cfg.svm_c, seed=cfg.seed)

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable parameters (for provenance)."""
        return {
            "model": "SVC(kernel='linear', probability=True)",
            "train_images": self.train_images,
            "num_train": int(len(self.train_rows)),
            "C": self.c,
            "seed": self.seed,
            "random_state": self.random_state,
        }


class CloudSVM(_SVMModel):
    """The "svm-all" cloud model: a linear SVC with probabilities on every train-split image.

    Args:
        data: the face embeddings (needs train images of at least two identities).
        c: the SVC's ``C``.
        seed: seeds libsvm's internal cross-validation.
    """

    def __init__(self, data: FaceEmbeddings, *, c: float = 1.0, seed: int = 0) -> None:
        seed = _check_seed(seed)
        rows = data.rows("train")
        if len(np.unique(data.identity[rows])) < 2:
            raise ValueError("the cloud SVM needs train images of at least two identities")
        self.train_rows = rows
        self.c = float(c)
        self.seed = seed
        self.random_state = _svc_seed(seed, _STREAM_CLOUD_SVC)
        self.svc = _fit_probability_svc(
            data.embedding[rows], data.identity[rows], self.c, self.random_state
        )

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable parameters (for provenance)."""
        return {
            "model": "SVC(kernel='linear', probability=True)",
            "num_train": int(len(self.train_rows)),
            "C": self.c,
            "seed": self.seed,
            "random_state": self.random_state,
        }


def train_cloud_svm(data: FaceEmbeddings, *, c: float = 1.0, seed: int = 0) -> CloudSVM:
    """Fit the "svm-all" cloud model on all train-split images of all identities."""
    return CloudSVM(data, c=c, seed=seed)


# -------------------------------------------------------------------------------------- traces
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


def _check_trace_args(
    split: str,
    num_traces: int,
    horizon: int,
    seed: int,
    segment_mean: float,
    p_seen: float,
    refresh_every: int,
) -> None:
    if split not in TRACE_SPLITS:
        raise ValueError(f"split must be one of {TRACE_SPLITS}, got {split!r}")
    counts = (("num_traces", num_traces), ("horizon", horizon), ("refresh_every", refresh_every))
    for name, value in counts:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    _check_seed(seed)
    if not (np.isfinite(segment_mean) and segment_mean >= 0.0):
        raise ValueError(f"segment_mean must be a finite number >= 0, got {segment_mean!r}")
    if not 0.0 <= p_seen <= 1.0:
        raise ValueError(f"p_seen must lie in [0, 1], got {p_seen!r}")


def sample_face_streams(
    data: FaceEmbeddings,
    *,
    split: str,
    num_traces: int,
    horizon: int = 80,
    seed: int = 0,
    segment_mean: float = 7.0,
    p_seen: float = 0.6,
    refresh_every: int = 3,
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
    _check_trace_args(split, num_traces, horizon, seed, segment_mean, p_seen, refresh_every)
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
    rng = _rng(int(seed), _STREAM_TRACES, _SPLIT_CODES[split])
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
    horizon: int = 80,
    seed: int = 0,
    segment_mean: float = 7.0,
    p_seen: float = 0.6,
    refresh_every: int = 3,
    cloud: str = "oracle",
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
        cloud: ``"oracle"`` (prediction = label, confidence 1, as in the published code) or
            ``"svm-all"`` (an SVM fitted on every train-split image of every identity).
        cloud_model: a fitted cloud model for ``"svm-all"`` (when omitted, one is fitted here
            with the robot's ``C`` and seed).

    Returns:
        The bank, with feature ``frame_diff`` (squared distance between the current and previous
        embedding over 4, 0 at ``t = 0``), the embeddings and ``num_classes = K``.
    """
    if cloud not in CLOUD_MODELS:
        raise ValueError(f"cloud must be one of {CLOUD_MODELS}, got {cloud!r}")
    if cloud == "oracle" and cloud_model is not None:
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
    if cloud == "oracle":
        cloud_pred = data.identity[used]
        cloud_conf = np.ones(len(used), dtype=np.float32)
    else:
        if cloud_model is None:
            robot_c, robot_seed = getattr(robot, "c", 1.0), getattr(robot, "seed", 0)
            cloud_model = train_cloud_svm(data, c=robot_c, seed=robot_seed)
        cloud_pred, cloud_conf = cloud_model.predict(used_emb)

    embedding = np.ascontiguousarray(used_emb[step_index])
    frame_diff = np.zeros(streams.image.shape, dtype=np.float32)
    for lo in range(0, len(embedding), 512):  # chunks bound the temporary difference array
        step = embedding[lo : lo + 512, 1:] - embedding[lo : lo + 512, :-1]
        # Exactly 0 when the same image is shown again (the difference is exactly zero).
        frame_diff[lo : lo + 512, 1:] = np.einsum("ntd,ntd->nt", step, step) / 4.0
    np.clip(frame_diff, 0.0, 1.0, out=frame_diff)

    provenance: dict[str, Any] = {
        "generator": _GENERATOR,
        "version": _VERSION,
        "seed": int(seed),
        "split": split,
        "image_split": "test" if split == "test" else "train",
        "num_traces": int(num_traces),
        "horizon": int(horizon),
        "segment_mean": float(segment_mean),
        "p_seen": float(p_seen),
        "refresh_every": int(refresh_every),
        "cloud": cloud,
        "data": _jsonable(data.source),
    }
    if hasattr(robot, "describe"):
        provenance["robot"] = _jsonable(robot.describe())
    if cloud_model is not None and hasattr(cloud_model, "describe"):
        provenance["cloud_model"] = _jsonable(cloud_model.describe())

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


# ---------------------------------------------------------------------------------- convenience
_DEFAULT_SPLITS: Mapping[str, int] = {"train": 2000, "val": 100, "test": 100}


def _file_key(path: str | Path | None) -> tuple[str, int, int] | None:
    # Path, modification time and size: an edited file is reloaded, an unchanged one is cached.
    if path is None:
        return None
    resolved = Path(path).resolve()
    if not resolved.exists():
        raise ValueError(f"face embeddings file not found: {path}")
    stat = resolved.stat()
    return (str(resolved), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=8)
def _cached_face_data(
    cfg: FaceDataConfig, file_key: tuple[str, int, int] | None
) -> tuple[FaceEmbeddings, RobotModel]:
    data = generate_face_embeddings(cfg) if file_key is None else load_face_embeddings(file_key[0])
    return data, RobotModel.from_config(data, cfg)


@functools.lru_cache(maxsize=8)
def _cached_cloud_svm(cfg: FaceDataConfig, file_key: tuple[str, int, int] | None) -> CloudSVM:
    data, _ = _cached_face_data(cfg, file_key)
    return train_cloud_svm(data, c=cfg.svm_c, seed=cfg.seed)


def build_face_data(
    cfg: FaceDataConfig | None = None, *, embeddings_path: str | Path | None = None
) -> tuple[FaceEmbeddings, RobotModel]:
    """The face embeddings (generated from ``cfg``, or loaded) and the robot model fitted on them.

    Cached in-process; the returned objects are shared, so do not modify them.

    Args:
        cfg: data and robot parameters (with a file, only the robot's parameters and seed apply).
        embeddings_path: a user's embeddings file (see :func:`load_face_embeddings`).
    """
    return _cached_face_data(cfg or FaceDataConfig(), _file_key(embeddings_path))


@functools.lru_cache(maxsize=4)
def _cached_banks(
    cfg: FaceDataConfig,
    splits: tuple[tuple[str, int], ...],
    horizon: int,
    seed: int,
    file_key: tuple[str, int, int] | None,
    cloud: str,
    segment_mean: float,
    p_seen: float,
    refresh_every: int,
) -> tuple[tuple[str, TraceBank], ...]:
    data, robot = _cached_face_data(cfg, file_key)
    cloud_model = _cached_cloud_svm(cfg, file_key) if cloud == "svm-all" else None
    return tuple(
        (
            name,
            generate_face_traces(
                data, robot, split=name, num_traces=count, horizon=horizon, seed=seed,
                segment_mean=segment_mean, p_seen=p_seen, refresh_every=refresh_every,
                cloud=cloud, cloud_model=cloud_model,
            ),
        )
        for name, count in splits
    )


def build_face_banks(
    cfg: FaceDataConfig | None = None,
    *,
    splits: Mapping[str, int] | None = None,
    horizon: int = 80,
    seed: int = 0,
    embeddings_path: str | Path | None = None,
    cloud: str = "oracle",
    segment_mean: float = 7.0,
    p_seen: float = 0.6,
    refresh_every: int = 3,
) -> dict[str, TraceBank]:
    """Generate (or load) the embeddings, fit the robot and build one trace bank per split.

    Cached in-process on the arguments (and the embeddings file's path, size and modification
    time), so constructing many envs is cheap. The banks are shared between callers: do not modify
    their tensors in place.

    Args:
        cfg: data and robot parameters (default :class:`FaceDataConfig`).
        splits: traces per split, from ``"train"``, ``"val"``, ``"test"`` (default 2000 / 100 / 100).
        horizon: steps per trace.
        seed: seeds the traces (``cfg.seed`` seeds the data and the robot).
        embeddings_path: a user's embeddings file instead of the synthetic data.
        cloud: ``"oracle"`` or ``"svm-all"`` (see :func:`generate_face_traces`).
        segment_mean, p_seen, refresh_every: see :func:`sample_face_streams`.

    Returns:
        ``{split: bank}`` in the order of ``splits``.
    """
    cfg = cfg or FaceDataConfig()
    splits = _DEFAULT_SPLITS if splits is None else splits
    if not splits:
        raise ValueError("splits must name at least one split")
    items = []
    for name, count in splits.items():
        if name not in TRACE_SPLITS:
            raise ValueError(f"splits keys must be among {TRACE_SPLITS}, got {name!r}")
        items.append((name, count))
        _check_trace_args(name, count, horizon, seed, segment_mean, p_seen, refresh_every)
    if cloud not in CLOUD_MODELS:
        raise ValueError(f"cloud must be one of {CLOUD_MODELS}, got {cloud!r}")
    banks = _cached_banks(
        cfg, tuple(items), int(horizon), int(seed), _file_key(embeddings_path), cloud,
        float(segment_mean), float(p_seen), int(refresh_every),
    )
    return dict(banks)
