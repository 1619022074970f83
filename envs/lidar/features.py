"""What the robot and the cloud compute from a scan: model features, the change, a descriptor.

Everything works on batches of range images ``[B, rings, azimuth_steps]`` (see :mod:`.scanner`;
a user's point clouds are binned into the same layout by :func:`points_to_range_image`). A point's
height above the ground is ``mount_height + r sin(elevation)`` (flat ground), its ``x`` is ahead
of the robot and ``y`` to its left.

* :func:`cloud_features`: the cloud model's input, from the **full scan**: the nearest return in
  the robot's path, the shape of what is there (height, width, depth, rings hit, intensity, a
  height histogram) and the path's height profile in 1.5 m bins.
* :func:`robot_features`: the robot model's input, from a **downsampled scan** (4 of 16 rings,
  every other azimuth: 1/8 of the points, geometry only): the nearest return in the path, how
  wide and tall it is, how many returns the path holds. Cheap, and blind to what falls between
  its rings.
* :func:`scan_change`: the share of lasers whose range changed by more than 0.5 m since the
  previous scan (a lost return counts as a change): how much the scene moved.
* :func:`path_descriptor`: a unit vector describing the robot's path as its downsampled scan
  sees it; the env's ``robot_dist`` / ``cloud_dist`` observations are distances between the
  current descriptor and the one a cached answer was made on.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

from offbench.envs.lidar.scanner import ScannerSpec

__all__ = [
    "FeatureSpec",
    "cloud_features",
    "robot_features",
    "scan_change",
    "path_descriptor",
    "points_to_range_image",
    "range_image_to_points",
    "cloud_feature_names",
    "ROBOT_FEATURE_NAMES",
]

_HEIGHT_BINS = (0.2, 0.5, 0.9, 1.3, 1.7, 2.1, 3.0)
_PROFILE_BIN = 1.5
_CHANGE_METRES = 0.5


@dataclass(frozen=True)
class FeatureSpec:
    """Where the features look.

    Attributes:
        path_length: how far ahead the path reaches (m); a little beyond the task's 15 m, so the
            models see what is just outside it.
        path_half_width: half the path's width (m), the task's 1.1 m.
        side_margin: how far beside the path the cloud looks for the rest of what is in it (m).
        ground_clearance: returns lower than this above the ground are ground (m).
        robot_rings: the rings the robot's downsampled scan keeps (0 = lowest).
        robot_azimuth_stride: the robot keeps every n-th azimuth.
    """

    path_length: float = 16.5
    path_half_width: float = 1.1
    side_margin: float = 2.0
    ground_clearance: float = 0.2
    robot_rings: tuple[int, ...] = (1, 5, 9, 13)
    robot_azimuth_stride: int = 2

    def __post_init__(self) -> None:
        if self.path_length <= 0 or self.path_half_width <= 0 or self.ground_clearance < 0 or self.side_margin < 0:
            raise ValueError("path_length and path_half_width must be > 0, ground_clearance and side_margin >= 0")
        if not self.robot_rings or len(set(self.robot_rings)) != len(self.robot_rings):
            raise ValueError("robot_rings must list distinct rings")
        if self.robot_azimuth_stride < 1:
            raise ValueError("robot_azimuth_stride must be >= 1")

    @property
    def profile_bins(self) -> int:
        """Number of 1.5 m bins of the path's height profile."""
        return int(math.ceil(self.path_length / _PROFILE_BIN))

    def to_dict(self) -> dict:
        """Plain-dict form (cache keys, provenance)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


class _Points:
    """The returns near the robot's path, as flat tensors with the scan each belongs to.

    Features only look at returns ahead of the robot within a metre or so of the path, a few
    hundred of a scan's ~27,000; gathering them first makes every reduction a cheap scatter.
    """

    def __init__(
        self,
        spec: ScannerSpec,
        fs: FeatureSpec,
        ranges: torch.Tensor,
        intensity: torch.Tensor | None,
        rings: list[int] | None,
        stride: int,
    ) -> None:
        self.batch = ranges.shape[0]
        elevations = spec.elevations.float()
        azimuths = spec.azimuths.float()
        ring_ids = torch.arange(spec.rings)
        if rings is not None:
            elevations, ring_ids = elevations[rings], ring_ids[rings]
            ranges = ranges[:, rings]
            intensity = None if intensity is None else intensity[:, rings]
        # Only azimuths within 90 degrees of straight ahead can see the path.
        columns = torch.arange(0, azimuths.numel(), stride)
        columns = columns[torch.cos(azimuths[columns]) > 0]
        ranges, azimuths = ranges[..., columns], azimuths[columns]
        horizontal = ranges * torch.cos(elevations)[None, :, None]
        x = horizontal * torch.cos(azimuths)[None, None, :]
        y = horizontal * torch.sin(azimuths)[None, None, :]
        z = spec.mount_height + ranges * torch.sin(elevations)[None, :, None]
        near = (ranges > 0) & (z > fs.ground_clearance) & (x <= fs.path_length + 7.0)
        near &= y.abs() <= fs.path_half_width + fs.side_margin
        b, r, a = torch.nonzero(near, as_tuple=True)
        self.scan, self.x, self.y, self.z = b, x[b, r, a], y[b, r, a], z[b, r, a]
        self.ring = ring_ids[r]
        self.intensity = torch.zeros_like(self.x) if intensity is None else intensity[..., columns][b, r, a] / 255.0
        self.in_path = (self.x <= fs.path_length) & (self.y.abs() <= fs.path_half_width)

    def reduce(self, values: torch.Tensor, mask: torch.Tensor, how: str, empty: float) -> torch.Tensor:
        """Per-scan ``amin``, ``amax`` or ``mean`` of ``values`` where ``mask`` (``empty`` if none)."""
        scan, values = self.scan[mask], values[mask].float()
        if how == "mean":
            total = torch.zeros(self.batch).index_add_(0, scan, values)
            count = torch.zeros(self.batch).index_add_(0, scan, torch.ones_like(values))
            return torch.where(count > 0, total / count.clamp(min=1), empty)
        init = math.inf if how == "amin" else -math.inf
        out = torch.full((self.batch,), init).scatter_reduce_(0, scan, values, reduce=how)
        return torch.where(torch.isfinite(out), out, empty)

    def count(self, mask: torch.Tensor) -> torch.Tensor:
        """Per-scan number of points where ``mask``."""
        return torch.zeros(self.batch).index_add_(0, self.scan[mask], torch.ones(int(mask.sum())))

    def front(self, nearest: torch.Tensor, wide: bool = False) -> torch.Tensor:
        """The front of the nearest thing: points up to 0.8 m behind the nearest return in the
        path, in the path (or, ``wide``, also beside it, where the rest of a vehicle shows)."""
        near = nearest[self.scan]
        depth = (self.x >= near - 0.05) & (self.x <= near + 0.8)
        return depth if wide else depth & self.in_path

    def profile(self, fs: FeatureSpec) -> torch.Tensor:
        """``[B, bins]`` height of the highest return in each 1.5 m bin of the path (0: empty)."""
        bins = fs.profile_bins
        mask = self.in_path & (self.x > 0)
        which = ((self.x[mask] / _PROFILE_BIN).ceil().long() - 1).clamp(0, bins - 1)
        out = torch.zeros(self.batch * bins)
        out.scatter_reduce_(0, self.scan[mask] * bins + which, self.z[mask], reduce="amax")
        return out.view(self.batch, bins)


_CLOUD_SHAPE_NAMES: tuple[str, ...] = (
    "nearest",
    "path_returns",
    "offset",
    "wide_width",
    "wide_top",
    "wide_intensity",
    "top",
    "bottom",
    "width",
    "depth",
    "rings_hit",
    "intensity_mean",
    "intensity_std",
    "front_returns",
    *(f"height_{lo:g}_{hi:g}" for lo, hi in zip(_HEIGHT_BINS[:-1], _HEIGHT_BINS[1:])),
)


def cloud_feature_names(fs: FeatureSpec) -> tuple[str, ...]:
    """Names of the columns :func:`cloud_features` returns."""
    return _CLOUD_SHAPE_NAMES + tuple(f"profile_{i}" for i in range(fs.profile_bins))


def cloud_features(
    spec: ScannerSpec, fs: FeatureSpec, ranges: torch.Tensor, intensity: torch.Tensor
) -> torch.Tensor:
    """The cloud model's features of full scans.

    Args:
        spec: the scanner.
        fs: where to look.
        ranges: ``[B, rings, A]`` range images.
        intensity: ``[B, rings, A]`` intensities.

    Returns:
        ``[B, len(cloud_feature_names(fs))]`` float32.
    """
    pts = _Points(spec, fs, ranges, intensity, None, 1)
    far = fs.path_length + 1.0
    nearest = pts.reduce(pts.x, pts.in_path, "amin", far)  # [B]
    front = pts.front(nearest)
    wide = pts.front(nearest, wide=True)
    near = nearest[pts.scan]
    body = pts.in_path & (pts.x >= near - 0.05) & (pts.x <= near + 6.0)
    top = pts.reduce(pts.z, front, "amax", 0.0)
    bottom = pts.reduce(pts.z, front, "amin", 0.0)
    width = pts.reduce(pts.y, front, "amax", 0.0) - pts.reduce(pts.y, front, "amin", 0.0)
    depth = torch.where(nearest < far, pts.reduce(pts.x, body, "amax", 0.0) - nearest, 0.0)
    rings_hit = torch.zeros(pts.batch, spec.rings, dtype=torch.bool)
    rings_hit[pts.scan[front], pts.ring[front]] = True
    i_mean = pts.reduce(pts.intensity, front, "mean", 0.0)
    i_sq = pts.reduce(pts.intensity * pts.intensity, front, "mean", 0.0)
    i_std = torch.sqrt((i_sq - i_mean * i_mean).clamp(min=0.0))
    front_count = pts.count(front)
    hist = [
        pts.count(front & (pts.z > lo) & (pts.z <= hi)) / front_count.clamp(min=1)
        for lo, hi in zip(_HEIGHT_BINS[:-1], _HEIGHT_BINS[1:])
    ]
    shape = torch.stack(
        [
            nearest / far,
            torch.log1p(pts.count(pts.in_path)),
            pts.reduce(pts.y.abs(), front, "amin", fs.path_half_width),
            pts.reduce(pts.y, wide, "amax", 0.0) - pts.reduce(pts.y, wide, "amin", 0.0),
            pts.reduce(pts.z, wide, "amax", 0.0),
            pts.reduce(pts.intensity, wide, "mean", 0.0),
            top,
            bottom,
            width,
            depth,
            rings_hit.sum(1).float(),
            i_mean,
            i_std,
            torch.log1p(front_count),
            *hist,
        ],
        dim=1,
    )
    return torch.cat([shape, pts.profile(fs)], dim=1).float()


ROBOT_FEATURE_NAMES: tuple[str, ...] = (
    "nearest",
    "path_returns",
    "width",
    "top",
    "front_returns",
)


def robot_features(
    spec: ScannerSpec, fs: FeatureSpec, ranges: torch.Tensor, intensity: torch.Tensor
) -> torch.Tensor:
    """The robot model's features of downsampled scans (``fs.robot_rings``, every n-th azimuth).

    Geometry only (a cheap on-board pipeline keeps x, y, z): the nearest return in the path, the
    width and top of what is there, how many returns the path and that front hold.

    Returns:
        ``[B, len(ROBOT_FEATURE_NAMES)]`` float32.
    """
    pts = _Points(spec, fs, ranges, intensity, list(fs.robot_rings), fs.robot_azimuth_stride)
    far = fs.path_length + 1.0
    nearest = pts.reduce(pts.x, pts.in_path, "amin", far)
    front = pts.front(nearest, wide=True)
    width = pts.reduce(pts.y, front, "amax", 0.0) - pts.reduce(pts.y, front, "amin", 0.0)
    return torch.stack(
        [
            nearest / far,
            torch.log1p(pts.count(pts.in_path)),
            width,
            pts.reduce(pts.z, front, "amax", 0.0),
            torch.log1p(pts.count(front)),
        ],
        dim=1,
    ).float()


def scan_change(spec: ScannerSpec, previous: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
    """Share of lasers whose range changed by more than 0.5 m between two scans (``[B]``, in [0, 1]).

    A laser that lost or gained its return counts as changed.
    """
    far = spec.max_range + 10.0
    prev = torch.where(previous > 0, previous, far)
    cur = torch.where(current > 0, current, far)
    return ((prev - cur).abs() > _CHANGE_METRES).flatten(1).float().mean(1)


def path_descriptor(spec: ScannerSpec, fs: FeatureSpec, ranges: torch.Tensor) -> torch.Tensor:
    """Unit vectors describing the path as the robot's downsampled scan sees it (``[B, bins + 1]``).

    Entry ``i`` is the height (m, capped at 3) of the highest return in the path's ``i``-th 1.5 m
    bin, divided by 3; a last, constant entry keeps an empty path a unit vector too.
    """
    pts = _Points(spec, fs, ranges, None, list(fs.robot_rings), fs.robot_azimuth_stride)
    bins = pts.profile(fs).clamp(max=3.0) / 3.0
    vec = torch.cat([bins, torch.ones(pts.batch, 1)], dim=1)
    return (vec / vec.norm(dim=1, keepdim=True)).float()


def points_to_range_image(spec: ScannerSpec, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bin a point cloud into the scanner's range-image layout (the nearest point per cell wins).

    Args:
        spec: the scanner whose rings and azimuth steps define the cells.
        points: ``[P, 4]`` (or ``[P, 3]``) sensor-frame ``x, y, z`` in metres (x ahead, y left,
            z up from the optical centre) and intensity in [0, 255] (0 when absent).

    Returns:
        ``(ranges, intensity)``, each ``[rings, azimuth_steps]`` float32.

    Raises:
        ValueError: if ``points`` is not ``[P, 3]`` or ``[P, 4]`` or holds non-finite values.
    """
    points = torch.as_tensor(points, dtype=torch.float32)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f"a point cloud must be [P, 3] or [P, 4] (x, y, z, intensity), got {tuple(points.shape)}")
    if not bool(torch.isfinite(points).all()):
        raise ValueError("a point cloud holds NaN or infinite values")
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    inten = points[:, 3] if points.shape[1] == 4 else torch.zeros_like(x)
    r = torch.sqrt(x * x + y * y + z * z)
    keep = r > 0
    x, y, z, inten, r = x[keep], y[keep], z[keep], inten[keep], r[keep]
    elev = torch.asin((z / r).clamp(-1.0, 1.0))
    low, high = math.radians(spec.min_elevation_deg), math.radians(spec.max_elevation_deg)
    step = (high - low) / max(spec.rings - 1, 1)
    ring = torch.round((elev - low) / step).long() if spec.rings > 1 else torch.zeros_like(r, dtype=torch.long)
    az = torch.atan2(y, x)
    # The nearest firing azimuth: cells are centred on them.
    col = torch.round((az + math.pi) / (2 * math.pi / spec.azimuth_steps)).long() % spec.azimuth_steps
    ok = (ring >= 0) & (ring < spec.rings)
    cell = ring[ok] * spec.azimuth_steps + col[ok]
    r, inten = r[ok], inten[ok]
    best = torch.full((spec.rays,), math.inf)
    best.scatter_reduce_(0, cell, r, reduce="amin")
    out_i = torch.zeros(spec.rays)
    winner = r == best[cell]
    out_i[cell[winner]] = inten[winner]
    ranges = torch.where(torch.isfinite(best), best, 0.0)
    return ranges.reshape(spec.rings, spec.azimuth_steps), out_i.reshape(spec.rings, spec.azimuth_steps)


def range_image_to_points(spec: ScannerSpec, ranges: torch.Tensor, intensity: torch.Tensor) -> torch.Tensor:
    """The returns of one range image as a point cloud ``[P, 4]`` float32 (x, y, z, intensity).

    ``z`` is up from the optical centre (the layout :func:`points_to_range_image` reads); this is
    the message a robot would send, ``P x 16`` bytes.
    """
    elev = spec.elevations.float()[:, None]
    az = spec.azimuths.float()[None, :]
    valid = ranges > 0
    horizontal = ranges * torch.cos(elev)
    pts = torch.stack(
        [horizontal * torch.cos(az), horizontal * torch.sin(az), ranges * torch.sin(elev), intensity], dim=-1
    )
    return pts[valid]
