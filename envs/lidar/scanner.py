"""A batched torch ray caster of a VLP-16-like spinning scanner.

The scanner fires ``rings`` lasers at fixed elevations (the VLP-16's 16 rings from -15 to +15
degrees, 2 degrees apart) at ``azimuth_steps`` azimuths per revolution (1,800 at 10 Hz: 0.2
degrees). A scan is a *range image* ``[rings, azimuth_steps]`` of ranges in metres (0 where the
laser got no return) and intensities in [0, 255].

Every obstacle of the simulated world is a vertical extrusion standing on (or floating above) the
flat ground ``z = 0``: an oriented box or a vertical cylinder, each with a height interval
``[z0, z1]``. A laser's horizontal direction depends only on its azimuth, so the caster intersects
the 2-d horizontal ray with every footprint once per azimuth (slab test for boxes, a quadratic for
circles) and then, per ring, decides whether the 3-d ray at that elevation meets the object's side
wall at the entry distance, its top (descending rays) or its bottom (rising rays) before it leaves
the footprint. That is exact for these shapes and costs ``rings x azimuths x objects`` cheap
elementwise operations per scan, batched over scans.

Motion during one revolution (0.1 s) is ignored: each scan sees the world frozen at its time step.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

__all__ = ["ScannerSpec", "Obstacles", "cast_scans", "NO_RETURN"]

#: Range value of a laser that got no return.
NO_RETURN = 0.0


@dataclass(frozen=True)
class ScannerSpec:
    """A spinning multi-beam LIDAR.

    Attributes:
        rings: number of lasers (16 for a VLP-16).
        min_elevation_deg: elevation of the lowest ring (the VLP-16's -15 degrees).
        max_elevation_deg: elevation of the highest ring (+15 degrees).
        azimuth_steps: firings per revolution (1,800 at 10 Hz: 0.2 degrees apart).
        rate_hz: revolutions per second (10 Hz: one scan per time step of 0.1 s).
        max_range: farthest return in metres (100 m).
        range_noise: standard deviation of the Gaussian range noise in metres (a few cm).
        dropout: probability that a return is lost (about 2%).
        mount_height: height of the optical centre above the ground in metres.
        min_range: returns nearer than this are discarded (the VLP-16's blind zone, about 0.5 m).
    """

    rings: int = 16
    min_elevation_deg: float = -15.0
    max_elevation_deg: float = 15.0
    azimuth_steps: int = 1800
    rate_hz: float = 10.0
    max_range: float = 100.0
    range_noise: float = 0.02
    dropout: float = 0.02
    mount_height: float = 1.2
    min_range: float = 0.5

    def __post_init__(self) -> None:
        if self.rings < 1 or self.azimuth_steps < 8:
            raise ValueError(f"a scanner needs >= 1 ring and >= 8 azimuth steps, got {self.rings}, {self.azimuth_steps}")
        if not -90.0 < self.min_elevation_deg <= self.max_elevation_deg < 90.0:
            raise ValueError("ring elevations must satisfy -90 < min_elevation_deg <= max_elevation_deg < 90")
        if self.max_range <= self.min_range or self.min_range < 0:
            raise ValueError(f"need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")
        if self.range_noise < 0 or not 0.0 <= self.dropout < 1.0:
            raise ValueError("range_noise must be >= 0 and dropout in [0, 1)")
        if self.mount_height <= 0 or self.rate_hz <= 0:
            raise ValueError("mount_height and rate_hz must be > 0")

    @property
    def elevations(self) -> torch.Tensor:
        """``[rings]`` float64 ring elevations in radians, lowest first."""
        if self.rings == 1:
            return torch.tensor([math.radians(self.min_elevation_deg)], dtype=torch.float64)
        return torch.deg2rad(
            torch.linspace(self.min_elevation_deg, self.max_elevation_deg, self.rings, dtype=torch.float64)
        )

    @property
    def azimuths(self) -> torch.Tensor:
        """``[azimuth_steps]`` float64 azimuths in radians in the sensor frame (0 = straight ahead)."""
        return torch.arange(self.azimuth_steps, dtype=torch.float64) * (2.0 * math.pi / self.azimuth_steps) - math.pi

    @property
    def rays(self) -> int:
        """Lasers fired per scan."""
        return self.rings * self.azimuth_steps

    def to_dict(self) -> dict:
        """Plain-dict form (cache keys, provenance)."""
        return asdict(self)


@dataclass(frozen=True)
class Obstacles:
    """The obstacles seen by a batch of scans, padded to the same count per scan.

    Positions are in the *sensor frame* of each scan (x ahead, y left, z up from the ground).

    Attributes:
        boxes: ``[B, Nb, 7]`` float32 oriented boxes: centre x, centre y, half-length, half-width,
            yaw (radians), z0, z1. Padding rows have half-length 0.
        box_reflectivity: ``[B, Nb]`` float32 in [0, 1].
        cylinders: ``[B, Nc, 5]`` float32 vertical cylinders: centre x, centre y, radius, z0, z1.
            Padding rows have radius 0.
        cylinder_reflectivity: ``[B, Nc]`` float32 in [0, 1].
    """

    boxes: torch.Tensor
    box_reflectivity: torch.Tensor
    cylinders: torch.Tensor
    cylinder_reflectivity: torch.Tensor


def _candidates(
    cx: torch.Tensor, cy: torch.Tensor, radius: torch.Tensor, steps: int, max_range: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(scan, azimuth, object) triples whose ray may cross an object's bounding circle.

    An object at distance D with bounding radius rho spans the azimuths within asin(rho / D) of
    its bearing; only those rays are tested, which is what makes the caster fast (a building spans
    hundreds of azimuths, a pedestrian a few).

    Args:
        cx, cy, radius: ``[B, N]`` bounding circles (radius 0 = padding).
        steps: azimuth steps per revolution.
        max_range: objects entirely beyond this are skipped.

    Returns:
        ``(b, a, n)`` int64 index tensors of equal length.
    """
    width = 2.0 * math.pi / steps
    dist = torch.sqrt(cx * cx + cy * cy)
    inside = dist <= radius
    half = torch.where(inside, math.pi, torch.asin((radius / dist.clamp(min=1e-6)).clamp(max=1.0)))
    bearing = torch.atan2(cy, cx)
    first = torch.floor((bearing - half + math.pi) / width).long()
    count = torch.where(inside, steps, torch.ceil(2.0 * half / width).long() + 2).clamp(max=steps)
    count = torch.where((radius > 0) & (dist - radius <= max_range), count, 0)
    b, n = torch.nonzero(count > 0, as_tuple=True)
    count, first = count[b, n], first[b, n]
    total = int(count.sum())
    owner = torch.repeat_interleave(torch.arange(count.numel()), count, output_size=total)
    offset = torch.arange(total) - torch.repeat_interleave(torch.cumsum(count, 0) - count, count, output_size=total)
    azimuth = torch.remainder(first[owner] + offset, steps)
    return b[owner], azimuth, n[owner]


def _box_intervals(
    boxes: torch.Tensor, b: torch.Tensor, n: torch.Tensor, cos_a: torch.Tensor, sin_a: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit distances of horizontal rays through box footprints (slab test).

    ``b, n`` pick the box of each candidate ray, ``cos_a, sin_a`` its direction (``[K]`` each).
    Returns ``(t_in, t_out)``, ``[K]`` each; a miss has ``t_in = inf``.
    """
    box = boxes[b, n]  # [K, 7]
    cx, cy, hl, hw, yaw = box.unbind(-1)[:5]
    cyaw, syaw = torch.cos(yaw), torch.sin(yaw)
    # The ray in the box's own frame: origin o = R(-yaw) (0 - c), direction d = R(-yaw) u.
    ox = -(cx * cyaw + cy * syaw)
    oy = cx * syaw - cy * cyaw
    dx = cos_a * cyaw + sin_a * syaw
    dy = -cos_a * syaw + sin_a * cyaw
    # A zero direction component gives +-inf (or nan for a ray along a face), which the hit test
    # below treats as a miss or a graze.
    inv_dx, inv_dy = 1.0 / dx, 1.0 / dy
    tx1, tx2 = (-hl - ox) * inv_dx, (hl - ox) * inv_dx
    ty1, ty2 = (-hw - oy) * inv_dy, (hw - oy) * inv_dy
    t_in = torch.maximum(torch.minimum(tx1, tx2), torch.minimum(ty1, ty2))
    t_out = torch.minimum(torch.maximum(tx1, tx2), torch.maximum(ty1, ty2))
    hit = (t_in <= t_out) & (t_out > 0)
    return torch.where(hit, t_in.clamp(min=0.0), math.inf), t_out


def _cylinder_intervals(
    cyl: torch.Tensor, b: torch.Tensor, n: torch.Tensor, cos_a: torch.Tensor, sin_a: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit distances of horizontal rays through circular footprints (``[K]`` each)."""
    cx, cy, r = cyl[b, n].unbind(-1)[:3]
    # |t u - c|^2 = r^2  ->  t = u.c -+ sqrt(r^2 - p^2), p = u x c the ray's distance from the
    # centre. Written with p rather than (u.c)^2 - |c|^2 + r^2, which cancels catastrophically in
    # float32 for a thin pole far away.
    proj = cos_a * cx + sin_a * cy
    perp = cos_a * cy - sin_a * cx
    disc = r * r - perp * perp
    root = torch.sqrt(disc.clamp(min=0.0))
    t_in, t_out = proj - root, proj + root
    hit = (disc > 0) & (t_out > 0)
    return torch.where(hit, t_in.clamp(min=0.0), math.inf), t_out


def _first_hit(
    t_in: torch.Tensor,
    t_out: torch.Tensor,
    z0: torch.Tensor,
    z1: torch.Tensor,
    height: float,
    tan_e: torch.Tensor,
) -> torch.Tensor:
    """Horizontal distance at which rays of slopes ``tan_e`` first meet each object (inf: never).

    ``t_in, t_out, z0, z1`` are ``[K, 1]`` (one footprint crossing each), ``tan_e`` is ``[R]``;
    the result is ``[K, R]``.
    """
    z_in = height + t_in * tan_e
    d = torch.where((z_in >= z0) & (z_in <= z1), t_in, math.inf)
    # A descending ray that enters the footprint above the top comes down onto the top face; a
    # rising one that enters below the bottom goes up into the bottom face (a canopy).
    safe_tan = torch.where(tan_e == 0, 1.0, tan_e)
    d_top = (z1 - height) / safe_tan
    d_bot = (z0 - height) / safe_tan
    top = (tan_e < 0) & (z_in > z1) & (d_top <= t_out)
    bottom = (tan_e > 0) & (z_in < z0) & (d_bot <= t_out)
    d = torch.where(top, d_top, d)
    return torch.where(bottom, d_bot, d)


def cast_scans(
    spec: ScannerSpec,
    obstacles: Obstacles,
    *,
    ground_reflectivity: float = 0.15,
    seeds: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Range images of a batch of scans.

    Args:
        spec: the scanner.
        obstacles: the obstacles of each scan, in that scan's sensor frame.
        ground_reflectivity: reflectivity of the flat ground ``z = 0``.
        seeds: ``[B]`` int64 seeds of each scan's noise and dropouts (None: no noise, no dropout),
            so that a scan's noise does not depend on which other scans share its batch.

    Returns:
        ``(ranges, intensity)``, each ``[B, rings, azimuth_steps]`` float32: range in metres
        (:data:`NO_RETURN` where no return) and intensity in [0, 255] (0 where no return).
    """
    batch = obstacles.boxes.shape[0]
    rings, steps = spec.rings, spec.azimuth_steps
    az = spec.azimuths.float()
    cos_all, sin_all = torch.cos(az), torch.sin(az)
    height = spec.mount_height
    boxes, cyls = obstacles.boxes, obstacles.cylinders

    parts = []  # per shape kind: scan, azimuth, t_in, t_out, z0, z1, reflectivity of each crossing
    box_radius = torch.sqrt(boxes[..., 2] ** 2 + boxes[..., 3] ** 2) * (boxes[..., 2] > 0)
    b, a, n = _candidates(boxes[..., 0], boxes[..., 1], box_radius, steps, spec.max_range)
    t_in, t_out = _box_intervals(boxes, b, n, cos_all[a], sin_all[a])
    parts.append((b, a, t_in, t_out, boxes[b, n, 5], boxes[b, n, 6], obstacles.box_reflectivity[b, n]))
    b, a, n = _candidates(cyls[..., 0], cyls[..., 1], cyls[..., 2], steps, spec.max_range)
    t_in, t_out = _cylinder_intervals(cyls, b, n, cos_all[a], sin_all[a])
    parts.append((b, a, t_in, t_out, cyls[b, n, 3], cyls[b, n, 4], obstacles.cylinder_reflectivity[b, n]))
    b, a, t_in, t_out, z0, z1, refl = (torch.cat(x) for x in zip(*parts))
    crossing = torch.isfinite(t_in)
    b, a, t_in, t_out, z0, z1, refl = (x[crossing] for x in (b, a, t_in, t_out, z0, z1, refl))

    elevations = spec.elevations
    tan_e = torch.tan(elevations).float()
    d = _first_hit(t_in[:, None], t_out[:, None], z0[:, None], z1[:, None], height, tan_e)  # [K, rings]
    flat = b * steps + a
    # The nearest hit per (scan, azimuth, ring), and the reflectivity of the object hit there.
    best = torch.full((batch * steps, rings), math.inf)
    best.scatter_reduce_(0, flat.unsqueeze(1).expand_as(d), d, reduce="amin")
    reflect = torch.zeros(batch * steps, rings)
    k_idx, r_idx = torch.nonzero(torch.isfinite(d) & (d == best[flat]), as_tuple=True)
    reflect[flat[k_idx], r_idx] = refl[k_idx]
    # The flat ground z = 0 under every descending ray.
    ground = torch.where(tan_e < 0, -height / torch.where(tan_e < 0, tan_e, -1.0), math.inf)
    on_ground = ground < best
    best = torch.where(on_ground, ground, best)
    reflect = torch.where(on_ground, ground_reflectivity, reflect)
    cos_e = torch.cos(elevations).float()
    ranges = (best / cos_e).reshape(batch, steps, rings).transpose(1, 2).contiguous()
    reflect = reflect.reshape(batch, steps, rings).transpose(1, 2).contiguous()

    if seeds is not None:
        noise = torch.empty_like(ranges)
        keep = torch.empty_like(ranges, dtype=torch.bool)
        speckle = torch.empty_like(ranges)
        for i, seed in enumerate(seeds.tolist()):
            gen = torch.Generator().manual_seed(int(seed))
            noise[i] = torch.randn(ranges.shape[1:], generator=gen) * spec.range_noise
            keep[i] = torch.rand(ranges.shape[1:], generator=gen) >= spec.dropout
            speckle[i] = torch.rand(ranges.shape[1:], generator=gen)
        ranges = ranges + noise
    else:
        keep = torch.ones_like(ranges, dtype=torch.bool)
        speckle = torch.full_like(ranges, 0.5)
    valid = keep & (ranges >= spec.min_range) & (ranges <= spec.max_range)
    # Intensity: reflectivity, fading with range, with a little speckle (a VLP-16 reports 0-255).
    intensity = 255.0 * reflect * (0.85 + 0.3 * speckle) / (1.0 + (ranges / 60.0) ** 2)
    ranges = torch.where(valid, ranges, NO_RETURN).float()
    intensity = torch.where(valid, intensity.clamp(0.0, 255.0), 0.0).float()
    return ranges, intensity
