"""The per-scan table: one row per scan of every drive, everything the scenario needs from it.

Simulated drives and a user's recorded scans meet here. A scan table has one row per
``(drive, t)`` with these columns (the *scan table format*):

==================  =====================================================================
``drive``           integer id of the drive (a continuous recording)
``t``               step within the drive, ``0..L-1`` (consecutive scans, 10 Hz)
``split``           ``fit`` (trains the robot and cloud models), ``train``, ``val`` or ``test``
``label``           the task's class, ``0..3`` (:data:`~offbench.envs.lidar.world.CLASS_NAMES`)
``speed``           the robot's speed in m/s
``payload_bytes``   bytes of the scan's message: returns x 16 (x, y, z, intensity float32)
``scan_change``     share of lasers whose range changed by > 0.5 m since the previous scan
``robot_<name>``    the robot model's features (:data:`.features.ROBOT_FEATURE_NAMES`)
``cloud_<name>``    the cloud model's features (:func:`.features.cloud_feature_names`)
``desc_<i>``        the path descriptor (a unit vector; :func:`.features.path_descriptor`)
==================  =====================================================================

:func:`simulate_scan_table` makes one from simulated drives; :func:`scan_table_from_point_clouds`
makes one from a directory of ``.npy`` point clouds and a labels file; a user's own table in this
format can be read with :func:`read_scan_table`.
"""

from __future__ import annotations

import math
import multiprocessing
import re
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from offbench.envs.lidar.features import (
    ROBOT_FEATURE_NAMES,
    FeatureSpec,
    cloud_feature_names,
    cloud_features,
    path_descriptor,
    points_to_range_image,
    robot_features,
    scan_change,
)
from offbench.envs.lidar.render import scan_drive
from offbench.envs.lidar.scanner import ScannerSpec
from offbench.envs.lidar.world import CLASS_NAMES, WorldConfig, simulate_drive
from offbench.errors import first_line
from offbench.threads import torch_threads

__all__ = [
    "DATA_SPLITS",
    "BYTES_PER_POINT",
    "DriveSet",
    "ScanTableError",
    "simulate_scan_table",
    "simulate_drive_scans",
    "scan_table_from_point_clouds",
    "read_scan_labels",
    "load_point_cloud",
    "LABELS_COLUMNS",
    "INTENSITY_RANGE",
    "MAX_POINT_METRES",
    "read_scan_table",
    "validate_scan_table",
    "feature_columns",
    "class_shares",
]

#: Splits of a scan table: ``fit`` drives train the robot and cloud models; the others give traces.
DATA_SPLITS = ("fit", "train", "val", "test")
#: Bytes per point of a scan message: x, y, z, intensity as float32.
BYTES_PER_POINT = 16
_SPLIT_CODES = {name: i for i, name in enumerate(DATA_SPLITS)}


class ScanTableError(ValueError):
    """A scan table (or point-cloud directory) that cannot be used (the message names the problem)."""


@dataclass(frozen=True)
class DriveSet:
    """Which drives to simulate: how many per split, how long, from which seed.

    Attributes:
        seed: the data seed; every drive's seed derives from it, its split and its index, so
            splits never share a drive.
        steps: scans per drive.
        drives: drives per split (``fit``, ``train``, ``val``, ``test``).
    """

    seed: int = 0
    steps: int = 400
    drives: Mapping[str, int] = field(default_factory=lambda: {"fit": 8, "train": 10, "val": 8, "test": 8})

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"the data seed must be a non-negative integer, got {self.seed!r}")
        if self.steps < 2:
            raise ValueError(f"a drive needs at least 2 steps, got {self.steps}")
        unknown = sorted(set(self.drives) - set(DATA_SPLITS))
        if unknown:
            raise ValueError(f"unknown split(s) {unknown}; drives are counted per split of {DATA_SPLITS}")
        for name, count in self.drives.items():
            if isinstance(count, bool) or not isinstance(count, int) or count < 0:
                raise ValueError(f"drives[{name!r}] must be a non-negative integer, got {count!r}")
        object.__setattr__(self, "drives", {k: int(self.drives.get(k, 0)) for k in DATA_SPLITS})

    def drive_seed(self, split: str, index: int) -> int:
        """The seed of drive ``index`` of ``split`` (disjoint from every other drive's)."""
        state = np.random.SeedSequence(entropy=self.seed, spawn_key=(_SPLIT_CODES[split], index)).generate_state(2)
        return int((int(state[0]) << 32 | int(state[1])) & ((1 << 63) - 1))

    def to_dict(self) -> dict:
        """Plain-dict form (cache keys, provenance)."""
        return {"seed": self.seed, "steps": self.steps, "drives": dict(self.drives)}


def feature_columns(fs: FeatureSpec) -> tuple[list[str], list[str], list[str]]:
    """Column names of the robot features, the cloud features and the descriptor."""
    robot = [f"robot_{n}" for n in ROBOT_FEATURE_NAMES]
    cloud = [f"cloud_{n}" for n in cloud_feature_names(fs)]
    desc = [f"desc_{i}" for i in range(fs.profile_bins + 1)]
    return robot, cloud, desc


def _scan_rows(
    spec: ScannerSpec, fs: FeatureSpec, ranges: torch.Tensor, intensity: torch.Tensor, previous: torch.Tensor | None
) -> dict[str, np.ndarray]:
    """Features of a batch of consecutive scans (``previous``: the scan before the first, or None)."""
    robot_cols, cloud_cols, desc_cols = feature_columns(fs)
    before = torch.cat([ranges[:1] if previous is None else previous[None], ranges[:-1]])
    change = scan_change(spec, before, ranges)
    if previous is None:
        change[0] = 0.0  # the first scan of a recording has nothing to compare with
    out: dict[str, np.ndarray] = {
        "payload_bytes": ((ranges > 0).flatten(1).sum(1) * BYTES_PER_POINT).numpy().astype(np.int64),
        "scan_change": change.numpy(),
    }
    for names, values in (
        (robot_cols, robot_features(spec, fs, ranges, intensity)),
        (cloud_cols, cloud_features(spec, fs, ranges, intensity)),
        (desc_cols, path_descriptor(spec, fs, ranges)),
    ):
        for i, name in enumerate(names):
            out[name] = values[:, i].numpy()
    return out


def simulate_drive_scans(
    world: WorldConfig, scanner: ScannerSpec, features: FeatureSpec, steps: int, seed: int, batch: int = 16
) -> pd.DataFrame:
    """The scan table rows of one simulated drive (columns ``t, label, speed`` and the features)."""
    with torch_threads(1):
        drive = simulate_drive(world, steps, seed)
        columns: dict[str, list[np.ndarray]] = {}
        previous = None
        for _, ranges, intensity in scan_drive(drive, scanner, seed, batch=batch):
            for key, value in _scan_rows(scanner, features, ranges, intensity, previous).items():
                columns.setdefault(key, []).append(value)
            previous = ranges[-1]
    frame = pd.DataFrame({k: np.concatenate(v) for k, v in columns.items()})
    frame.insert(0, "speed", drive.speed)
    frame.insert(0, "label", drive.label)
    frame.insert(0, "t", np.arange(drive.steps))
    return frame


def _simulate_job(job: tuple) -> pd.DataFrame:
    return simulate_drive_scans(*job)


def simulate_scan_table(
    drives: DriveSet,
    world: WorldConfig | None = None,
    scanner: ScannerSpec | None = None,
    features: FeatureSpec | None = None,
    *,
    workers: int = 1,
    batch: int = 16,
) -> pd.DataFrame:
    """Simulate every drive of a :class:`DriveSet` and return its scan table.

    Args:
        drives: which drives.
        world: the streets (default :class:`WorldConfig`).
        scanner: the scanner (default :class:`ScannerSpec`, a VLP-16).
        features: where the features look (default :class:`FeatureSpec`).
        workers: processes that simulate drives side by side (each on one torch thread); the
            table is the same for any number.
        batch: scans cast at once (does not change the results).

    Returns:
        The scan table, drives numbered ``0, 1, ...`` in split order.

    Raises:
        ValueError: if the drive set has no drives or ``workers < 1``.
    """
    world = world or WorldConfig()
    scanner = scanner or ScannerSpec()
    features = features or FeatureSpec()
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    plan = [(split, index) for split in DATA_SPLITS for index in range(drives.drives[split])]
    if not plan:
        raise ValueError("the drive set has no drives")
    jobs = [(world, scanner, features, drives.steps, drives.drive_seed(split, index), batch) for split, index in plan]
    if workers == 1 or len(jobs) == 1:
        frames = [_simulate_job(job) for job in jobs]
    else:
        # Spawned workers: a forked copy of a process that already runs torch threads can hang.
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context) as pool:
            frames = list(pool.map(_simulate_job, jobs))
    for drive_id, ((split, _), frame) in enumerate(zip(plan, frames)):
        frame.insert(0, "split", split)
        frame.insert(0, "drive", drive_id)
    return pd.concat(frames, ignore_index=True)


def validate_scan_table(frame: pd.DataFrame, fs: FeatureSpec, source: str = "scan table") -> pd.DataFrame:
    """Check a scan table's columns and values; return it sorted by ``(drive, t)``.

    Raises:
        ScanTableError: naming the missing or mistyped column, or the inconsistency found.
    """
    robot_cols, cloud_cols, desc_cols = feature_columns(fs)
    required = ["drive", "t", "split", "label", "speed", "payload_bytes", "scan_change", *robot_cols, *cloud_cols, *desc_cols]
    for column in required:
        if column not in frame.columns:
            raise ScanTableError(f"{source}: missing column {column!r}")
    for column in ("drive", "t", "label"):
        if not pd.api.types.is_integer_dtype(frame[column].dtype):
            raise ScanTableError(f"{source}: column {column!r} must be integer, got {frame[column].dtype}")
    numeric = ["speed", "payload_bytes", "scan_change", *robot_cols, *cloud_cols, *desc_cols]
    for column in numeric:
        if not pd.api.types.is_numeric_dtype(frame[column].dtype):
            raise ScanTableError(f"{source}: column {column!r} must be numeric, got {frame[column].dtype}")
        if not np.isfinite(frame[column].to_numpy(np.float64)).all():
            raise ScanTableError(f"{source}: column {column!r} holds missing or infinite values")
    bad_split = sorted(set(frame["split"].astype(str)) - set(DATA_SPLITS))
    if bad_split:
        raise ScanTableError(f"{source}: unknown split(s) {bad_split}; use {', '.join(DATA_SPLITS)}")
    labels = frame["label"].to_numpy()
    if labels.size and (labels.min() < 0 or labels.max() >= len(CLASS_NAMES)):
        raise ScanTableError(f"{source}: labels must lie in 0..{len(CLASS_NAMES) - 1} ({', '.join(CLASS_NAMES)})")
    if (frame["payload_bytes"] < 0).any() or (frame["speed"] < 0).any():
        raise ScanTableError(f"{source}: payload_bytes and speed must be >= 0")
    change = frame["scan_change"].to_numpy()
    if change.size and (change.min() < 0 or change.max() > 1):
        raise ScanTableError(f"{source}: scan_change must lie in [0, 1]")
    frame = frame.sort_values(["drive", "t"], kind="stable").reset_index(drop=True)
    per_drive = frame.groupby("drive")
    if (per_drive["split"].nunique() > 1).any():
        raise ScanTableError(f"{source}: every drive must belong to one split")
    steps = per_drive["t"].agg(lambda t: bool((t.to_numpy() == np.arange(len(t))).all()))
    if not steps.all():
        bad = int(steps.index[~steps.to_numpy()][0])
        raise ScanTableError(f"{source}: drive {bad} must have the steps t = 0, 1, ... without gaps")
    if len(frame) == 0:
        raise ScanTableError(f"{source}: no rows")
    return frame


def read_scan_table(path: str | Path, fs: FeatureSpec | None = None) -> pd.DataFrame:
    """Read and validate a scan table from a Parquet or CSV file.

    Raises:
        ScanTableError: if the file is missing or unreadable, or a column is missing or wrong.
    """
    path = Path(path)
    if not path.is_file():
        raise ScanTableError(f"scan table not found: {path}")
    try:
        frame = pd.read_csv(path) if path.suffix.lower() == ".csv" else pd.read_parquet(path)
    except Exception as exc:  # pandas and pyarrow raise many types for a bad file
        raise ScanTableError(f"{path} is not a readable scan table: {exc}") from None
    return validate_scan_table(frame, fs or FeatureSpec(), source=str(path))


#: Columns of a point-cloud directory's ``labels.csv``, one row per scan.
LABELS_COLUMNS = ("drive", "t", "split", "label", "speed", "file")
#: Intensity of a recorded point: a VLP-16 reports 0-255 (as the simulated scanner does).
INTENSITY_RANGE = (0.0, 255.0)
#: Farthest coordinate of a recorded point, metres. A VLP-16 sees 100 m; a point 10 km away is a
#: unit error (millimetres for metres), and squared ranges of points beyond 1.8e19 m overflow the
#: float32 the features are computed in.
MAX_POINT_METRES = 10_000.0
_INT64 = (-(2**63), 2**63 - 1)
_INTEGER = re.compile(r"[+-]?[0-9]+")


def _bad_row(path: Path, line: int, column: str, rule: str, value: str) -> ScanTableError:
    return ScanTableError(f"{path}, line {line}: column {column!r} must be {rule}, got {value[:40]!r}")


def _parse_labels_row(path: Path, line: int, row: Mapping[str, str]) -> tuple[int, int, str, int, float, str]:
    """One row of labels.csv, checked: ``(drive, t, split, label, speed, file)``."""
    values = []
    for column in ("drive", "t"):
        text = row[column].strip()
        value = int(text) if _INTEGER.fullmatch(text) else None
        low = 0 if column == "t" else _INT64[0]
        if value is None or not low <= value <= _INT64[1]:
            raise _bad_row(path, line, column, "an integer" + (" >= 0" if column == "t" else ""), row[column])
        values.append(value)
    split = row["split"].strip()
    if split not in DATA_SPLITS:
        raise _bad_row(path, line, "split", f"one of {', '.join(DATA_SPLITS)}", row["split"])
    label_text = row["label"].strip()
    if label_text in CLASS_NAMES:
        label = CLASS_NAMES.index(label_text)
    elif label_text.isascii() and label_text.isdigit() and int(label_text) < len(CLASS_NAMES):
        label = int(label_text)
    else:
        rule = f"a class 0..{len(CLASS_NAMES) - 1} or its name ({', '.join(CLASS_NAMES)})"
        raise _bad_row(path, line, "label", rule, row["label"])
    try:
        speed = float(row["speed"])
    except ValueError:
        speed = math.nan
    if not (math.isfinite(speed) and speed >= 0):
        raise _bad_row(path, line, "speed", "a number of m/s >= 0", row["speed"])
    file = row["file"].strip()
    if not file:
        raise _bad_row(path, line, "file", "the .npy file of the scan", row["file"])
    return values[0], values[1], split, label, speed, file


def read_scan_labels(directory: str | Path) -> pd.DataFrame:
    """The ``labels.csv`` of a point-cloud directory, checked whole before any cloud is read.

    Every row is checked (the message names the file, the line and the column), then the table:
    each ``(drive, t)`` once, each drive's steps ``0, 1, ...`` without gaps and in one split,
    every point-cloud file present.

    Returns:
        One row per scan, columns :data:`LABELS_COLUMNS` (``label`` as a class id), sorted by
        ``(drive, t)``.

    Raises:
        ScanTableError: naming the file, and the line where one is to blame.
    """
    directory = Path(directory)
    path = directory / "labels.csv"
    if not path.is_file():
        raise ScanTableError(f"{directory}: no labels.csv (one row per scan: {', '.join(LABELS_COLUMNS)})")
    try:
        raw = pd.read_csv(path, dtype=str, keep_default_na=False, skip_blank_lines=False)
    except pd.errors.EmptyDataError:
        raise ScanTableError(f"{path} is empty: it needs the header {','.join(LABELS_COLUMNS)} and one row per scan") from None
    except (pd.errors.ParserError, UnicodeDecodeError, OSError) as exc:
        raise ScanTableError(f"{path} is not a readable CSV file: {first_line(exc)}") from None
    missing = [c for c in LABELS_COLUMNS if c not in raw.columns]
    if missing:
        raise ScanTableError(f"{path}: missing column(s) {', '.join(missing)} (needs {', '.join(LABELS_COLUMNS)})")
    # Line numbers: the header is line 1 and blank lines are kept as empty rows, then skipped.
    rows, kept = [], []
    for index, row in enumerate(raw[list(LABELS_COLUMNS)].to_dict("records")):
        if all(not str(v).strip() for v in row.values()):
            continue
        rows.append((index + 2, *_parse_labels_row(path, index + 2, row)))
        kept.append(index)
    if not rows:
        raise ScanTableError(f"{path} has a header but no rows (one row per scan)")
    table = pd.DataFrame(rows, columns=["line", *LABELS_COLUMNS])
    # The speeds as pandas reads numbers (what the scan table always held), now that each parses.
    speeds = pd.read_csv(path, usecols=["speed"], dtype={"speed": np.float64}, skip_blank_lines=False)["speed"]
    table["speed"] = speeds.to_numpy()[kept]
    table = table.sort_values(["drive", "t"], kind="stable").reset_index(drop=True)
    twice = table.duplicated(["drive", "t"], keep=False)
    if twice.any():
        first, second = table.loc[twice, "line"].iloc[:2]
        drive, t = table.loc[twice, ["drive", "t"]].iloc[0]
        raise ScanTableError(f"{path}, lines {first} and {second}: drive {drive}, t {t} listed twice")
    for drive, group in table.groupby("drive", sort=True):
        if group["split"].nunique() > 1:
            raise ScanTableError(f"{path}: drive {drive} has rows in several splits ({', '.join(sorted(set(group['split'])))})")
        steps = group["t"].to_numpy()
        if not (steps == np.arange(len(steps))).all():
            gap = int(np.flatnonzero(steps != np.arange(len(steps)))[0])
            raise ScanTableError(f"{path}: drive {drive} must have the steps t = 0, 1, ... without gaps; "
                                 f"t = {gap} is missing")
    for line, name in zip(table["line"], table["file"]):
        if not (directory / name).is_file():
            raise ScanTableError(f"{path}, line {line}: point cloud {name!r} not found in {directory}")
    return table.drop(columns="line")


def load_point_cloud(file: Path, scanner: ScannerSpec) -> tuple[torch.Tensor, torch.Tensor]:
    """One recorded scan's range image, refusing a cloud outside the documented format.

    Raises:
        ScanTableError: naming the file: not a numeric ``[P, 3]`` or ``[P, 4]`` array, values that
            are not finite, a coordinate beyond :data:`MAX_POINT_METRES` or an intensity outside
            :data:`INTENSITY_RANGE`.
    """
    try:
        points = np.load(file, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise ScanTableError(f"{file}: not a readable .npy array ({first_line(exc, 'unreadable')})") from None
    if not (isinstance(points, np.ndarray) and np.issubdtype(points.dtype, np.number)) or points.dtype.kind == "c":
        raise ScanTableError(f"{file}: a point cloud must be a real-valued array, got {getattr(points, 'dtype', type(points))}")
    try:
        cloud = torch.from_numpy(np.asarray(points, np.float32))
        if cloud.ndim == 2 and cloud.shape[1] in (3, 4) and bool(torch.isfinite(cloud).all()):
            far = float(cloud[:, :3].abs().max()) if len(cloud) else 0.0
            if far > MAX_POINT_METRES:
                raise ValueError(f"a coordinate is {far:g} m from the sensor, beyond {MAX_POINT_METRES:g} m "
                                 "(coordinates are metres)")
            if cloud.shape[1] == 4 and len(cloud):
                low, high = float(cloud[:, 3].min()), float(cloud[:, 3].max())
                if low < INTENSITY_RANGE[0] or high > INTENSITY_RANGE[1]:
                    raise ValueError(f"intensity (column 4) must lie in [0, 255], got values from {low:g} to {high:g}")
        return points_to_range_image(scanner, cloud)
    except ValueError as exc:
        raise ScanTableError(f"{file}: {exc}") from None


def scan_table_from_point_clouds(
    directory: str | Path,
    scanner: ScannerSpec | None = None,
    features: FeatureSpec | None = None,
) -> pd.DataFrame:
    """Build a scan table from recorded point clouds.

    The directory holds ``labels.csv`` with one row per scan: ``drive`` (integer), ``t``
    (integer, consecutive within a drive), ``split`` (``fit``, ``train``, ``val`` or ``test``),
    ``label`` (``0..3`` or a class name, mixed freely), ``speed`` (m/s, >= 0) and ``file`` (the
    ``.npy`` file of the scan, relative to the directory). Each ``.npy`` file holds a ``[P, 4]``
    (or ``[P, 3]``) array: sensor-frame x (ahead), y (left), z (up from the optical centre) in
    metres (within :data:`MAX_POINT_METRES`) and intensity in [0, 255].
    ``scanner.mount_height`` must be the height of the optical centre above the ground.
    ``labels.csv`` is checked whole (:func:`read_scan_labels`) before any point cloud is read.

    Raises:
        ScanTableError: for a missing file or column, a bad row (naming its line) or a malformed
            point cloud (naming the file).
    """
    directory = Path(directory)
    scanner = scanner or ScannerSpec()
    features = features or FeatureSpec()
    table = read_scan_labels(directory)
    rows: dict[str, list[np.ndarray]] = {}
    for _, group in table.groupby("drive", sort=True):
        previous = None
        for start in range(0, len(group), 16):
            files = group["file"].iloc[start : start + 16]
            images = [load_point_cloud(directory / str(name), scanner) for name in files]
            ranges = torch.stack([r for r, _ in images])
            intensity = torch.stack([i for _, i in images])
            for key, value in _scan_rows(scanner, features, ranges, intensity, previous).items():
                rows.setdefault(key, []).append(value)
            previous = ranges[-1]
    out = table[["drive", "t", "split", "label", "speed"]].copy()
    for key, value in rows.items():
        out[key] = np.concatenate(value)
    return validate_scan_table(out, features, source=str(directory))


def class_shares(labels: np.ndarray) -> dict[str, float]:
    """The share of each class among ``labels`` (by class name)."""
    counts = np.bincount(np.asarray(labels, dtype=np.int64), minlength=len(CLASS_NAMES))
    total = max(int(counts.sum()), 1)
    return {name: float(c) / total for name, c in zip(CLASS_NAMES, counts)}

