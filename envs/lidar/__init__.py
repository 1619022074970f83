"""The LIDAR keyframe scenario: a robot with a VLP-16-like scanner decides which scans to send.

A robot drives through procedurally generated streets (:mod:`.world`) with a simulated 16-ring
spinning LIDAR (:mod:`.scanner`, batched torch ray casting; about 27,000 returns and 430 KB per
scan at 10 Hz). Every step asks one question with an exact answer from the simulated world: the
class of the nearest obstacle in the robot's path within 15 m (none / static / pedestrian /
vehicle). The robot answers with a cheap classifier on a downsampled scan, the cloud with a
strong one on the full scan (:mod:`.models`), whose answer comes back over a congested uplink.

Modules: :mod:`.scanner` (the ray caster), :mod:`.world` (streets, traffic, ground truth),
:mod:`.render` (a drive's scans), :mod:`.features` (what the models see), :mod:`.scans` (the
per-scan table, simulated or recorded), :mod:`.models` (the classifiers), :mod:`.banks` (trace
banks, cached by :mod:`.cache`), :mod:`.scenario` (the registered envs).
"""

from __future__ import annotations

from offbench.envs.lidar.banks import (
    GENERATOR,
    GENERATOR_VERSION,
    LidarBanks,
    LidarDataConfig,
    build_lidar_banks,
    build_scan_table,
)
from offbench.envs.lidar.features import FeatureSpec
from offbench.envs.lidar.models import ModelConfig
from offbench.envs.lidar.scanner import ScannerSpec, cast_scans
from offbench.envs.lidar.scans import (
    DriveSet,
    ScanTableError,
    read_scan_table,
    scan_table_from_point_clouds,
    simulate_scan_table,
)
from offbench.envs.lidar.world import CLASS_NAMES, WorldConfig, simulate_drive

__all__ = [
    "CLASS_NAMES",
    "GENERATOR",
    "GENERATOR_VERSION",
    "DriveSet",
    "FeatureSpec",
    "LidarBanks",
    "LidarDataConfig",
    "ModelConfig",
    "ScanTableError",
    "ScannerSpec",
    "WorldConfig",
    "build_lidar_banks",
    "build_scan_table",
    "cast_scans",
    "read_scan_table",
    "scan_table_from_point_clouds",
    "simulate_drive",
    "simulate_scan_table",
]
