"""Scans of a drive: the world's obstacles in each scan's sensor frame, cast in batches.

Fixed obstacles beyond the scanner's range are culled per batch of consecutive scans; moving
obstacles are taken at each scan's own time step. Each scan's noise is seeded by the drive's seed
and the step, so a scan does not depend on how scans are batched.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from offbench.envs.lidar.scanner import Obstacles, ScannerSpec, cast_scans
from offbench.envs.lidar.world import Drive

__all__ = ["drive_obstacles", "scan_drive", "scan_seed"]


def scan_seed(drive_seed: int, step: int) -> int:
    """Seed of the noise and dropouts of one scan (a 63-bit mix of the drive's seed and step)."""
    mixed = np.random.SeedSequence(entropy=int(drive_seed), spawn_key=(7, int(step))).generate_state(2, np.uint32)
    return int((int(mixed[0]) << 31) ^ int(mixed[1])) & ((1 << 63) - 1)


def _to_sensor(rows: np.ndarray, poses: np.ndarray, yaw_column: int | None) -> np.ndarray:
    """Rows ``[B, N, W]`` (centre x, y first) moved into each scan's sensor frame."""
    out = rows.copy()
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    dx = rows[..., 0] - poses[:, 0, None]
    dy = rows[..., 1] - poses[:, 1, None]
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    if yaw_column is not None:
        out[..., yaw_column] = rows[..., yaw_column] - poses[:, 2, None]
    return out


def _within_range(rows: np.ndarray, radius: np.ndarray, poses: np.ndarray, max_range: float) -> np.ndarray:
    """Which fixed obstacles some scan of the batch can see (bounding circle within range)."""
    dx = rows[None, :, 0] - poses[:, None, 0]
    dy = rows[None, :, 1] - poses[:, None, 1]
    return (np.sqrt(dx * dx + dy * dy) - radius[None, :] <= max_range).any(axis=0)


def drive_obstacles(drive: Drive, steps: np.ndarray, max_range: float) -> Obstacles:
    """The obstacles of the given steps of a drive, in each step's sensor frame.

    Args:
        drive: the drive.
        steps: ``[B]`` time steps.
        max_range: the scanner's range (fixed obstacles beyond it are left out).

    Returns:
        :class:`~offbench.envs.lidar.scanner.Obstacles` with batch size ``B``.
    """
    steps = np.asarray(steps, dtype=np.int64)
    poses = drive.pose[steps]
    sb = drive.static_boxes
    keep_b = _within_range(sb, np.hypot(sb[:, 2], sb[:, 3]), poses, max_range) if len(sb) else np.zeros(0, bool)
    sc = drive.static_cylinders
    keep_c = _within_range(sc, sc[:, 2], poses, max_range) if len(sc) else np.zeros(0, bool)
    batch = len(steps)
    boxes = np.concatenate([np.broadcast_to(sb[keep_b], (batch, int(keep_b.sum()), 7)), drive.moving_boxes[steps]], axis=1)
    box_refl = np.concatenate(
        [np.broadcast_to(drive.static_box_refl[keep_b], (batch, int(keep_b.sum()))), drive.moving_box_refl[steps]], axis=1
    )
    cyls = np.concatenate(
        [np.broadcast_to(sc[keep_c], (batch, int(keep_c.sum()), 5)), drive.moving_cylinders[steps]], axis=1
    )
    cyl_refl = np.concatenate(
        [np.broadcast_to(drive.static_cylinder_refl[keep_c], (batch, int(keep_c.sum()))), drive.moving_cylinder_refl[steps]],
        axis=1,
    )
    return Obstacles(
        boxes=torch.from_numpy(_to_sensor(boxes, poses, 4)).float(),
        box_reflectivity=torch.from_numpy(np.ascontiguousarray(box_refl)).float(),
        cylinders=torch.from_numpy(_to_sensor(cyls, poses, None)).float(),
        cylinder_reflectivity=torch.from_numpy(np.ascontiguousarray(cyl_refl)).float(),
    )


def scan_drive(
    drive: Drive, spec: ScannerSpec, drive_seed: int, *, batch: int = 16
) -> Iterator[tuple[np.ndarray, torch.Tensor, torch.Tensor]]:
    """Cast every scan of a drive, in order, a batch of consecutive steps at a time.

    Args:
        drive: the drive.
        spec: the scanner.
        drive_seed: the drive's seed (each scan's noise derives from it and the step).
        batch: scans per batch (memory grows with it; results do not depend on it).

    Yields:
        ``(steps, ranges, intensity)``: the steps of the batch and their range images
        (see :func:`~offbench.envs.lidar.scanner.cast_scans`).
    """
    for start in range(0, drive.steps, batch):
        steps = np.arange(start, min(start + batch, drive.steps))
        obstacles = drive_obstacles(drive, steps, spec.max_range)
        seeds = torch.tensor([scan_seed(drive_seed, int(t)) for t in steps], dtype=torch.int64)
        ranges, intensity = cast_scans(spec, obstacles, seeds=seeds)
        yield steps, ranges, intensity
