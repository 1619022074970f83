"""From per-frame measurements to a trace bank: splits, confidences, embedding, traces.

This is the cheap, pure half of a build (numpy and pandas only): it takes the frames table that
:mod:`offbench.envs.video.analysis` measured, with a ``label`` column, and cuts the traces.

* **Splits by frame range.** Each clip is cut into blocks of ``block`` frames; block ``k`` belongs
  to the split ``pattern[k % len(pattern)]`` (default train, val, train, test). The first and last
  ``guard`` frames of every block are never used, so a test frame is at least ``2 * guard + 1``
  frames away from any training or validation frame.
* **Traces are real frame runs.** A trace of ``T`` steps is a sequence of segments; each segment is
  a run of consecutive frames of one block of the trace's split (length uniform in
  ``segment``), its clip drawn with ``clip_weights``. A cut between segments is the robot turning
  to another scene: the frame difference jumps there, and so may the label.
* **Confidences** are calibrated on training frames only (:mod:`.calibration`).
* **Payload**: the bank's per-step ``payload_bytes`` is the JPEG size of that step's frame.
* **Embedding**: the grey thumbnail projected on its first ``embedding_dim`` principal components
  (fitted on training frames), normalised to unit length, so the env can tell how far the view
  moved since a cached answer.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import torch

from offbench.envs.traces import TraceBank, recorded_split_rows
from offbench.envs.video.calibration import ScoreCalibration
from offbench.envs.video.frames import THUMBNAIL_SHAPE, frame_difference
from offbench.envs.video.labels import CLASS_NAMES, NUM_CLASSES, count_class

__all__ = [
    "FEATURE_NAMES",
    "SplitLayout",
    "TraceCutting",
    "frame_splits",
    "check_cutting",
    "MAX_BANK_STEPS",
    "assemble_bank",
    "split_rows",
    "select_traces",
    "step_payload_bytes",
    "bank_statistics",
]

#: Most steps (traces x horizon, every split together) a built bank may hold: fifty times the
#: default bank's 40,000. Cutting and writing a bank peaks at about 350 bytes per step (measured:
#: 161,600 steps, 55 MB), so this is about 0.7 GB; a larger request would exhaust memory after
#: every frame has been analysed.
MAX_BANK_STEPS = 2_000_000

#: The input features phi(x_t), in observation order.
FEATURE_NAMES = ("frame_diff", "sharpness", "brightness", "trigger_conf", "trigger_box")
_SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class SplitLayout:
    """How frames of a clip are assigned to splits.

    Attributes:
        block: frames per block.
        guard: frames dropped at both ends of every block.
        pattern: the split of block ``k`` is ``pattern[k % len(pattern)]``.
    """

    block: int = 30
    guard: int = 3
    pattern: tuple[str, ...] = ("train", "val", "train", "test")

    def __post_init__(self) -> None:
        if self.block < 1 or self.guard < 0 or 2 * self.guard >= self.block:
            raise ValueError(f"need block >= 1 and 0 <= 2 * guard < block, got block {self.block}, guard {self.guard}")
        bad = [s for s in self.pattern if s not in _SPLITS]
        if bad or not self.pattern:
            raise ValueError(f"pattern must name splits among {_SPLITS}, got {self.pattern}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form for provenance."""
        return {"block": self.block, "guard": self.guard, "pattern": list(self.pattern)}


@dataclass(frozen=True)
class TraceCutting:
    """How traces are cut.

    Attributes:
        horizon: steps per trace T.
        sizes: traces per split.
        segment: ``(shortest, longest)`` segment in frames.
        clip_weights: relative probability of each clip per segment (default: equal).
        embedding_dim: size of the embedding (0: none).
        seed: seed of the cutting (the same seed gives the same bank in any process).
    """

    horizon: int = 80
    sizes: Mapping[str, int] | None = None
    segment: tuple[int, int] = (8, 24)
    clip_weights: Mapping[str, float] | None = None
    embedding_dim: int = 8
    seed: int = 0

    def split_sizes(self) -> dict[str, int]:
        """Traces per split (default 300 train, 100 val, 100 test)."""
        sizes = {"train": 300, "val": 100, "test": 100}
        sizes.update(dict(self.sizes or {}))
        return sizes

    def __post_init__(self) -> None:
        low, high = self.segment
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if not 1 <= low <= high:
            raise ValueError(f"segment must be (shortest, longest) with 1 <= shortest <= longest, got {self.segment}")
        if self.embedding_dim < 0:
            raise ValueError("embedding_dim must be >= 0")
        for split, size in self.split_sizes().items():
            if split not in _SPLITS or int(size) < 0:
                raise ValueError(f"split sizes must be non-negative counts of {_SPLITS}, got {split}={size}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**64:
            raise ValueError(f"seed must be an integer in [0, 2**64), got {self.seed!r}")
        steps = self.horizon * sum(int(v) for v in self.split_sizes().values())
        if steps > MAX_BANK_STEPS:
            raise ValueError(
                f"{sum(self.split_sizes().values()):,} traces of {self.horizon:,} steps are {steps:,} steps, more than "
                f"the {MAX_BANK_STEPS:,} a bank may hold (about 350 bytes each in memory)"
            )


def frame_splits(num_frames: int, layout: SplitLayout) -> np.ndarray:
    """The split of every frame of a clip (``""`` for guard frames).

    Returns:
        ``[num_frames]`` array of ``"train"``, ``"val"``, ``"test"`` or ``""``.
    """
    index = np.arange(num_frames)
    block = index // layout.block
    offset = index - block * layout.block
    block_end = np.minimum((block + 1) * layout.block, num_frames) - block * layout.block
    inside = (offset >= layout.guard) & (offset < block_end - layout.guard)
    pattern = np.array(layout.pattern, dtype=object)
    return np.where(inside, pattern[block % len(pattern)], "").astype(object)


def _runs(splits: np.ndarray, split: str, shortest: int) -> list[tuple[int, int]]:
    """``(start, stop)`` of the maximal runs of one split that hold at least ``shortest`` frames."""
    hit = np.concatenate([[False], splits == split, [False]])
    edges = np.flatnonzero(hit[1:] != hit[:-1])
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2]) if b - a >= shortest]


def check_cutting(frame_counts: Mapping[str, int], layout: SplitLayout | None = None,
                  cutting: TraceCutting | None = None) -> None:
    """Refuse a cutting the clips cannot give, from their frame counts alone (before any model runs).

    The checks :func:`assemble_bank` would make once every frame is analysed: the clip weights
    name clips of the build and are finite and >= 0, some traces are requested, and every split
    that asks for traces has a run of ``segment[0]`` frames in a clip of non-zero weight.

    Raises:
        ValueError: naming the problem.
    """
    layout = layout or SplitLayout()
    cutting = cutting or TraceCutting()
    clips = list(frame_counts)
    weights = dict(cutting.clip_weights or {})
    unknown = sorted(set(weights) - set(clips))
    if unknown:
        raise ValueError(f"clip_weights name clips not in the build: {unknown} (clips: {clips})")
    bad = {name: w for name, w in weights.items() if not (math.isfinite(w) and w >= 0)}
    if bad:
        raise ValueError(f"clip weights must be finite numbers >= 0, got {bad}")
    sizes = cutting.split_sizes()
    if not any(sizes.values()):
        raise ValueError("no traces requested (every split asks for 0)")
    shortest = cutting.segment[0]
    for split_name in _SPLITS:
        if not sizes.get(split_name):
            continue
        found = [n for n in clips if _runs(frame_splits(int(frame_counts[n]), layout), split_name, shortest)]
        if not found:
            raise ValueError(f"split {split_name!r} has no run of {shortest} or more frames in any clip")
        if sum(float(weights.get(n, 1.0)) for n in found) <= 0:
            raise ValueError(f"clip weights must not all be zero for the clips with {split_name!r} frames")


def _calibrate(frames: pd.DataFrame, train: np.ndarray, model: str) -> ScoreCalibration:
    found = frames[f"{model}_count"].to_numpy() > 0
    score = frames[f"{model}_score"].to_numpy(np.float64)
    has_face = frames["label"].to_numpy() >= 1
    if not train.any():
        raise ValueError("no training frames: the split layout leaves nothing to calibrate on")
    return ScoreCalibration.fit(found[train], score[train], has_face[train])


def _embedding(thumbs: np.ndarray, train: np.ndarray, dim: int) -> tuple[np.ndarray, dict[str, Any]]:
    x = thumbs.reshape(len(thumbs), -1).astype(np.float64) / 255.0
    mean = x[train].mean(axis=0)
    _, singular, vt = np.linalg.svd(x[train] - mean, full_matrices=False)
    basis = vt[:dim]
    # Singular vectors have an arbitrary sign; fix it so the same frames give the same embedding.
    signs = np.sign(basis[np.arange(len(basis)), np.abs(basis).argmax(axis=1)])
    basis = basis * signs[:, None]
    coords = (x - mean) @ basis.T
    norm = np.linalg.norm(coords, axis=1, keepdims=True)
    emb = coords / np.maximum(norm, 1e-6)
    explained = float((singular[:dim] ** 2).sum() / max((singular**2).sum(), 1e-12))
    return emb.astype(np.float32), {"dim": dim, "thumbnail": list(THUMBNAIL_SHAPE), "explained_variance": explained}


def assemble_bank(
    frames: pd.DataFrame,
    *,
    layout: SplitLayout | None = None,
    cutting: TraceCutting | None = None,
    robot: str = "haar",
    cloud: str = "dlib_cnn",
    provenance: dict[str, Any] | None = None,
) -> TraceBank:
    """Cut a trace bank (every split in one bank) from a labelled frames table.

    Args:
        frames: one row per frame (``clip``, ``frame``, ``label``, ``payload_bytes``, the
            features of :data:`FEATURE_NAMES` but ``frame_diff``, ``thumb`` and
            ``<model>_count`` / ``<model>_score`` of the robot and cloud models).
        layout: the split layout.
        cutting: horizon, split sizes, segments, clip weights, embedding size, seed.
        robot: name of the robot model's columns.
        cloud: name of the cloud model's columns.
        provenance: merged into the bank's provenance (models, clips, label method).

    Returns:
        A :class:`TraceBank` whose provenance holds ``splits`` (trace ids per split), ``traces``
        (each trace's segments ``[clip, first frame, length]``), the per-frame upload sizes of
        every clip, the calibrations and the layout.

    Raises:
        ValueError: if a split asked for traces but has no frames, or a column is missing.
    """
    layout = layout or SplitLayout()
    cutting = cutting or TraceCutting()
    needed = ["clip", "frame", "label", "payload_bytes", "thumb", *FEATURE_NAMES[1:]]
    needed += [f"{m}_{k}" for m in (robot, cloud) for k in ("count", "score")]
    missing = [c for c in needed if c not in frames.columns]
    if missing:
        raise ValueError(f"frames table lacks the column(s) {missing}")
    frames = frames.sort_values(["clip", "frame"], kind="stable").reset_index(drop=True)
    clips = list(dict.fromkeys(frames["clip"].astype(str)))
    frames["split"] = ""
    for name in clips:
        rows = np.flatnonzero(frames["clip"].to_numpy() == name)
        frames.loc[rows, "split"] = frame_splits(len(rows), layout)
    split = frames["split"].to_numpy()
    train = split == "train"

    calibrations = {role: _calibrate(frames, train, model) for role, model in (("robot", robot), ("cloud", cloud))}
    preds, confs = {}, {}
    for role, model in (("robot", robot), ("cloud", cloud)):
        count = frames[f"{model}_count"].to_numpy()
        preds[role] = count_class(count)
        confs[role] = calibrations[role].confidence(preds[role], count > 0, frames[f"{model}_score"].to_numpy(np.float64))
    thumbs = np.stack([np.frombuffer(b, dtype=np.uint8) for b in frames["thumb"]]).reshape(-1, *THUMBNAIL_SHAPE)
    emb, emb_info = (None, None)
    if cutting.embedding_dim:
        emb, emb_info = _embedding(thumbs, train, cutting.embedding_dim)

    # Where each clip's frames start in the table, and the runs of each split inside each clip.
    starts = {name: int(np.flatnonzero(frames["clip"].to_numpy() == name)[0]) for name in clips}
    weights = dict(cutting.clip_weights or {})
    unknown = sorted(set(weights) - set(clips))
    if unknown:
        raise ValueError(f"clip_weights name clips not in the build: {unknown} (clips: {clips})")
    low, high = cutting.segment
    horizon = cutting.horizon
    columns: dict[str, list[np.ndarray]] = {k: [] for k in ("rows", "diff")}
    segments_of: list[list[list[int]]] = []
    splits_ids: dict[str, list[int]] = {}
    trace_id = 0
    for split_index, split_name in enumerate(_SPLITS):
        size = cutting.split_sizes().get(split_name, 0)
        splits_ids[split_name] = []
        if not size:
            continue
        runs = {}
        for name in clips:
            clip_split = split[starts[name] : starts[name] + int((frames["clip"] == name).sum())]
            found = _runs(clip_split, split_name, low)
            if found:
                runs[name] = found
        if not runs:
            raise ValueError(f"split {split_name!r} has no run of {low} or more frames in any clip")
        names = list(runs)
        w = np.array([float(weights.get(n, 1.0)) for n in names])
        if (w < 0).any() or w.sum() <= 0:
            raise ValueError("clip weights must be non-negative and not all zero")
        w = w / w.sum()
        rng = np.random.default_rng([cutting.seed, split_index])
        for _ in range(size):
            rows: list[int] = []
            segments: list[list[int]] = []
            while len(rows) < horizon:
                name = names[int(rng.choice(len(names), p=w))]
                start, stop = runs[name][int(rng.integers(len(runs[name])))]
                length = int(rng.integers(low, min(high, stop - start) + 1))
                first = int(rng.integers(start, stop - length + 1))
                length = min(length, horizon - len(rows))
                rows.extend(range(starts[name] + first, starts[name] + first + length))
                segments.append([clips.index(name), first, length])
            row_array = np.asarray(rows, dtype=np.int64)
            diff = np.array(
                [0.0] + [frame_difference(thumbs[b], thumbs[a]) for a, b in zip(row_array[:-1], row_array[1:])],
                dtype=np.float32,
            )
            columns["rows"].append(row_array)
            columns["diff"].append(diff)
            segments_of.append(segments)
            splits_ids[split_name].append(trace_id)
            trace_id += 1
    if not columns["rows"]:
        raise ValueError("no traces requested")
    index = np.stack(columns["rows"])
    features = np.stack(
        [np.stack(columns["diff"])] + [frames[name].to_numpy(np.float32)[index] for name in FEATURE_NAMES[1:]],
        axis=-1,
    )
    clip_info = {}
    for name in clips:
        mask = frames["clip"].to_numpy() == name
        clip_info[name] = {
            "frames": int(mask.sum()),
            "payload_bytes": frames.loc[mask, "payload_bytes"].astype(int).tolist(),
        }
    meta = dict(provenance or {})
    meta.update(
        {
            "generator": "offbench.envs.video",
            "layout": layout.to_dict(),
            "cutting": {
                "horizon": horizon,
                "sizes": cutting.split_sizes(),
                "segment": list(cutting.segment),
                "clip_weights": {n: float(weights.get(n, 1.0)) for n in clips},
                "seed": cutting.seed,
            },
            "clip_order": clips,
            "clip_frames": clip_info,
            "splits": splits_ids,
            "traces": segments_of,
            "calibration": {role: c.to_dict() for role, c in calibrations.items()},
            "embedding": emb_info,
            "label_classes": list(CLASS_NAMES),
        }
    )
    bank = TraceBank(
        label=torch.from_numpy(frames["label"].to_numpy(np.int64)[index]),
        robot_pred=torch.from_numpy(preds["robot"][index]),
        robot_conf=torch.from_numpy(confs["robot"][index]),
        cloud_pred=torch.from_numpy(preds["cloud"][index]),
        cloud_conf=torch.from_numpy(confs["cloud"][index]),
        features=torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32)),
        feature_names=FEATURE_NAMES,
        num_classes=NUM_CLASSES,
        embedding=None if emb is None else torch.from_numpy(emb[index]),
        distance_scale=4.0,
        trace_ids=torch.arange(index.shape[0], dtype=torch.int64),
        payload_bytes=torch.from_numpy(frames["payload_bytes"].to_numpy(np.float64)[index]),
        provenance=meta,
    )
    bank.provenance["statistics"] = bank_statistics(bank)
    return bank


def split_rows(bank: TraceBank, split: str) -> torch.Tensor:
    """Rows of ``bank`` that belong to ``split`` according to its provenance
    (:func:`offbench.envs.traces.recorded_split_rows`).

    Raises:
        ValueError: if the bank records no split assignment or ``split`` has no traces.
    """
    return recorded_split_rows(bank, split)


def select_traces(bank: TraceBank, rows: torch.Tensor) -> TraceBank:
    """The bank restricted to ``rows`` (trace ids and provenance are kept): :meth:`TraceBank.select`."""
    return bank.select(rows)


def step_payload_bytes(bank: TraceBank) -> torch.Tensor:
    """``[N, T]`` int64 bytes a cloud query uploads at each step (the JPEG size of that step's frame).

    Rebuilt from the provenance (each trace's segments and each clip's per-frame sizes), so it
    also checks the bank's ``payload_bytes`` column against where the traces came from.

    Raises:
        ValueError: if the bank does not record its traces' segments and the clips' upload sizes.
    """
    prov = bank.provenance
    if not all(k in prov for k in ("traces", "clip_order", "clip_frames")):
        raise ValueError("this trace bank does not record per-frame upload sizes")
    order = prov["clip_order"]
    sizes = {name: np.asarray(prov["clip_frames"][name]["payload_bytes"], dtype=np.int64) for name in order}
    all_traces: Sequence[Sequence[Sequence[int]]] = prov["traces"]
    out = np.zeros((bank.num_traces, bank.horizon), dtype=np.int64)
    for row, trace_id in enumerate(bank.trace_ids.tolist()):
        values = np.concatenate([sizes[order[c]][first : first + length] for c, first, length in all_traces[trace_id]])
        out[row] = values[: bank.horizon]
    return torch.from_numpy(out)


def bank_statistics(bank: TraceBank) -> dict[str, Any]:
    """Per split: steps, class shares, accuracy of both models and their mean confidence per class.

    Computed over the steps of the split's traces; a bundled bank records these numbers and a test
    recomputes them.
    """
    out: dict[str, Any] = {}
    for split in _SPLITS:
        try:
            rows = split_rows(bank, split)
        except ValueError:
            continue
        label = bank.label[rows].reshape(-1)
        stats: dict[str, Any] = {
            "traces": int(len(rows)),
            "steps": int(label.numel()),
            "class_share": [float((label == k).float().mean()) for k in range(bank.num_classes)],
        }
        for role in ("robot", "cloud"):
            pred = getattr(bank, f"{role}_pred")[rows].reshape(-1)
            conf = getattr(bank, f"{role}_conf")[rows].reshape(-1)
            correct = pred == label
            stats[f"{role}_accuracy"] = float(correct.float().mean())
            per_class = {}
            for k in range(bank.num_classes):
                mask = label == k
                if mask.any():
                    per_class[CLASS_NAMES[k]] = {
                        "steps": int(mask.sum()),
                        "accuracy": float(correct[mask].float().mean()),
                        "mean_confidence": float(conf[mask].mean()),
                    }
            stats[f"{role}_per_class"] = per_class
            stats[f"{role}_confidence_when_right"] = float(conf[correct].mean()) if correct.any() else None
            stats[f"{role}_confidence_when_wrong"] = float(conf[~correct].mean()) if (~correct).any() else None
        out[split] = stats
    return out
