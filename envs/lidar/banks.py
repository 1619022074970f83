"""From drives to trace banks: simulate (or read) the scans, fit the models, cut the traces.

The pipeline, each stage cached (see :mod:`.cache`):

1. **Scan table** (:mod:`.scans`): one row per scan of every drive, simulated from
   :class:`LidarDataConfig` or read from a user's table or point-cloud directory.
2. **Models** (:mod:`.models`): the robot's and the cloud's classifiers, fitted on the ``fit``
   drives.
3. **Banks**: traces of ``horizon`` steps cut from the ``train``, ``val`` and ``test`` drives,
   every ``train_stride`` steps on training drives (overlapping windows: more varied training
   episodes from the same scans) and every ``eval_stride`` steps on validation and test drives.
   Per step: the label, both models' prediction and confidence, the features ``scan_change``,
   ``speed`` (m/s / 10) and ``payload`` (returns / lasers, i.e. the payload over a full scan's
   28,800 x 16 bytes), the path descriptor as the embedding and the payload in bytes.

Trace ids are ``drive * 100000 + start step``, so a trace names where it was cut from.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from offbench.atomic import atomic_write
from offbench.envs.lidar.cache import cache_dir, cache_key
from offbench.envs.lidar.features import FeatureSpec
from offbench.envs.lidar.models import ModelConfig, fit_cloud_model, fit_robot_model
from offbench.envs.lidar.scanner import ScannerSpec
from offbench.envs.lidar.scans import (
    BYTES_PER_POINT,
    DATA_SPLITS,
    DriveSet,
    class_shares,
    feature_columns,
    read_scan_table,
    scan_table_from_point_clouds,
    simulate_scan_table,
)
from offbench.envs.lidar.world import CLASS_NAMES, WorldConfig
from offbench.envs.traces import TraceBank

__all__ = [
    "GENERATOR",
    "GENERATOR_VERSION",
    "TRACE_SPLITS",
    "BANK_FEATURES",
    "LidarDataConfig",
    "LidarBanks",
    "build_scan_table",
    "banks_from_scan_table",
    "build_lidar_banks",
    "MAX_SIMULATED_SCANS",
]

#: Name and version of this generator, recorded in every bank's provenance and cache key; bump
#: the version whenever the simulator, features or models change their numbers.
GENERATOR = "offbench.envs.lidar"
GENERATOR_VERSION = 2
#: Splits that hold traces (``fit`` drives only train the models).
TRACE_SPLITS = ("train", "val", "test")
#: The bank's feature columns, in order.
BANK_FEATURES = ("scan_change", "speed", "payload")
#: Speed that maps to 1.0 in the ``speed`` feature (m/s).
SPEED_SCALE = 10.0
_TRACE_ID_STRIDE = 100_000


#: Below this many scans a second worker process costs more to start (it imports torch and
#: scikit-learn again) than it saves.
_PARALLEL_SCANS = 2000


def _default_workers(scans: int) -> int:
    return max(1, min(2, os.cpu_count() or 1)) if scans >= _PARALLEL_SCANS else 1


#: Most scans a simulated scan table may hold (drives of every split times ``drive_steps``):
#: about 57 times the default's 17,600. Each scan takes some 11 ms of ray casting and features
#: (measured on a busy 2-core host) and a row of about 250 bytes, so this is 3 CPU-hours (1.5 h
#: on two cores) and a quarter of a gigabyte; a larger request (``drive_steps=10**9``) would run
#: for years, then exhaust memory.
MAX_SIMULATED_SCANS = 1_000_000


@dataclass(frozen=True)
class LidarDataConfig:
    """Everything that determines a LIDAR scenario's banks.

    Attributes:
        seed: the data seed (drives, noise, models).
        drive_steps: scans per simulated drive.
        drives: simulated drives per split of :data:`~offbench.envs.lidar.scans.DATA_SPLITS`.
        horizon: steps per trace ``T``.
        train_stride: steps between the starts of training traces.
        eval_stride: steps between the starts of validation and test traces.
        world: the streets.
        scanner: the scanner.
        features: where the features look.
        models: the classifiers' hyperparameters.
    """

    seed: int = 0
    drive_steps: int = 440
    drives: Mapping[str, int] = field(default_factory=lambda: {"fit": 10, "train": 10, "val": 10, "test": 10})
    horizon: int = 80
    train_stride: int = 10
    eval_stride: int = 40
    world: WorldConfig = field(default_factory=WorldConfig)
    scanner: ScannerSpec = field(default_factory=ScannerSpec)
    features: FeatureSpec = field(default_factory=FeatureSpec)
    models: ModelConfig = field(default_factory=ModelConfig)

    def __post_init__(self) -> None:
        # Hashable (the in-process cache keys on it) and validated by DriveSet.
        object.__setattr__(self, "drives", tuple(sorted(dict(self.drives).items())))
        self.drive_set()
        for name in ("horizon", "train_stride", "eval_stride"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.drive_steps < self.horizon:
            raise ValueError(f"drive_steps ({self.drive_steps}) must be >= horizon ({self.horizon})")
        scans = self.drive_steps * sum(count for _, count in self.drives)
        if scans > MAX_SIMULATED_SCANS:
            raise ValueError(
                f"drives x drive_steps ask for {scans:,} simulated scans, more than {MAX_SIMULATED_SCANS:,} "
                "(each takes some 11 ms of ray casting: a million is 3 CPU-hours)"
            )

    def drive_set(self) -> DriveSet:
        """The simulated drives."""
        return DriveSet(seed=self.seed, steps=self.drive_steps, drives=dict(self.drives))

    def scan_key(self) -> dict[str, Any]:
        """What the simulated scan table depends on."""
        return {
            "generator": GENERATOR,
            "version": GENERATOR_VERSION,
            "drives": self.drive_set().to_dict(),
            "world": self.world.to_dict(),
            "scanner": self.scanner.to_dict(),
            "features": self.features.to_dict(),
        }

    def bank_key(self) -> dict[str, Any]:
        """What the banks depend on besides the scan table."""
        return {
            "version": GENERATOR_VERSION,
            "seed": self.seed,
            "horizon": self.horizon,
            "train_stride": self.train_stride,
            "eval_stride": self.eval_stride,
            "models": self.models.to_dict(),
            "features": self.features.to_dict(),
            "rays": self.scanner.rays,
        }

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (provenance)."""
        return {**self.scan_key(), **self.bank_key()}


@dataclass(frozen=True)
class LidarBanks:
    """The banks of the three trace splits, with what they were built from.

    Attributes:
        banks: ``{"train", "val", "test"}`` -> :class:`~offbench.envs.traces.TraceBank` (with
            per-step ``payload_bytes``: the bytes of each step's scan message).
        summary: class shares, accuracies and payload statistics per split (JSON-serialisable).
    """

    banks: dict[str, TraceBank]
    summary: dict[str, Any]


# ----------------------------------------------------------------------------- scan tables
def _scan_file_key(scans: str | Path) -> dict[str, Any]:
    """Identity of a user's scan table or point-cloud directory (path, sizes, times)."""
    path = Path(scans).expanduser().resolve()
    if not path.exists():
        raise ValueError(f"scans not found: {scans} (give a scan table file or a directory of .npy point clouds)")
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    return {"path": str(path), "files": [(str(p.relative_to(path.parent)), p.stat().st_size, p.stat().st_mtime_ns) for p in files]}


def _read_parquet(path: Path) -> pd.DataFrame:
    return pd.read_parquet(path)


def _write_parquet(path: Path, frame: pd.DataFrame) -> None:
    atomic_write(path, lambda tmp: frame.to_parquet(tmp, index=False))


def build_scan_table(
    cfg: LidarDataConfig,
    *,
    scans: str | Path | None = None,
    workers: int | None = None,
    use_cache: bool = True,
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """The scan table of a config: simulated (cached on disk), or a user's.

    Args:
        cfg: the config (its drives, world, scanner and features).
        scans: a user's scan table (Parquet or CSV) or a directory of ``.npy`` point clouds with a
            ``labels.csv`` (see :mod:`.scans`); None simulates.
        workers: processes for the simulation (default: 2 on a machine with 2 or more cores when
            there are at least 2,000 scans to simulate, else 1).
        use_cache: read and write the on-disk cache.

    Returns:
        ``(table, source)``: the validated table and a description of where it came from.
    """
    if scans is not None:
        source = {"kind": "user", **_scan_file_key(scans)}
        path = Path(scans).expanduser()
        if path.is_file():
            return read_scan_table(path, cfg.features), source
        # Point clouds need the features computed: cache them like a simulation.
        key = cache_key({"source": source, "scanner": cfg.scanner.to_dict(), "features": cfg.features.to_dict(), "version": GENERATOR_VERSION})
        file = cache_dir() / f"scans-user-{key}.parquet"
        if use_cache and file.is_file():
            return read_scan_table(file, cfg.features), source
        table = scan_table_from_point_clouds(path, cfg.scanner, cfg.features)
        if use_cache:
            _write_parquet(file, table)
        return table, source
    key = cache_key(cfg.scan_key())
    source = {"kind": "simulated", "key": key, **cfg.scan_key()}
    file = cache_dir() / f"scans-{key}.parquet"
    if use_cache and file.is_file():
        return _read_parquet(file), source
    drives = cfg.drive_set()
    scans_needed = drives.steps * sum(drives.drives.values())
    table = simulate_scan_table(
        drives, cfg.world, cfg.scanner, cfg.features, workers=workers or _default_workers(scans_needed)
    )
    if use_cache:
        _write_parquet(file, table)
    return table, source


# ------------------------------------------------------------------------------------ banks
def _windows(table: pd.DataFrame, split: str, horizon: int, stride: int) -> list[np.ndarray]:
    """Row indices of every trace of a split: ``horizon`` consecutive scans of one drive."""
    out = []
    rows = table.index[table["split"] == split].to_numpy()
    drives = table.loc[rows, "drive"].to_numpy()
    for drive in np.unique(drives):
        idx = rows[drives == drive]  # sorted by t (the table is)
        for start in range(0, len(idx) - horizon + 1, stride):
            out.append(idx[start : start + horizon])
    return out


def banks_from_scan_table(
    table: pd.DataFrame, cfg: LidarDataConfig, provenance: dict[str, Any] | None = None
) -> LidarBanks:
    """Fit the models on the ``fit`` drives and cut the trace banks of the other splits.

    Args:
        table: a validated scan table.
        cfg: the config (horizon, strides, features, models, seed).
        provenance: recorded in every bank (the scan table's source).

    Returns:
        The :class:`LidarBanks`.

    Raises:
        ValueError: if a split has no drive long enough for one trace, or there are no fit drives.
    """
    robot_cols, cloud_cols, desc_cols = feature_columns(cfg.features)
    table = table.sort_values(["drive", "t"], kind="stable").reset_index(drop=True)
    robot = fit_robot_model(table, robot_cols, cfg.models, cfg.seed)
    cloud = fit_cloud_model(table, cloud_cols, cfg.models, cfg.seed)
    robot_pred, robot_conf = robot.predict(table)
    cloud_pred, cloud_conf = cloud.predict(table)
    label = table["label"].to_numpy(np.int64)
    features = np.stack(
        [
            table["scan_change"].to_numpy(np.float32),
            np.clip(table["speed"].to_numpy(np.float32) / SPEED_SCALE, 0.0, 1.0),
            np.clip(table["payload_bytes"].to_numpy(np.float32) / (cfg.scanner.rays * BYTES_PER_POINT), 0.0, 1.0),
        ],
        axis=1,
    )
    embedding = table[desc_cols].to_numpy(np.float32)
    payload = table["payload_bytes"].to_numpy(np.float64)

    summary: dict[str, Any] = {"classes": list(CLASS_NAMES), "splits": {}}
    for split in DATA_SPLITS:
        mask = (table["split"] == split).to_numpy()
        if not mask.any():
            continue
        summary["splits"][split] = {
            "drives": int(table.loc[mask, "drive"].nunique()),
            "scans": int(mask.sum()),
            "class_shares": class_shares(label[mask]),
            "robot_accuracy": float(np.mean(robot_pred[mask] == label[mask])),
            "cloud_accuracy": float(np.mean(cloud_pred[mask] == label[mask])),
            "robot_confidence": float(np.mean(robot_conf[mask])),
            "cloud_confidence": float(np.mean(cloud_conf[mask])),
            "payload_bytes_mean": float(np.mean(payload[mask])),
            "payload_bytes_std": float(np.std(payload[mask])),
        }

    base = {
        "generator": GENERATOR,
        "version": GENERATOR_VERSION,
        "seed": cfg.seed,
        "parameters": cfg.bank_key(),
        "scans": provenance or {},
        "robot_model": robot.describe(),
        "cloud_model": cloud.describe(),
        "feature_names": list(BANK_FEATURES),
    }
    banks: dict[str, TraceBank] = {}
    for split in TRACE_SPLITS:
        stride = cfg.train_stride if split == "train" else cfg.eval_stride
        windows = _windows(table, split, cfg.horizon, stride)
        if not windows:
            raise ValueError(
                f"the {split!r} split has no drive with at least {cfg.horizon} consecutive scans: "
                "add drives to it or shorten the horizon"
            )
        idx = np.stack(windows)  # [N, T]
        trace_ids = table["drive"].to_numpy(np.int64)[idx[:, 0]] * _TRACE_ID_STRIDE + table["t"].to_numpy(np.int64)[idx[:, 0]]
        banks[split] = TraceBank(
            label=torch.from_numpy(label[idx]),
            robot_pred=torch.from_numpy(robot_pred[idx]),
            robot_conf=torch.from_numpy(robot_conf[idx]),
            cloud_pred=torch.from_numpy(cloud_pred[idx]),
            cloud_conf=torch.from_numpy(cloud_conf[idx]),
            features=torch.from_numpy(features[idx]),
            feature_names=BANK_FEATURES,
            num_classes=len(CLASS_NAMES),
            embedding=torch.from_numpy(embedding[idx]),
            distance_scale=4.0,
            trace_ids=torch.from_numpy(trace_ids),
            provenance={**base, "split": split, "stride": stride},
            payload_bytes=torch.from_numpy(payload[idx]),
        )
        summary["splits"][split]["traces"] = len(windows)
    return LidarBanks(banks=banks, summary=summary)


_BANK_FIELDS = (
    "label", "robot_pred", "robot_conf", "cloud_pred", "cloud_conf", "features", "embedding", "trace_ids", "payload_bytes",
)


def _save_banks(path: Path, banks: LidarBanks) -> None:
    blob = {
        "splits": {name: {f: getattr(bank, f) for f in _BANK_FIELDS} for name, bank in banks.banks.items()},
        "provenance": {name: bank.provenance for name, bank in banks.banks.items()},
        "summary": banks.summary,
    }
    atomic_write(path, lambda tmp: torch.save(blob, tmp))


def _load_banks(path: Path) -> LidarBanks:
    blob = torch.load(path, weights_only=True)
    banks = {
        name: TraceBank(
            **{f: fields[f] for f in _BANK_FIELDS},
            feature_names=BANK_FEATURES,
            num_classes=len(CLASS_NAMES),
            distance_scale=4.0,
            provenance=blob["provenance"][name],
        )
        for name, fields in blob["splits"].items()
    }
    return LidarBanks(banks=banks, summary=blob["summary"])


@functools.lru_cache(maxsize=8)
def _cached_banks(
    cfg: LidarDataConfig, scans_key: str | None, scans: str | None, use_cache: bool, directory: str
) -> LidarBanks:
    # ``directory`` (the cache directory) is part of the key only so that moving the cache
    # (``OFFBENCH_CACHE_DIR``) is honoured within a process.
    if scans is None:
        key = cache_key({"scans": cfg.scan_key(), "banks": cfg.bank_key()})
    else:
        key = cache_key({"scans": scans_key, "banks": cfg.bank_key(), "scanner": cfg.scanner.to_dict()})
    file = cache_dir() / f"banks-{key}.pt"
    if use_cache and file.is_file():
        return _load_banks(file)
    table, source = build_scan_table(cfg, scans=scans, use_cache=use_cache)
    banks = banks_from_scan_table(table, cfg, provenance=source)
    if use_cache:
        _save_banks(file, banks)
    return banks


def build_lidar_banks(
    cfg: LidarDataConfig | None = None, *, scans: str | Path | None = None, use_cache: bool = True
) -> LidarBanks:
    """The train, val and test banks of a config (or of a user's scans), cached.

    Cached in-process and on disk (see :mod:`.cache`); the first build of the default config
    simulates 40 drives of 440 scans. The banks are shared between callers: do not modify their
    tensors in place.

    Args:
        cfg: the config (default :class:`LidarDataConfig`).
        scans: a user's scan table or point-cloud directory instead of the simulation.
        use_cache: use the on-disk cache (the in-process cache is always used).

    Returns:
        The :class:`LidarBanks`.
    """
    cfg = cfg or LidarDataConfig()
    scans_key = None
    if scans is not None:
        scans_key = cache_key(_scan_file_key(scans))
        scans = str(Path(scans).expanduser())
    return _cached_banks(cfg, scans_key, scans, use_cache, str(cache_dir()))
