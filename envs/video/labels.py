"""Ground truth of the recorded-video scenario: how many faces a frame shows.

The label of a frame is its number of faces, as a class: 0 (no face), 1 (one face), 2 (two or
more). A face counts when it is a frontal or near-frontal face at least an eighth of the frame
height tall (the size a recogniser needs). Ground truth is never one model's output: three strong
detectors vote (the cloud model, a HOG detector and a second CNN); where all three agree their
class is the label, and every frame where they disagree is checked by a person and written to a
labels file (``clip,frame,label,note``), which wins over the vote. A user's own labels use the
same file format and win over the vote too.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

__all__ = [
    "NUM_CLASSES",
    "CLASS_NAMES",
    "LABEL_COLUMNS",
    "LabelFileError",
    "count_class",
    "vote",
    "read_labels",
    "ground_truth",
]

#: Label values: 0 = no face, 1 = one face, 2 = two or more faces.
NUM_CLASSES = 3
CLASS_NAMES = ("no face", "one face", "2+ faces")
#: Columns of a labels file (``note`` is optional).
LABEL_COLUMNS = ("clip", "frame", "label")


class LabelFileError(ValueError):
    """A labels file that cannot be used (the message names the file and the problem)."""


def count_class(counts: np.ndarray | int) -> np.ndarray:
    """Face counts as label classes: ``min(count, 2)``."""
    return np.minimum(np.asarray(counts, dtype=np.int64), NUM_CLASSES - 1)


def vote(classes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Majority vote of several detectors per frame.

    Args:
        classes: ``[frames, voters]`` label classes.

    Returns:
        ``(label, unanimous)``: the majority class per frame (the smallest class among ties, -1
        only when no class has a vote, which cannot happen with at least one voter) and whether
        every voter agreed.
    """
    classes = np.asarray(classes, dtype=np.int64)
    if classes.ndim != 2 or classes.shape[1] < 1:
        raise ValueError(f"classes must be [frames, voters] with at least one voter, got {classes.shape}")
    tallies = np.stack([(classes == k).sum(axis=1) for k in range(NUM_CLASSES)], axis=1)
    label = tallies.argmax(axis=1)
    unanimous = (classes == classes[:, :1]).all(axis=1)
    return label.astype(np.int64), unanimous


def read_labels(path: str | Path) -> pd.DataFrame:
    """Read a labels file: CSV with ``clip, frame, label`` (and optionally ``note``).

    ``label`` is the class (0, 1 or 2) or a face count (counts above 2 become 2).

    Raises:
        LabelFileError: for a missing file or column, a non-integer or negative value, or a frame
            listed twice.
    """
    path = Path(path)
    if not path.exists():
        raise LabelFileError(f"labels file not found: {path}")
    if path.is_dir():
        raise LabelFileError(f"labels file {path} is a directory")
    try:
        table = pd.read_csv(path, comment="#", dtype={"clip": str})
        lines = _data_lines(path.read_text(encoding="utf-8"))
    except pd.errors.EmptyDataError:
        raise LabelFileError(f"{path} is empty: it needs the header clip,frame,label[,note]") from None
    except (pd.errors.ParserError, UnicodeDecodeError, OSError) as exc:
        raise LabelFileError(f"{path} is not a readable CSV file: {str(exc).strip().splitlines()[0]}") from None
    # The file line of each row (the header is lines[0]), when comments and blank lines allow it.
    where = (lambda i: f"{path}, line {lines[i + 1]}") if len(lines) == len(table) + 1 else (lambda i: str(path))
    for column in LABEL_COLUMNS:
        if column not in table.columns:
            raise LabelFileError(f"{path}: missing column {column!r} (needs clip, frame, label)")
    for column in ("frame", "label"):
        values = pd.to_numeric(table[column], errors="coerce")
        wrong = values.isna() | (values != values.round()) | (values < 0) | (values >= 2**53)
        if wrong.any():
            i = int(np.flatnonzero(wrong.to_numpy())[0])
            raise LabelFileError(f"{where(i)}: column {column!r} must hold non-negative integers, got {table[column].iloc[i]!r}")
        table[column] = values.astype(np.int64)
    if table["clip"].isna().any():
        raise LabelFileError(f"{where(int(np.flatnonzero(table['clip'].isna().to_numpy())[0]))}: the clip is empty")
    table["label"] = count_class(table["label"].to_numpy())
    duplicated = table.duplicated(["clip", "frame"])
    if duplicated.any():
        i = int(np.flatnonzero(duplicated.to_numpy())[0])
        row = table.iloc[i]
        raise LabelFileError(f"{where(i)}: frame {row['frame']} of clip {row['clip']!r} is labelled twice")
    if "note" not in table.columns:
        table["note"] = ""
    return table[["clip", "frame", "label", "note"]].reset_index(drop=True)


def _data_lines(text: str) -> list[int]:
    """The 1-based numbers of the lines pandas reads as the header and rows (not blank, not comments)."""
    return [n for n, line in enumerate(text.splitlines(), start=1) if line.strip() and not line.lstrip().startswith("#")]


def ground_truth(
    frames: pd.DataFrame, voter_columns: list[str], labels: pd.DataFrame | None = None
) -> pd.DataFrame:
    """The label of every frame and where it came from.

    Args:
        frames: one row per frame with ``clip``, ``frame`` and the face count of each voter.
        voter_columns: the columns holding the voters' face counts.
        labels: hand-checked (or a user's) labels, as :func:`read_labels` returns; they win.

    Returns:
        ``frames`` with ``label`` and ``label_source`` added: ``unanimous`` (every voter agreed),
        ``hand`` (from the labels file) or ``majority`` (voters disagreed and no label was
        given: the majority, flagged so that a build can say how many frames nobody checked).
    """
    if not voter_columns:
        raise ValueError("ground truth needs at least one voter column")
    missing = [c for c in ("clip", "frame", *voter_columns) if c not in frames.columns]
    if missing:
        raise ValueError(f"frames table lacks the column(s) {missing}")
    out = frames.copy()
    label, unanimous = vote(count_class(out[voter_columns].to_numpy()))
    out["label"] = label
    out["label_source"] = np.where(unanimous, "unanimous", "majority")
    if labels is not None and len(labels):
        keyed = labels.set_index(["clip", "frame"])["label"]
        index = pd.MultiIndex.from_arrays([out["clip"].astype(str), out["frame"].astype(np.int64)])
        given = keyed.reindex(index).to_numpy()
        has = ~pd.isna(given)
        out.loc[has, "label"] = given[has].astype(np.int64)
        out.loc[has, "label_source"] = "hand"
    out["label"] = out["label"].astype(np.int64)
    return out
