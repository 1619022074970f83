"""Speed of the LIDAR simulator, per scan; prints the figures docs/lidar.md reports.

    python benchmarks/bench_lidar_sim.py [--steps 160] [--reference-scans 4]

For one drive of the default streets: the world and ground truth per step, the batched torch ray
caster per scan (16 rings x 1,800 azimuths), the robot's and the cloud's features per scan, and,
as the reference measured in the same run, a plain numpy caster that tests every laser against
every obstacle (the straightforward implementation; it must give the same ranges). Wall time and
CPU time of this process are both printed, with the load average: the machine is shared.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from offbench.envs.lidar.features import FeatureSpec, cloud_features, path_descriptor, robot_features, scan_change
from offbench.envs.lidar.render import drive_obstacles, scan_seed
from offbench.envs.lidar.scanner import ScannerSpec, cast_scans
from offbench.envs.lidar.world import WorldConfig, simulate_drive
from offbench.threads import torch_threads
from timing import load_average, timed


def numpy_reference_caster(spec: ScannerSpec, boxes: np.ndarray, cyls: np.ndarray) -> np.ndarray:
    """Every laser against every obstacle and the ground, in float64 numpy, for one scan.

    The same geometry as the torch caster (side walls, tops, bottoms, ground), written the plain
    way: no culling of the obstacles each laser cannot reach.
    """
    el = spec.elevations.numpy()[:, None, None]
    az = spec.azimuths.numpy()[None, :, None]
    ca, sa = np.cos(az), np.sin(az)
    h = spec.mount_height
    best = np.full((spec.rings, spec.azimuth_steps), np.inf)
    for start in range(0, max(len(boxes), len(cyls)), 64):  # chunks of obstacles bound the memory
        best = np.minimum(best, _reference_chunk(spec, boxes[start : start + 64], cyls[start : start + 64], el, ca, sa))
    with np.errstate(divide="ignore"):
        tan_e = np.tan(el[..., 0])
        best = np.minimum(best, np.where(tan_e < 0, -h / tan_e, np.inf))
    ranges = best / np.cos(el[..., 0])
    return np.where((ranges >= spec.min_range) & (ranges <= spec.max_range), ranges, 0.0)


def _reference_chunk(spec: ScannerSpec, boxes: np.ndarray, cyls: np.ndarray, el, ca, sa) -> np.ndarray:
    h = spec.mount_height
    best = np.full((spec.rings, spec.azimuth_steps), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        # Boxes: slab test in each box's frame.
        cx, cy, hl, hw, yaw, z0, z1 = (boxes[None, None, :, i] for i in range(7))
        c, s = np.cos(yaw), np.sin(yaw)
        ox, oy = -(cx * c + cy * s), cx * s - cy * c
        dx, dy = ca * c + sa * s, -ca * s + sa * c
        tx1, tx2 = (-hl - ox) / dx, (hl - ox) / dx
        ty1, ty2 = (-hw - oy) / dy, (hw - oy) / dy
        t_in = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
        t_out = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
        hit = (t_in <= t_out) & (t_out > 0) & (hl > 0)
        parts = [(np.where(hit, np.maximum(t_in, 0), np.inf), t_out, z0, z1)]
        # Cylinders: the quadratic.
        cx, cy, r, z0c, z1c = (cyls[None, None, :, i] for i in range(5))
        proj = ca * cx + sa * cy
        disc = proj * proj - (cx * cx + cy * cy - r * r)
        root = np.sqrt(np.maximum(disc, 0))
        hit = (disc > 0) & (proj + root > 0) & (r > 0)
        parts.append((np.where(hit, np.maximum(proj - root, 0), np.inf), proj + root, z0c, z1c))
        tan_e = np.tan(el)
        for t_in, t_out, z0, z1 in parts:
            z_in = h + t_in * tan_e
            d = np.where((z_in >= z0) & (z_in <= z1), t_in, np.inf)
            d_top, d_bot = (z1 - h) / tan_e, (z0 - h) / tan_e
            d = np.where((tan_e < 0) & (z_in > z1) & (d_top <= t_out), d_top, d)
            d = np.where((tan_e > 0) & (z_in < z0) & (d_bot <= t_out), d_bot, d)
            if d.shape[-1]:
                best = np.minimum(best, d.min(axis=-1))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=160, help="scans of the drive timed")
    parser.add_argument("--reference-scans", type=int, default=4, help="scans the numpy reference casts")
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()
    print(load_average())
    spec, fs, world = ScannerSpec(), FeatureSpec(), WorldConfig()
    with torch_threads(1):
        drive, wall, cpu = timed(lambda: simulate_drive(world, args.steps, args.seed))
        print(f"world + ground truth: {wall / args.steps * 1e3:.2f} ms/step wall, {cpu / args.steps * 1e3:.2f} ms/step cpu")

        batches = [np.arange(s, min(s + 16, args.steps)) for s in range(0, args.steps, 16)]
        obstacles = [drive_obstacles(drive, steps, spec.max_range) for steps in batches]
        seeds = [torch.tensor([scan_seed(args.seed, int(t)) for t in steps]) for steps in batches]
        scans, wall, cpu = timed(lambda: [cast_scans(spec, o, seeds=s) for o, s in zip(obstacles, seeds)])
        print(f"torch caster (batches of 16, noise and dropouts): {wall / args.steps * 1e3:.2f} ms/scan wall, "
              f"{cpu / args.steps * 1e3:.2f} ms/scan cpu")
        ranges = torch.cat([r for r, _ in scans])
        intensity = torch.cat([i for _, i in scans])
        returns = (ranges > 0).flatten(1).sum(1).float()
        print(f"returns per scan: {returns.mean():,.0f} +- {returns.std():,.0f} of {spec.rays:,} lasers; "
              f"payload {returns.mean() * 16 / 1e3:,.1f} KB (x, y, z, intensity float32; the paper: 426 KB)")
        for name, fn in (
            ("robot features (4 rings, every 2nd azimuth)", lambda: robot_features(spec, fs, ranges, intensity)),
            ("cloud features (full scan)", lambda: cloud_features(spec, fs, ranges, intensity)),
            ("path descriptor", lambda: path_descriptor(spec, fs, ranges)),
            ("scan change", lambda: scan_change(spec, ranges[:-1], ranges[1:])),
        ):
            _, wall, cpu = timed(fn)
            print(f"{name}: {wall / args.steps * 1e3:.3f} ms/scan wall, {cpu / args.steps * 1e3:.3f} ms/scan cpu")

        clean = [cast_scans(spec, drive_obstacles(drive, np.array([t]), spec.max_range))[0][0] for t in range(args.reference_scans)]
        reference, wall, cpu = timed(lambda: [
            numpy_reference_caster(
                spec,
                _to_sensor(np.concatenate([drive.static_boxes, drive.moving_boxes[t]]), drive.pose[t], yaw_column=4),
                _to_sensor(np.concatenate([drive.static_cylinders, drive.moving_cylinders[t]]), drive.pose[t], yaw_column=None),
            )
            for t in range(args.reference_scans)
        ])
        # float32 against float64: the same ranges to a few mm, except a laser whose range sits
        # right at the 100 m cutoff, kept by one and dropped by the other.
        ref, tor = np.stack(reference), torch.stack(clean).numpy()
        both = (ref > 0) & (tor > 0)
        at_cutoff = (ref > 0) != (tor > 0)
        print(f"reference numpy caster (every laser x every obstacle, {args.reference_scans} scans): "
              f"{wall / args.reference_scans * 1e3:.1f} ms/scan wall, {cpu / args.reference_scans * 1e3:.1f} ms/scan cpu; "
              f"largest range difference to the torch caster {np.abs(ref - tor)[both].max() * 1e3:.1f} mm, "
              f"{int(at_cutoff.sum())} of {ref.size:,} lasers differ in returning at all"
              + (f" (at {np.maximum(ref, tor)[at_cutoff].min():.2f} m and beyond)" if at_cutoff.any() else ""))
    print(load_average())


def _to_sensor(rows: np.ndarray, pose: np.ndarray, yaw_column: int | None) -> np.ndarray:
    """World-frame obstacle rows in the sensor frame of a robot at ``pose`` (x, y, yaw)."""
    x, y, yaw = (float(v) for v in pose)
    out = rows.copy()
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = rows[:, 0] - x, rows[:, 1] - y
    out[:, 0], out[:, 1] = c * dx + s * dy, -s * dx + c * dy
    if yaw_column is not None:
        out[:, yaw_column] = rows[:, yaw_column] - yaw
    return out


if __name__ == "__main__":
    main()
