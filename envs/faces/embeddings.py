"""Face embeddings: the synthetic generator, its calibration, and users' embeddings files.

The paper's synthetic face stream replays FaceNet (OpenFace) embeddings of 12 public figures (573
images, 128-d, unit norm); that data set is not ours to ship, so offbench generates its own
unit-norm 128-d identity clusters, calibrated to the statistics measured on the original data (the
"reference" column below), for a robot model trained the way the published code did
(:mod:`offbench.envs.faces.models`). Users can replace the synthetic embeddings with their own
file (:func:`load_face_embeddings`; :meth:`FaceEmbeddings.to_parquet` writes that format).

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
images per class. 22 images per seen identity reproduce the reference's 0.79; with 10 the mean
is about 0.60 (unseen 0.30). The reference's figure thus suggests the published code was
training on (nearly) all of its ~24 train images per identity, so the default is 22 of 24.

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
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.special import ndtri

from offbench.atomic import atomic_write
from offbench.envs.faces.config import FaceDataConfig, jsonable
from offbench.envs.faces.seeding import STREAM_EMBEDDINGS, random_stream

__all__ = [
    "FaceEmbeddings",
    "IMAGE_SPLITS",
    "EMB_PREFIX",
    "generate_face_embeddings",
    "load_face_embeddings",
]

#: Splits of the image set ("train" and "val" traces replay train images, "test" traces test ones).
IMAGE_SPLITS = ("train", "test")
#: Prefix of the numeric embedding columns of an embeddings file (``emb_0, emb_1, ...``).
EMB_PREFIX = "emb_"


def _stratified_uniform(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` draws in [0, 1), one per equal-width bin, in random order (less seed-to-seed spread)."""
    u = (np.arange(n) + rng.random(n)) / max(n, 1)
    rng.shuffle(u)
    return u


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
            The path written (atomically: a reader never sees a partial file).

        Raises:
            ValueError: if ``path`` is a directory.
        """
        path = Path(path)
        arrays: dict[str, pa.Array] = {"identity": pa.array(self.identity, type=pa.int64())}
        if self.identity_names is not None:
            arrays["identity_name"] = pa.array([self.identity_names[k] for k in self.identity])
        arrays["split"] = pa.array(self.split.tolist(), type=pa.string())
        arrays["seen"] = pa.array(self.seen, type=pa.bool_())
        flat = pa.array(self.embedding.reshape(-1), type=pa.float32())
        arrays["embedding"] = pa.FixedSizeListArray.from_arrays(flat, self.dim)
        if path.is_dir():
            raise ValueError(f"{path} is a directory; give the embeddings file's name")
        table = pa.table(arrays)
        return atomic_write(path, lambda tmp: pq.write_table(table, tmp))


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
    rng = random_stream(cfg.seed, STREAM_EMBEDDINGS)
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
        source={"kind": "synthetic", "config": jsonable(asdict(cfg))},
    )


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
    suffix = name[len(EMB_PREFIX) :]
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

    emb_cols = sorted((c for c in frame.columns if str(c).startswith(EMB_PREFIX)), key=_emb_sort_key)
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
