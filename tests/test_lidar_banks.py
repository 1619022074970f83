"""LIDAR banks: splits from disjoint drives, the disk cache, reproducibility, users' own scans."""

from __future__ import annotations

import hashlib
import os
import re
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch

from offbench.envs.lidar import banks as banks_module
from offbench.envs.lidar.banks import BANK_FEATURES, LidarDataConfig, build_lidar_banks, build_scan_table
from offbench.envs.lidar.features import FeatureSpec, range_image_to_points
from offbench.envs.lidar.render import scan_drive
from offbench.envs.lidar.scanner import ScannerSpec
from offbench.envs.lidar.scans import (
    ScanTableError,
    class_shares,
    read_scan_table,
    scan_table_from_point_clouds,
    validate_scan_table,
)
from offbench.envs.lidar.world import CLASS_NAMES, WorldConfig, simulate_drive

#: A few short drives: enough for every split, built in seconds.
_TINY_ARGS = {"drive_steps": 60, "drives": {"fit": 3, "train": 1, "val": 1, "test": 1}, "horizon": 20,
              "train_stride": 10, "eval_stride": 20}
TINY = LidarDataConfig(**_TINY_ARGS)


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    """A cache directory of this module's own (never the user's)."""
    directory = tmp_path_factory.mktemp("lidar-cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("OFFBENCH_CACHE_DIR", str(directory))
        yield directory / "lidar"


@pytest.fixture(scope="module")
def tiny_table(cache):
    return build_scan_table(TINY, workers=1)[0]


def test_banks_have_the_documented_layout(tiny_table):
    banks = build_lidar_banks(TINY)
    for split, bank in banks.banks.items():
        n = {"train": 5, "val": 3, "test": 3}[split]  # (60 - 20) / stride + 1 traces per drive
        assert bank.label.shape == (n, 20) and bank.payload_bytes.shape == (n, 20)
        assert bank.feature_names == BANK_FEATURES and bank.num_classes == len(CLASS_NAMES)
        assert float(bank.features.min()) >= 0.0 and float(bank.features.max()) <= 1.0
        assert torch.allclose(bank.embedding.norm(dim=-1), torch.ones(n, 20), atol=1e-5)
        # A full scan's message: returns x 16 bytes, and the payload feature is its share of 28,800.
        assert torch.allclose(bank.payload_bytes.float() / (28_800 * 16), bank.features[..., 2], atol=1e-6)
        assert bank.provenance["generator"] == "offbench.envs.lidar" and bank.provenance["split"] == split
    summary = banks.summary["splits"]
    assert set(summary) == {"fit", "train", "val", "test"}
    assert summary["fit"]["scans"] == 180 and summary["test"]["traces"] == 3


def test_trace_splits_come_from_disjoint_drives(tiny_table):
    banks = build_lidar_banks(TINY)
    drives = {split: set((bank.trace_ids // 100_000).tolist()) for split, bank in banks.banks.items()}
    assert not (drives["train"] & drives["val"]) and not (drives["train"] & drives["test"])
    assert not (drives["val"] & drives["test"])
    fit = set(tiny_table.loc[tiny_table["split"] == "fit", "drive"])
    assert not fit & set().union(*drives.values())
    # Each trace is the scans it names: its label row is the table's labels from its start step.
    bank = banks.banks["test"]
    drive, start = divmod(int(bank.trace_ids[1]), 100_000)
    rows = tiny_table[(tiny_table["drive"] == drive) & (tiny_table["t"] >= start)].head(20)
    assert rows["label"].tolist() == bank.label[1].tolist()
    assert rows["payload_bytes"].tolist() == bank.payload_bytes[1].tolist()


def test_banks_are_cached_on_disk_and_reused(tiny_table, cache, monkeypatch):
    first = build_lidar_banks(TINY)
    assert list(cache.glob("scans-*.parquet")) and list(cache.glob("banks-*.pt"))
    assert not list(cache.glob(".*.tmp"))  # atomic writes leave no temporary file
    banks_module._cached_banks.cache_clear()

    def no_simulation(*args, **kwargs):
        raise AssertionError("the cached banks should have been read")

    monkeypatch.setattr(banks_module, "simulate_scan_table", no_simulation)
    again = build_lidar_banks(TINY)
    for split in first.banks:
        a, b = first.banks[split], again.banks[split]
        for name in ("label", "robot_pred", "robot_conf", "cloud_pred", "cloud_conf", "features", "embedding", "payload_bytes", "trace_ids"):
            assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_cache_key_changes_with_every_parameter():
    base = TINY.scan_key()
    for changed in (
        LidarDataConfig(**{**_fields(TINY), "seed": 1}),
        LidarDataConfig(**{**_fields(TINY), "drive_steps": 61}),
        LidarDataConfig(**{**_fields(TINY), "world": WorldConfig(crossing_rate=0.3)}),
        LidarDataConfig(**{**_fields(TINY), "scanner": ScannerSpec(dropout=0.03)}),
    ):
        assert changed.scan_key() != base
    assert LidarDataConfig(**{**_fields(TINY), "horizon": 10}).bank_key() != TINY.bank_key()


def _fields(cfg: LidarDataConfig) -> dict:
    return {f: getattr(cfg, f) for f in cfg.__dataclass_fields__} | {"drives": dict(cfg.drives)}


#: The tensors whose bytes make a bank's digest below.
_DIGESTED = ("label", "robot_pred", "robot_conf", "cloud_pred", "cloud_conf", "features", "payload_bytes")

_DIGEST = f"""
import hashlib
from offbench.envs.lidar.banks import LidarDataConfig, build_lidar_banks
bank = build_lidar_banks(LidarDataConfig(**{_TINY_ARGS!r}), use_cache=False).banks["test"]
h = hashlib.sha256()
for name in {_DIGESTED!r}:
    h.update(getattr(bank, name).numpy().tobytes())
print(h.hexdigest())
"""


def _digest(bank) -> str:
    h = hashlib.sha256()
    for name in _DIGESTED:
        h.update(getattr(bank, name).numpy().tobytes())
    return h.hexdigest()


@pytest.mark.slow
@pytest.mark.subprocess
def test_same_seed_same_banks_in_any_process():
    # The same bank built here, in two other processes with other hash seeds: the same bytes.
    bank = build_lidar_banks(TINY, use_cache=False).banks["test"]
    assert all(getattr(bank, name).numel() for name in _DIGESTED)
    here = _digest(bank)
    assert re.fullmatch(r"[0-9a-f]{64}", here) and here != hashlib.sha256().hexdigest()  # not the empty digest
    for hash_seed in ("1", "2"):
        env = {**os.environ, "PYTHONHASHSEED": hash_seed}
        out = subprocess.run([sys.executable, "-c", _DIGEST], capture_output=True, text=True, env=env, check=True)
        assert out.stdout.strip() == here, f"PYTHONHASHSEED={hash_seed}: {out.stdout.strip()!r} != {here!r}"


def test_a_users_scan_table_goes_through_the_same_path(tiny_table, tmp_path):
    path = tmp_path / "my_scans.parquet"
    tiny_table.to_parquet(path)
    mine = build_lidar_banks(TINY, scans=path)
    simulated = build_lidar_banks(TINY)
    for split in ("train", "test"):
        assert torch.equal(mine.banks[split].label, simulated.banks[split].label)
        assert torch.equal(mine.banks[split].cloud_pred, simulated.banks[split].cloud_pred)
        assert torch.equal(mine.banks[split].payload_bytes, simulated.banks[split].payload_bytes)
    assert mine.banks["test"].provenance["scans"]["kind"] == "user"
    csv = tmp_path / "my_scans.csv"
    tiny_table.to_csv(csv, index=False)
    assert len(read_scan_table(csv)) == len(tiny_table)


@pytest.mark.slow
def test_a_directory_of_point_clouds_gives_the_same_features(tiny_table, tmp_path):
    cfg, table = TINY, tiny_table
    spec, rows = ScannerSpec(), []
    drive_ids = iter(range(len(table["drive"].unique())))
    for split in ("fit", "train", "val", "test"):
        for index in range(dict(cfg.drives)[split]):
            drive_id, seed = next(drive_ids), cfg.drive_set().drive_seed(split, index)
            drive = simulate_drive(cfg.world, cfg.drive_steps, seed)
            for steps, ranges, intensity in scan_drive(drive, spec, seed):
                for k, t in enumerate(steps):
                    name = f"d{drive_id}/scan{t:03d}.npy"
                    (tmp_path / f"d{drive_id}").mkdir(exist_ok=True)
                    np.save(tmp_path / name, range_image_to_points(spec, ranges[k], intensity[k]).numpy())
                    rows.append({"drive": drive_id, "t": int(t), "split": split, "label": CLASS_NAMES[drive.label[t]],
                                 "speed": drive.speed[t], "file": name})
    pd.DataFrame(rows).to_csv(tmp_path / "labels.csv", index=False)
    mine, source = build_scan_table(cfg, scans=tmp_path, use_cache=False)
    assert source["kind"] == "user"
    assert (mine["label"].to_numpy() == table["label"].to_numpy()).all()
    assert (mine["payload_bytes"].to_numpy() == table["payload_bytes"].to_numpy()).all()
    numeric = [c for c in table.columns if c.startswith(("robot_", "cloud_", "desc_")) or c == "scan_change"]
    np.testing.assert_allclose(mine[numeric].to_numpy(), table[numeric].to_numpy(), atol=2e-3)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda f: f.drop(columns=["payload_bytes"]), "missing column 'payload_bytes'"),
        (lambda f: f.assign(label=f["label"] + 7), "labels must lie in 0..3"),
        (lambda f: f.assign(split="holdout"), "unknown split"),
        (lambda f: f.assign(label=f["label"].astype(float)), "column 'label' must be integer"),
        (lambda f: f[f["t"] != 5], "without gaps"),
        (lambda f: f.assign(scan_change=2.0), r"scan_change must lie in \[0, 1\]"),
    ],
)
def test_bad_scan_tables_are_refused_with_the_reason(tiny_table, change, message):
    with pytest.raises(ScanTableError, match=message):
        validate_scan_table(change(tiny_table.copy()), FeatureSpec())


def test_bad_configs_and_sources_are_refused(tmp_path):
    with pytest.raises(ValueError, match="drive_steps"):
        LidarDataConfig(drive_steps=10, horizon=20)
    with pytest.raises(ValueError, match="unknown split"):
        LidarDataConfig(drives={"holdout": 1})
    with pytest.raises(ValueError, match="ask for 40,000,000,000 simulated scans, more than 1,000,000"):
        LidarDataConfig(drive_steps=10**9)
    with pytest.raises(ValueError, match="scans not found"):
        build_lidar_banks(TINY, scans=tmp_path / "nothing.parquet")
    with pytest.raises(ScanTableError, match="labels.csv"):
        build_scan_table(TINY, scans=tmp_path, use_cache=False)


@pytest.mark.slow
def test_default_streets_are_balanced():
    # The ground truth alone (no scans): the default world on a few drives.
    cfg = LidarDataConfig()
    labels = np.concatenate(
        [simulate_drive(cfg.world, cfg.drive_steps, cfg.drive_set().drive_seed("test", i)).label for i in range(6)]
    )
    shares = class_shares(labels)
    assert max(shares.values()) <= 0.6
    assert sum(share >= 0.05 for share in shares.values()) >= 3


# ------------------------------------------------------------- a directory of point clouds
def _cloud_dir(root, rows, *, points=None):
    """``labels.csv`` with ``rows`` (lines after the header) and a small valid cloud per ``.npy`` named."""
    root.mkdir(parents=True, exist_ok=True)
    cloud = np.array([[5.0, 0.0, 0.0, 80.0], [0.0, 8.0, -1.0, 200.0], [12.0, 3.0, 0.5, 0.0]], np.float32)
    for line in rows:
        name = line.rsplit(",", 1)[-1]
        if name.endswith(".npy") and name != "nope.npy":
            np.save(root / name, cloud if points is None else points)
    (root / "labels.csv").write_text("\n".join(["drive,t,split,label,speed,file", *rows]) + "\n")
    return root


@pytest.mark.parametrize(
    "rows, message",
    [
        (["0,0,test,0,1.0,a.npy", "0,x,test,0,1.0,b.npy"], r"line 3: column 't' must be an integer >= 0, got 'x'"),
        (["0,0,test,0,1.0,a.npy", "0,1,test,0,-3,b.npy"], r"line 3: column 'speed' must be a number of m/s >= 0"),
        (["0,0,test,0,1.0,a.npy", "0,1,test,0,,b.npy"], r"line 3: column 'speed'"),
        (["0,0,test,0,1.0,a.npy", "0,1,holdout,0,1.0,b.npy"], r"line 3: column 'split' must be one of fit, train"),
        (["0,0,test,0,1.0,a.npy", "0,1,test,5,1.0,b.npy"], r"line 3: column 'label' must be a class 0\.\.3 or its name"),
        (["0,0,test,none,1.0,a.npy", "0,1,test,tree,1.0,b.npy"], r"line 3: column 'label' .* got 'tree'"),
        (["0,0,test,0,1.0,a.npy", "0,0,test,0,1.0,b.npy"], r"lines 2 and 3: drive 0, t 0 listed twice"),
        (["0,0,test,0,1.0,a.npy", "0,2,test,0,1.0,b.npy"], r"drive 0 must have the steps t = 0, 1, \.\.\. without gaps"),
        (["0,0,test,0,1.0,a.npy", "0,1,val,0,1.0,b.npy"], r"drive 0 has rows in several splits"),
        (["0,0,test,0,1.0,a.npy", "0,1,test,0,1.0,nope.npy"], r"line 3: point cloud 'nope.npy' not found"),
        (["99999999999999999999,0,test,0,1.0,a.npy"], r"line 2: column 'drive' must be an integer"),
        ([], r"has a header but no rows"),
    ],
)
def test_labels_csv_is_checked_whole_naming_the_line(tmp_path, rows, message):
    directory = _cloud_dir(tmp_path / "scans", rows)
    # A cloud that cannot be read: were clouds read before the labels were checked, it would speak first.
    (directory / "a.npy").write_bytes(b"not an array")
    with pytest.raises(ScanTableError, match=message) as info:
        scan_table_from_point_clouds(directory)
    assert "labels.csv" in str(info.value) and "\n" not in str(info.value)


def test_labels_csv_that_is_empty_or_missing_names_its_path(tmp_path):
    (tmp_path / "labels.csv").write_text("")
    with pytest.raises(ScanTableError, match=r"labels\.csv is empty: it needs the header drive,t,split"):
        scan_table_from_point_clouds(tmp_path)
    (tmp_path / "labels.csv").write_text("drive,t,split,label\n0,0,test,0\n")
    with pytest.raises(ScanTableError, match=r"missing column\(s\) speed, file"):
        scan_table_from_point_clouds(tmp_path)


def test_labels_may_mix_class_ids_and_names(tmp_path):
    rows = ["0,0,test,0,1.0,a.npy", "0,1,test,static,1.5,b.npy", "0,2,test,2,0.5,c.npy", "", "0,3,test,vehicle,0,d.npy"]
    table = scan_table_from_point_clouds(_cloud_dir(tmp_path, rows))
    assert table["label"].tolist() == [0, 1, 2, 3] and table["speed"].tolist() == [1.0, 1.5, 0.5, 0.0]
    assert table["payload_bytes"].tolist() == [3 * 16] * 4


@pytest.mark.parametrize(
    "points, message",
    [
        (np.array([[5.0, 0.0, 0.0, 1e6]], np.float32), r"intensity \(column 4\) must lie in \[0, 255\], got values from"),
        (np.array([[5.0, 0.0, 0.0, -1.0]], np.float32), r"intensity \(column 4\) must lie in \[0, 255\]"),
        (np.array([[5000.0, 20000.0, 0.0]], np.float32), r"20000 m from the sensor, beyond 10000 m \(coordinates are metres\)"),
        (np.zeros((4, 5), np.float32), r"must be \[P, 3\] or \[P, 4\]"),
        (np.array([[1.0, np.inf, 0.0]], np.float32), "NaN or infinite"),
        (np.array(["a", "b"]), "a point cloud must be a real-valued array"),
    ],
)
def test_point_clouds_outside_the_documented_format_are_refused_naming_the_file(tmp_path, points, message):
    with pytest.raises(ScanTableError, match=message) as info:
        scan_table_from_point_clouds(_cloud_dir(tmp_path, ["0,0,test,0,1.0,a.npy"], points=points))
    assert str(tmp_path / "a.npy") in str(info.value)
