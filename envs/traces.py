"""Trace banks: the input streams an offloading env replays.

The stream x_0..x_{T-1} does not depend on the agent's actions, so every scenario generates (or
loads) its traces up front as tensors of shape ``[num_traces, T, ...]`` and the env only indexes
them. A :class:`TraceBank` holds, per trace and step, the ground-truth label, the robot model's and
the cloud model's prediction and confidence, the input features phi(x_t) and, optionally, an
embedding of the input that the env uses to measure how far the current input is from the one a
cached prediction was made on.

Banks round-trip through Parquet (one row per ``(trace_id, t)``) so that users can bring recorded
traces; the file's metadata records where the bank came from. Every scenario that replays files
reads them with :func:`load_split_traces`, so a ``{split}`` placeholder, the warning when one file
serves every split, and the checks of the labels mean the same everywhere. :meth:`TraceBank.digest`
fingerprints a bank's content (for resuming a run on the same traces).
"""

from __future__ import annotations

import functools
import hashlib
import json
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from offbench.atomic import atomic_write
from offbench.contract import SPLITS

__all__ = [
    "TraceBank",
    "TraceFileError",
    "METADATA_KEY",
    "SPLITS",
    "SPLIT_PLACEHOLDER",
    "check_trace_path",
    "check_trace_file",
    "load_split_traces",
    "read_traces",
    "recorded_split_rows",
]

#: Key of the JSON blob offbench stores in a traces file's Parquet schema metadata.
METADATA_KEY = b"offbench"
#: The one placeholder a traces path may hold; it is replaced by the split's name.
SPLIT_PLACEHOLDER = "{split}"

_REQUIRED_COLUMNS: dict[str, str] = {
    "trace_id": "integer",
    "t": "integer",
    "label": "integer",
    "robot_pred": "integer",
    "robot_conf": "floating",
    "cloud_pred": "integer",
    "cloud_conf": "floating",
}
_FEATURE_PREFIX = "feat_"
#: Optional column: bytes a cloud request sent at that step uploads.
_PAYLOAD_COLUMN = "payload_bytes"
_EMBEDDING_PREFIX = "emb_"
_CLASS_COLUMNS = ("label", "robot_pred", "cloud_pred")
_PLACEHOLDER = re.compile(r"\{[^{}]*\}")
# The tensors :meth:`TraceBank.digest` covers, in order. An optional field that is None adds
# nothing, so adding a new optional field leaves the digests of banks without it unchanged.
_DIGEST_TENSORS = (
    "label",
    "robot_pred",
    "robot_conf",
    "cloud_pred",
    "cloud_conf",
    "features",
    "embedding",
    "trace_ids",
    "payload_bytes",
)
_DIGEST_VERSION = b"offbench.TraceBank.digest/1"


class TraceFileError(ValueError):
    """A traces file that cannot be read as a trace bank (the message names the problem)."""


@dataclass(frozen=True, eq=False)
class TraceBank:
    """A bank of ``N`` traces of horizon ``T``.

    Attributes:
        label: ``[N, T]`` int64 ground truth.
        robot_pred: ``[N, T]`` int64 prediction of the on-board model.
        robot_conf: ``[N, T]`` float32 confidence of the on-board model, in [0, 1].
        cloud_pred: ``[N, T]`` int64 prediction of the cloud model.
        cloud_conf: ``[N, T]`` float32 confidence of the cloud model, in [0, 1].
        features: ``[N, T, F]`` float32 input features phi(x_t), already scaled to about [0, 1].
        feature_names: names of the ``F`` feature columns.
        num_classes: number of label values (labels are ``0..num_classes-1``).
        embedding: optional ``[N, T, D]`` float32 input embedding; when present the env exposes
            the distance between the current input and the inputs cached predictions were made on.
        distance_scale: the env divides squared embedding distances by this (4 for unit vectors).
        trace_ids: ``[N]`` int64 stable ids of the traces (row ``i`` is trace ``trace_ids[i]``).
        provenance: where the bank came from (generator, version, seed, split, parameters).
        payload_bytes: optional ``[N, T]`` float64 bytes a cloud request sent at each step uploads
            (for example the size of a LIDAR scan); when absent, the env uses its scenario's
            constant. Column ``payload_bytes`` of the traces file.
    """

    label: torch.Tensor
    robot_pred: torch.Tensor
    robot_conf: torch.Tensor
    cloud_pred: torch.Tensor
    cloud_conf: torch.Tensor
    features: torch.Tensor
    feature_names: tuple[str, ...]
    num_classes: int
    embedding: torch.Tensor | None = None
    distance_scale: float = 4.0
    trace_ids: torch.Tensor | None = None
    provenance: dict[str, Any] = field(default_factory=dict)
    payload_bytes: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.label.ndim != 2:
            raise ValueError(f"label must be [num_traces, T], got shape {tuple(self.label.shape)}")
        shape = self.label.shape
        for name in ("robot_pred", "robot_conf", "cloud_pred", "cloud_conf"):
            value = getattr(self, name)
            if value.shape != shape:
                raise ValueError(f"{name} has shape {tuple(value.shape)}, expected {tuple(shape)}")
        if self.features.shape[:2] != shape or self.features.ndim != 3:
            raise ValueError(
                f"features must be [num_traces, T, F] with [num_traces, T] = {tuple(shape)}, "
                f"got {tuple(self.features.shape)}"
            )
        if len(self.feature_names) != self.features.shape[-1]:
            raise ValueError(
                f"{len(self.feature_names)} feature names for {self.features.shape[-1]} features"
            )
        if self.embedding is not None and self.embedding.shape[:2] != shape:
            raise ValueError(f"embedding must be [num_traces, T, D], got {tuple(self.embedding.shape)}")
        for name in ("label", "robot_pred", "cloud_pred"):
            value = getattr(self, name)
            if value.numel() and (int(value.min()) < 0 or int(value.max()) >= self.num_classes):
                raise ValueError(f"{name} values must lie in [0, {self.num_classes - 1}]")
        for name in ("robot_conf", "cloud_conf"):
            value = getattr(self, name)
            if value.numel() and (float(value.min()) < 0.0 or float(value.max()) > 1.0):
                raise ValueError(f"{name} values must lie in [0, 1]")
        if self.payload_bytes is not None:
            payload = torch.as_tensor(self.payload_bytes)
            if payload.shape != shape:
                raise ValueError(f"payload_bytes has shape {tuple(payload.shape)}, expected {tuple(shape)}")
            if payload.is_complex() or payload.dtype == torch.bool:
                raise ValueError(f"payload_bytes must be numeric bytes, got {payload.dtype}")
            payload = payload.to(torch.float64)
            if payload.numel() and not bool((torch.isfinite(payload) & (payload >= 0)).all()):
                raise ValueError("payload_bytes values must be finite and non-negative")
            object.__setattr__(self, "payload_bytes", payload)
        if self.trace_ids is None:
            object.__setattr__(self, "trace_ids", torch.arange(shape[0], dtype=torch.int64))
        elif self.trace_ids.shape != (shape[0],):
            raise ValueError("trace_ids must have one entry per trace")

    # ------------------------------------------------------------------ shape
    @property
    def num_traces(self) -> int:
        """Number of traces ``N``."""
        return int(self.label.shape[0])

    def select(self, rows: torch.Tensor) -> TraceBank:
        """The bank restricted to ``rows`` (in that order), with their trace ids and the provenance.

        Args:
            rows: ``[M]`` row indices (not trace ids).

        Returns:
            A new bank of ``M`` traces.
        """
        rows = torch.as_tensor(rows, dtype=torch.int64)
        tensors = {
            name: getattr(self, name)[rows]
            for name in ("label", "robot_pred", "robot_conf", "cloud_pred", "cloud_conf", "features", "trace_ids")
        }
        optional = {
            name: None if getattr(self, name) is None else getattr(self, name)[rows]
            for name in ("embedding", "payload_bytes")
        }
        return replace(self, provenance=dict(self.provenance), **tensors, **optional)

    def rows_of(self, trace_ids: Any) -> torch.Tensor:
        """The bank rows that hold the given trace ids: what ``OffloadEnv.set_schedule`` takes.

        Row ``r`` holds trace ``trace_ids[r]``; a bank read from a traces file has its traces in
        increasing trace id order, a scenario's own bank in the order its data source gives.

        Args:
            trace_ids: trace ids (an int, a sequence or a tensor).

        Returns:
            ``[M]`` int64 rows, in the order of ``trace_ids``.

        Raises:
            ValueError: naming the first id the bank does not hold.
        """
        wanted = np.asarray(trace_ids, dtype=np.int64).reshape(-1).tolist()
        position = {int(t): i for i, t in enumerate(self.trace_ids.tolist())}
        missing = [t for t in wanted if t not in position]
        if missing:
            raise ValueError(f"trace id {missing[0]} is not in this bank ({self.num_traces} traces)")
        return torch.tensor([position[t] for t in wanted], dtype=torch.int64)

    @property
    def horizon(self) -> int:
        """Steps per trace ``T``."""
        return int(self.label.shape[1])

    def pairwise_distance(self) -> torch.Tensor:
        """Scaled squared distances between the embeddings of every pair of steps of a trace.

        Returns:
            ``[N, T, T]`` float32, ``d[n, t, s] = |e[n, t] - e[n, s]|^2 / distance_scale``, clipped
            to [0, 1]. Computed once per bank and cached (the env reads it every step).
        """
        cached = self.__dict__.get("_pairwise")
        if cached is not None:
            return cached
        if self.embedding is None:
            raise ValueError("this trace bank has no embedding")
        chunks = []
        for start in range(0, self.num_traces, 256):
            e = self.embedding[start : start + 256]
            sq = (e * e).sum(-1)
            d = sq[:, :, None] + sq[:, None, :] - 2.0 * e @ e.transpose(1, 2)
            chunks.append((d / self.distance_scale).clamp_(0.0, 1.0))
        out = torch.cat(chunks).contiguous()
        object.__setattr__(self, "_pairwise", out)
        return out

    def digest(self) -> str:
        """A SHA-256 fingerprint of the bank's content, stable across processes and machines.

        It covers every tensor (values, dtype and shape, in little-endian byte order), the feature
        names, ``num_classes``, ``distance_scale`` and the trace ids; not the provenance, so a bank
        read back from its traces file has the digest of the bank that was written.

        Returns:
            64 hexadecimal characters.
        """
        h = hashlib.sha256(_DIGEST_VERSION)

        def put(key: str, payload: bytes | memoryview) -> None:
            # Length-prefixed records, so that no two different banks can feed the same bytes.
            name = key.encode()
            h.update(len(name).to_bytes(8, "little"))
            h.update(name)
            h.update(len(payload).to_bytes(8, "little"))
            h.update(payload)

        for name in _DIGEST_TENSORS:
            tensor = getattr(self, name)
            if tensor is None:
                continue
            array = tensor.detach().cpu().numpy()
            array = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
            put(f"{name}.dtype", array.dtype.str.encode())
            put(f"{name}.shape", json.dumps(list(array.shape)).encode())
            # Flattened first: a view with a zero in its shape (no features) cannot be cast.
            put(name, memoryview(array.reshape(-1)).cast("B"))
        put("feature_names", json.dumps(list(self.feature_names)).encode())
        put("num_classes", str(int(self.num_classes)).encode())
        put("distance_scale", float(self.distance_scale).hex().encode())
        return h.hexdigest()

    # ---------------------------------------------------------------- parquet
    def to_frame(self) -> pd.DataFrame:
        """One row per ``(trace_id, t)`` with the columns of the traces file format."""
        n, horizon = self.num_traces, self.horizon
        columns: dict[str, np.ndarray] = {
            "trace_id": self.trace_ids.repeat_interleave(horizon).numpy(),
            "t": np.tile(np.arange(horizon, dtype=np.int64), n),
            "label": self.label.reshape(-1).numpy(),
            "robot_pred": self.robot_pred.reshape(-1).numpy(),
            "robot_conf": self.robot_conf.reshape(-1).numpy(),
            "cloud_pred": self.cloud_pred.reshape(-1).numpy(),
            "cloud_conf": self.cloud_conf.reshape(-1).numpy(),
        }
        if self.payload_bytes is not None:
            columns[_PAYLOAD_COLUMN] = self.payload_bytes.reshape(-1).numpy()
        flat_features = self.features.reshape(n * horizon, -1).numpy()
        for i, name in enumerate(self.feature_names):
            columns[_FEATURE_PREFIX + name] = flat_features[:, i]
        if self.embedding is not None:
            flat_emb = self.embedding.reshape(n * horizon, -1).numpy()
            width = len(str(flat_emb.shape[1] - 1))
            for i in range(flat_emb.shape[1]):
                columns[f"{_EMBEDDING_PREFIX}{i:0{max(3, width)}d}"] = flat_emb[:, i]
        return pd.DataFrame(columns)

    def metadata(self) -> dict[str, Any]:
        """The bank's own metadata (what :meth:`from_parquet` needs beyond the columns)."""
        return {
            "format": "offbench-traces",
            "format_version": 1,
            "num_classes": self.num_classes,
            "horizon": self.horizon,
            "feature_names": list(self.feature_names),
            "distance_scale": self.distance_scale,
            "provenance": self.provenance,
        }

    def to_parquet(self, path: str | Path, extra_metadata: dict[str, Any] | None = None) -> Path:
        """Write the bank to a Parquet file, atomically (a reader never sees a partial file).

        Args:
            path: destination file (its directory is created if needed).
            extra_metadata: merged into the JSON metadata (the env adds its dynamics there).

        Returns:
            The path written.

        Raises:
            TraceFileError: if ``path`` is a directory.
        """
        path = Path(path)
        if path.is_dir():
            raise TraceFileError(
                f"{path} is a directory; give a file name such as {path / 'traces.parquet'}"
            )
        meta = self.metadata()
        if extra_metadata:
            meta.update(extra_metadata)
        table = pa.Table.from_pandas(self.to_frame(), preserve_index=False)
        schema_meta = dict(table.schema.metadata or {})
        schema_meta[METADATA_KEY] = json.dumps(meta, sort_keys=True).encode()
        table = table.replace_schema_metadata(schema_meta)
        return atomic_write(path, lambda tmp: pq.write_table(table, tmp))

    @classmethod
    def from_parquet(cls, path: str | Path) -> TraceBank:
        """Read a traces file, validating its schema.

        The file needs the columns ``trace_id, t, label, robot_pred, robot_conf, cloud_pred,
        cloud_conf`` (integers and floats as named), any number of ``feat_<name>`` float columns,
        optionally ``emb_<i>`` embedding columns and an optional numeric ``payload_bytes`` column;
        every trace must have the steps ``0..T-1``.
        Labels and predictions are class ids ``0..K-1``: with ``num_classes`` in the metadata
        (key ``offbench``, JSON) ``K`` is that, and a value outside is refused; without it they
        must take exactly the values ``0..K-1`` for ``K`` distinct values, since a gap (say a
        label 99 among labels 0..11) would otherwise silently make 100 classes.

        Raises:
            TraceFileError: naming the missing or mistyped column, or the inconsistency found.
        """
        path = Path(path)
        if not path.exists():
            raise TraceFileError(f"traces file not found: {path}")
        try:
            table = pq.read_table(path)
        except Exception as exc:  # pyarrow raises several types for a corrupt file
            raise TraceFileError(f"{path} is not a readable Parquet file: {exc}") from exc
        frame = table.to_pandas()
        raw_meta = (table.schema.metadata or {}).get(METADATA_KEY)
        meta: dict[str, Any] = json.loads(raw_meta) if raw_meta else {}
        return cls.from_frame(frame, meta, source=str(path))

    @classmethod
    def from_frame(
        cls, frame: pd.DataFrame, meta: dict[str, Any] | None = None, source: str = "frame"
    ) -> TraceBank:
        """Build a bank from a frame in the traces file format (see :meth:`from_parquet`)."""
        meta = meta or {}
        for column, kind in _REQUIRED_COLUMNS.items():
            if column not in frame.columns:
                raise TraceFileError(f"{source}: missing column {column!r}")
            dtype = frame[column].dtype
            ok = (
                pd.api.types.is_integer_dtype(dtype)
                if kind == "integer"
                else pd.api.types.is_float_dtype(dtype) or pd.api.types.is_integer_dtype(dtype)
            )
            if not ok:
                raise TraceFileError(f"{source}: column {column!r} must be {kind}, got {dtype}")
        feature_cols = [c for c in frame.columns if c.startswith(_FEATURE_PREFIX)]
        emb_cols = sorted((c for c in frame.columns if c.startswith(_EMBEDDING_PREFIX)), key=_embedding_order)
        payload_cols = [_PAYLOAD_COLUMN] if _PAYLOAD_COLUMN in frame.columns else []
        for column in feature_cols + emb_cols + payload_cols:
            if not pd.api.types.is_numeric_dtype(frame[column].dtype):
                raise TraceFileError(
                    f"{source}: column {column!r} must be numeric, got {frame[column].dtype}"
                )
        if frame[list(_REQUIRED_COLUMNS) + feature_cols + emb_cols + payload_cols].isna().any().any():
            bad = [c for c in frame.columns if frame[c].isna().any()]
            raise TraceFileError(f"{source}: missing values in column(s) {bad}")
        frame = frame.sort_values(["trace_id", "t"], kind="stable")
        ids, counts = np.unique(frame["trace_id"].to_numpy(), return_counts=True)
        if len(ids) == 0:
            raise TraceFileError(f"{source}: no rows")
        horizon = int(counts[0])
        if (counts != horizon).any():
            raise TraceFileError(f"{source}: traces have different lengths {sorted(set(counts))}")
        t = frame["t"].to_numpy().reshape(len(ids), horizon)
        if not (t == np.arange(horizon)).all():
            raise TraceFileError(f"{source}: every trace must have the steps t = 0..{horizon - 1}")

        def grid(column: str, dtype: torch.dtype) -> torch.Tensor:
            values = frame[column].to_numpy().reshape(len(ids), horizon)
            return torch.from_numpy(np.array(values, copy=True)).to(dtype)

        label = grid("label", torch.int64)
        num_classes = _num_classes(frame, meta, source)
        if feature_cols:
            features = torch.from_numpy(
                np.array(frame[feature_cols].to_numpy(np.float32).reshape(len(ids), horizon, -1))
            )
        else:
            features = torch.zeros(len(ids), horizon, 0)
        embedding = None
        if emb_cols:
            embedding = torch.from_numpy(
                np.array(frame[emb_cols].to_numpy(np.float32).reshape(len(ids), horizon, -1))
            )
        provenance = dict(meta.get("provenance", {}))
        provenance.setdefault("source", source)
        try:
            return cls(
                label=label,
                robot_pred=grid("robot_pred", torch.int64),
                robot_conf=grid("robot_conf", torch.float32),
                cloud_pred=grid("cloud_pred", torch.int64),
                cloud_conf=grid("cloud_conf", torch.float32),
                features=features,
                feature_names=tuple(c[len(_FEATURE_PREFIX) :] for c in feature_cols),
                num_classes=num_classes,
                embedding=embedding,
                distance_scale=float(meta.get("distance_scale", 4.0)),
                trace_ids=torch.as_tensor(ids, dtype=torch.int64),
                provenance=provenance,
                payload_bytes=grid(_PAYLOAD_COLUMN, torch.float64) if payload_cols else None,
            )
        except ValueError as exc:
            raise TraceFileError(f"{source}: {exc}") from exc


def _embedding_order(column: str) -> tuple[int, int | str]:
    # emb_2 before emb_10: numeric suffixes in numeric order, then any others by name.
    suffix = column[len(_EMBEDDING_PREFIX) :]
    return (0, int(suffix)) if suffix.isdigit() else (1, suffix)


def _num_classes(frame: pd.DataFrame, meta: dict[str, Any], source: str) -> int:
    """The number of classes of a traces frame, refusing labels or predictions that do not fit it."""
    if "num_classes" in meta:
        declared = meta["num_classes"]
        if isinstance(declared, bool) or not isinstance(declared, int) or declared < 1:
            raise TraceFileError(
                f"{source}: metadata 'num_classes' must be an integer >= 1, got {declared!r}"
            )
        for column in _CLASS_COLUMNS:
            values = frame[column].to_numpy()
            outside = np.unique(values[(values < 0) | (values >= declared)])
            if len(outside):
                raise TraceFileError(
                    f"{source}: column {column!r} has values outside 0..{declared - 1} "
                    f"(num_classes = {declared} in the metadata): {outside[:5].tolist()}"
                )
        return declared
    seen = np.unique(np.concatenate([frame[c].to_numpy() for c in _CLASS_COLUMNS]))
    count = len(seen)
    if np.array_equal(seen, np.arange(count)):
        return count
    for column in _CLASS_COLUMNS:
        values = frame[column].to_numpy()
        outside = np.unique(values[(values < 0) | (values >= count)])
        if len(outside):
            break
    raise TraceFileError(
        f"{source}: labels and predictions take {count} distinct values, so without 'num_classes' "
        f"in the file's metadata they must be exactly 0..{count - 1}, but column {column!r} has "
        f"{outside[:5].tolist()}; set 'num_classes' in the file's 'offbench' metadata (JSON) to the "
        "number of classes"
    )


def check_trace_path(path: str | Path) -> str:
    """A traces path as text, refusing any ``{...}`` placeholder but ``{split}``.

    Args:
        path: a traces file, possibly with ``{split}`` to select one file per split.

    Returns:
        ``str(path)``.

    Raises:
        TraceFileError: naming the placeholder that is not ``{split}`` (a typo such as ``{splt}``
            would otherwise be read as part of a file name).
    """
    text = str(path)
    other = [p for p in _PLACEHOLDER.findall(text) if p != SPLIT_PLACEHOLDER]
    if other:
        raise TraceFileError(
            f"traces path {text!r} has the placeholder {other[0]}; the only placeholder is "
            f"{SPLIT_PLACEHOLDER}, replaced by the split's name"
        )
    return text


def check_trace_file(path: str | Path) -> str:
    """:func:`check_trace_path`, and a path without ``{split}`` must be an existing file.

    The validator of every scenario's ``traces`` option, so that a mistyped file name stops a run
    before any work starts. A path with ``{split}`` names one file per split; each is checked when
    its split is read.

    Raises:
        TraceFileError: for a placeholder other than ``{split}``, or a missing file.
    """
    text = check_trace_path(path)
    if SPLIT_PLACEHOLDER not in text and not Path(text).is_file():
        raise TraceFileError(f"traces file not found: {text}")
    return text


@functools.lru_cache(maxsize=8)
def _read_cached(path: str, mtime_ns: int, size: int) -> TraceBank:
    # Keyed on the file's modification time and size, so an edited file is read again.
    return TraceBank.from_parquet(path)


def read_traces(path: str | Path) -> TraceBank:
    """Read a traces file; files are cached per process on their path, size and modification time.

    The returned bank is shared between callers: do not modify its tensors in place.

    Raises:
        TraceFileError: if the file is missing or does not hold valid traces.
    """
    path = Path(path)
    try:
        stat = path.stat()
    except OSError:
        return TraceBank.from_parquet(path)  # raises TraceFileError naming the file
    return _read_cached(str(path.resolve()), stat.st_mtime_ns, stat.st_size)


def recorded_split_rows(bank: TraceBank, split: str) -> torch.Tensor:
    """Rows of ``bank`` that belong to ``split`` according to its provenance (key ``"splits"``:
    ``{split: [trace ids]}``, as a bank built for several splits records).

    Raises:
        ValueError: if the bank records no split assignment, ``split`` has no traces, or the
            assignment names a trace id the bank lacks.
    """
    assignment = bank.provenance.get("splits")
    if not isinstance(assignment, Mapping):
        raise ValueError("this trace bank records no split assignment (provenance 'splits')")
    ids = assignment.get(split)
    if not ids:
        raise ValueError(f"this trace bank has no {split!r} traces")
    position = {int(t): i for i, t in enumerate(bank.trace_ids.tolist())}
    missing = [t for t in ids if int(t) not in position]
    if missing:
        raise ValueError(f"the {split!r} split names trace ids the bank lacks, e.g. {missing[0]}")
    return torch.tensor([position[int(t)] for t in ids], dtype=torch.int64)


def load_split_traces(path: str | Path, split: str) -> TraceBank:
    """Read the traces a scenario replays on ``split``: the one loader of every scenario.

    * A ``{split}`` placeholder in the path selects one file per split (``traces_{split}.parquet``
      reads ``traces_val.parquet`` for ``split="val"``); it is substituted as plain text, never
      with ``str.format``, and any other ``{...}`` is an error.
    * A file without it that records which of its traces belong to which split (provenance
      ``"splits"``, as a recorded-video bank does) gives that split's traces.
    * Any other file is one file for every split: the test split reads it, and the train and val
      splits replay the same traces with a warning, since tuning or training on them would then
      touch the test traces.

    Files are read through :func:`read_traces` (cached per process).

    Args:
        path: the traces file (``offbench traces export`` format), with or without ``{split}``.
        split: ``"train"``, ``"val"`` or ``"test"``.

    Returns:
        The bank (see :meth:`TraceBank.from_parquet` for what is checked).

    Raises:
        ValueError: for an unknown split, or a split the file's split record does not have.
        TraceFileError: for a placeholder other than ``{split}``, or a file that is missing or
            does not hold valid traces.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    text = check_trace_path(path)
    if SPLIT_PLACEHOLDER in text:
        return read_traces(text.replace(SPLIT_PLACEHOLDER, split))
    bank = read_traces(text)
    if isinstance(bank.provenance.get("splits"), Mapping):
        return bank.select(recorded_split_rows(bank, split))
    if split != "test":
        warnings.warn(
            f"traces={text!r} has no '{SPLIT_PLACEHOLDER}' placeholder, so the {split} split replays the "
            "same traces as the test split; give one file per split (e.g. traces_{split}.parquet) to "
            "keep tuning and training off the test traces",
            stacklevel=3,
        )
    return bank
