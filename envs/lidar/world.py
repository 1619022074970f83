"""Procedural streets, the robot's drive through them and the exact ground truth of every step.

A world is a straight street along ``x`` (right-hand traffic): two driving lanes (``|y| <= 3.5``),
parking lanes, sidewalks and blocks of buildings separated by cross streets, with trees and
street lights on the sidewalks and cars, vans and trucks parked at the kerb. On the robot's lane
there are road works now and then (cone lines, barriers, bins, debris), which the robot passes by
moving over towards the centre line. Vehicles drive ahead of the robot in its lane (following each
other and passing the road works the same way), oncoming vehicles use the other lane, pedestrians
walk the sidewalks and cross the street in front of the robot.

Every obstacle is an oriented box or a vertical cylinder (see :mod:`.scanner`) with a
reflectivity: buildings 0.3-0.7, vehicles 0.5-0.9 (paint, glass, plates), pedestrians 0.25-0.5
(clothing), traffic cones and barriers 0.7-0.95 (retro-reflective), wheelie bins, skips and
debris 0.08-0.3 (dark plastic, dull steel), ground 0.15. Adults are 1.5-1.95 m tall, children
1.15-1.45 m; bins 0.85-1.05 m. The robot drives
at a desired speed that changes every few seconds, brakes for pedestrians and vehicles in its
path (stopping about 4 m short of them) and slows down to pass road works.

The task of every step is exact: **the class of the nearest obstacle in the robot's path within
15 m**, where the path is the corridor straight ahead of the robot along its heading, 15 m long and
2.2 m wide (the robot's 1.2 m plus half a metre either side): ``none``, ``static``, ``pedestrian``
or ``vehicle`` (parked or moving). It is computed from the obstacles' footprints (the corridor
against each box and circle), not from the scan.

Randomness comes from ``numpy.random.Generator`` streams derived from the drive's seed, so the same
seed gives the same drive in any process.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "CLASS_NAMES",
    "NONE",
    "STATIC",
    "PEDESTRIAN",
    "VEHICLE",
    "WorldConfig",
    "Drive",
    "simulate_drive",
    "path_distances",
]

NONE, STATIC, PEDESTRIAN, VEHICLE = 0, 1, 2, 3
#: Label names, by label value.
CLASS_NAMES = ("none", "static", "pedestrian", "vehicle")

_LANE = 3.5  # width of a driving lane
_ROBOT_LANE = -1.75  # centre of the robot's lane
_ONCOMING_LANE = 1.9  # oncoming traffic keeps to the far side of its lane
_KERB = 2 * _LANE / 2 + 2.0  # outer edge of the parking lane (|y|)
_SIDEWALK = _KERB + 3.0  # outer edge of the sidewalk (|y|)


@dataclass(frozen=True)
class WorldConfig:
    """Parameters of the procedural streets and the drive.

    Rates are per 100 m of street (objects placed along it) or per second (events in time).

    Attributes:
        step_seconds: seconds per time step (0.1 s: the scanner's 10 Hz).
        corridor_length: how far ahead the task looks (15 m).
        corridor_width: width of the robot's path (2.2 m).
        robot_speed: range of the robot's base desired speed in m/s (drawn per drive).
        block_length: range of the distance between cross streets in m.
        building_height: range of building heights in m.
        building_gap: probability of a gap between two buildings.
        tree_probability: probability that a block side has a row of trees.
        parking_occupancy: probability that a parking place is taken.
        roadworks_rate: road works on the robot's lane per 100 m.
        lead_vehicle_rate: vehicles entering the robot's lane ahead of it, per second.
        pullout_rate: cars pulling out into the robot's lane just ahead of it, per second.
        oncoming_rate: oncoming vehicles per second.
        crossing_rate: pedestrians starting to cross in front of the robot, per second.
        sidewalk_pedestrians: pedestrians per 100 m of sidewalk (both sides).
    """

    step_seconds: float = 0.1
    corridor_length: float = 15.0
    corridor_width: float = 2.2
    robot_speed: tuple[float, float] = (3.0, 7.0)
    block_length: tuple[float, float] = (70.0, 150.0)
    building_height: tuple[float, float] = (8.0, 30.0)
    building_gap: float = 0.25
    tree_probability: float = 0.7
    parking_occupancy: float = 0.6
    roadworks_rate: float = 2.5
    lead_vehicle_rate: float = 0.3
    pullout_rate: float = 0.05
    oncoming_rate: float = 0.12
    crossing_rate: float = 0.18
    sidewalk_pedestrians: float = 8.0

    def __post_init__(self) -> None:
        positive = ("step_seconds", "corridor_length", "corridor_width")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"WorldConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("robot_speed", "block_length", "building_height"):
            low, high = getattr(self, name)
            if not 0 < low <= high:
                raise ValueError(f"WorldConfig.{name} must be a range 0 < low <= high, got {(low, high)}")
        for name in ("building_gap", "tree_probability", "parking_occupancy"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"WorldConfig.{name} must be a probability, got {getattr(self, name)}")
        for name in ("roadworks_rate", "lead_vehicle_rate", "pullout_rate", "oncoming_rate", "crossing_rate", "sidewalk_pedestrians"):
            if getattr(self, name) < 0:
                raise ValueError(f"WorldConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.block_length[0] < 30:
            raise ValueError("WorldConfig.block_length must be at least 30 m")

    def to_dict(self) -> dict:
        """Plain-dict form (cache keys, provenance)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Drive:
    """One simulated drive: the robot's poses, the world's obstacles and the truth of each step.

    Boxes are rows ``cx, cy, half_length, half_width, yaw, z0, z1`` and cylinders rows
    ``cx, cy, radius, z0, z1``, in the world frame. Moving obstacles are padded per step to the
    same count (padding rows have half-length or radius 0).

    Attributes:
        pose: ``[L, 3]`` robot ``x, y, yaw`` per step.
        speed: ``[L]`` robot speed in m/s.
        label: ``[L]`` int64 class of the nearest obstacle in the path (:data:`CLASS_NAMES`).
        label_distance: ``[L]`` distance to it along the path (inf for ``none``).
        static_boxes, static_box_refl, static_box_kind: the fixed boxes, their reflectivity and class.
        static_cylinders, static_cylinder_refl, static_cylinder_kind: the fixed cylinders.
        moving_boxes, moving_box_refl, moving_box_kind: ``[L, Mb, ...]`` vehicles in traffic.
        moving_cylinders, moving_cylinder_refl, moving_cylinder_kind: ``[L, Mc, ...]`` pedestrians.
    """

    pose: np.ndarray
    speed: np.ndarray
    label: np.ndarray
    label_distance: np.ndarray
    static_boxes: np.ndarray
    static_box_refl: np.ndarray
    static_box_kind: np.ndarray
    static_cylinders: np.ndarray
    static_cylinder_refl: np.ndarray
    static_cylinder_kind: np.ndarray
    moving_boxes: np.ndarray
    moving_box_refl: np.ndarray
    moving_box_kind: np.ndarray
    moving_cylinders: np.ndarray
    moving_cylinder_refl: np.ndarray
    moving_cylinder_kind: np.ndarray

    @property
    def steps(self) -> int:
        """Number of time steps ``L``."""
        return int(self.pose.shape[0])


# ------------------------------------------------------------------------------- ground truth
def _box_corners(boxes: np.ndarray) -> np.ndarray:
    """``[N, 4, 2]`` footprint corners of boxes, counter-clockwise."""
    cx, cy, hl, hw, yaw = (boxes[:, i] for i in range(5))
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)
    lx = local[None, :, 0] * hl[:, None]
    ly = local[None, :, 1] * hw[:, None]
    x = cx[:, None] + lx * c[:, None] - ly * s[:, None]
    y = cy[:, None] + lx * s[:, None] + ly * c[:, None]
    return np.stack([x, y], axis=-1)


def _box_strip_distance(boxes: np.ndarray, length: float, half_width: float) -> np.ndarray:
    """Smallest ``x`` of each box footprint within the strip ``0 <= x <= length, |y| <= half_width``.

    Boxes are in the robot frame. The minimum over a convex intersection sits at one of its
    vertices: a box corner inside the strip, a strip corner inside the box, or a crossing of a box
    edge with a strip edge; all three are tested. Returns inf where the footprint misses the strip.
    """
    n = boxes.shape[0]
    if n == 0:
        return np.zeros(0)
    corners = _box_corners(boxes)  # [N, 4, 2]
    px, py = corners[..., 0], corners[..., 1]
    cands = [np.where((px >= 0) & (px <= length) & (np.abs(py) <= half_width), px, np.inf)]
    # Strip corners inside the box (convex, counter-clockwise: every edge has it on its left).
    ex, ey = np.roll(px, -1, axis=1) - px, np.roll(py, -1, axis=1) - py  # edge vectors
    for sx, sy in ((0.0, half_width), (0.0, -half_width), (length, half_width), (length, -half_width)):
        inside = ((ex * (sy - py) - ey * (sx - px)) >= 0).all(axis=1)
        cands.append(np.where(inside, sx, np.inf)[:, None])
    qx, qy = np.roll(px, -1, axis=1), np.roll(py, -1, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        for line_y in (half_width, -half_width):  # box edges against the strip's long sides
            u = (line_y - py) / (qy - py)
            x = px + u * (qx - px)
            ok = (u >= 0) & (u <= 1) & (x >= 0) & (x <= length)
            cands.append(np.where(ok, x, np.inf))
        for line_x in (0.0, length):  # box edges against the strip's ends
            u = (line_x - px) / (qx - px)
            y = py + u * (qy - py)
            ok = (u >= 0) & (u <= 1) & (np.abs(y) <= half_width)
            cands.append(np.where(ok, line_x, np.inf))
    return np.min(np.concatenate(cands, axis=1), axis=1)


def _circle_strip_distance(circles: np.ndarray, length: float, half_width: float) -> np.ndarray:
    """Smallest ``x`` of each disc (robot frame: ``cx, cy, r``) within the strip (inf: misses)."""
    if circles.shape[0] == 0:
        return np.zeros(0)
    cx, cy, r = circles[:, 0], circles[:, 1], circles[:, 2]
    nearest_y = np.clip(cy, -half_width, half_width)
    gap = np.abs(nearest_y - cy)
    half_chord = np.sqrt(np.clip(r * r - gap * gap, 0.0, None))
    low, high = cx - half_chord, cx + half_chord
    hit = (gap < r) & (high >= 0) & (low <= length)
    return np.where(hit, np.maximum(low, 0.0), np.inf)


def _to_robot_frame(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = xy[:, 0] - pose[0], xy[:, 1] - pose[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)


def path_distances(
    pose: np.ndarray,
    boxes: np.ndarray,
    cylinders: np.ndarray,
    length: float,
    width: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Distance along the robot's path to every box and cylinder (inf where not in the path).

    Args:
        pose: robot ``x, y, yaw``.
        boxes: ``[Nb, >=5]`` world-frame boxes.
        cylinders: ``[Nc, >=3]`` world-frame cylinders.
        length: corridor length ahead of the robot.
        width: corridor width.

    Returns:
        ``(box_distances [Nb], cylinder_distances [Nc])``.
    """
    half = width / 2.0
    rb = boxes[:, :5].copy()
    if rb.shape[0]:
        rb[:, :2] = _to_robot_frame(rb[:, :2], pose)
        rb[:, 4] = rb[:, 4] - pose[2]
    rc = cylinders[:, :3].copy()
    if rc.shape[0]:
        rc[:, :2] = _to_robot_frame(rc[:, :2], pose)
    db = _box_strip_distance(rb, length, half)
    dc = _circle_strip_distance(rc, length, half)
    db = np.where(boxes[:, 2] > 0, db, np.inf) if boxes.shape[0] else db
    dc = np.where(cylinders[:, 2] > 0, dc, np.inf) if cylinders.shape[0] else dc
    return db, dc


# ------------------------------------------------------------------------------- generation
def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(entropy=int(seed), spawn_key=(stream,)))


class _Objects:
    """A growing list of boxes or cylinders with reflectivity and class."""

    def __init__(self, width: int) -> None:
        self.rows: list[list[float]] = []
        self.refl: list[float] = []
        self.kind: list[int] = []
        self.width = width

    def add(self, row: list[float], refl: float, kind: int) -> None:
        self.rows.append([float(v) for v in row])
        self.refl.append(float(refl))
        self.kind.append(int(kind))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = np.array(self.rows, dtype=np.float64).reshape(-1, self.width)
        return rows, np.array(self.refl, dtype=np.float64), np.array(self.kind, dtype=np.int64)


_VEHICLE_TYPES = (  # probability, half-length range, half-width range, height range
    (0.70, (2.05, 2.45), (0.85, 0.95), (1.40, 1.60)),
    (0.20, (2.50, 2.80), (0.95, 1.05), (1.90, 2.50)),
    (0.10, (3.50, 5.00), (1.20, 1.25), (3.00, 3.60)),
)


def _vehicle_shape(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """Half-length, half-width, height and reflectivity of a random car, van or truck."""
    probs = np.array([t[0] for t in _VEHICLE_TYPES])
    _, hl, hw, h = _VEHICLE_TYPES[int(rng.choice(len(probs), p=probs))]
    return rng.uniform(*hl), rng.uniform(*hw), rng.uniform(*h), rng.uniform(0.5, 0.9)


def _intersections(rng: np.random.Generator, cfg: WorldConfig, x_lo: float, x_hi: float) -> np.ndarray:
    xs, x = [], x_lo + rng.uniform(0, cfg.block_length[1])
    while x < x_hi:
        xs.append(x)
        x += rng.uniform(*cfg.block_length)
    return np.array(xs)


def _in_intersection(x: float, crossings: np.ndarray, margin: float) -> bool:
    return bool(crossings.size) and bool(np.any(np.abs(crossings - x) < 6.0 + margin))


def _static_world(
    rng: np.random.Generator, cfg: WorldConfig, x_lo: float, x_hi: float, crossings: np.ndarray
) -> tuple[_Objects, _Objects]:
    boxes, cyls = _Objects(7), _Objects(5)
    edges = np.concatenate([[x_lo - 50], crossings, [x_hi + 50]])
    for side in (-1.0, 1.0):
        for start, end in zip(edges[:-1], edges[1:]):
            a, b = start + 9.0, end - 9.0  # corner clearance of the cross streets
            if b - a < 5:
                continue
            # Buildings, back to back with the odd gap, set back a little from the sidewalk.
            x = a
            while x < b - 4:
                length = min(rng.uniform(8, 30), b - x)
                depth = rng.uniform(8, 20)
                setback = rng.uniform(0, 2.5)
                height = rng.uniform(*cfg.building_height)
                cy = side * (_SIDEWALK + setback + depth / 2)
                boxes.add([x + length / 2, cy, length / 2, depth / 2, 0.0, 0.0, height], rng.uniform(0.3, 0.7), STATIC)
                x += length + (rng.uniform(1.5, 6.0) if rng.random() < cfg.building_gap else 0.0)
            # Street lights at the kerb.
            x = a + rng.uniform(0, 10)
            while x < b:
                cyls.add([x, side * (_KERB + 0.4), 0.12, 0.0, 7.0], 0.5, STATIC)
                x += rng.uniform(25, 35)
            # A row of trees: trunk and canopy.
            if rng.random() < cfg.tree_probability:
                x = a + rng.uniform(2, 8)
                while x < b:
                    y = side * (_KERB + 1.8 + rng.uniform(-0.3, 0.3))
                    top = rng.uniform(6.0, 10.0)
                    cyls.add([x, y, rng.uniform(0.15, 0.25), 0.0, 2.8], 0.25, STATIC)
                    cyls.add([x, y, rng.uniform(1.4, 2.4), rng.uniform(2.4, 3.2), top], 0.2, STATIC)
                    x += rng.uniform(8, 15)
            # Parked vehicles along the kerb.
            x = a
            while x < b - 5:
                hl, hw, h, refl = _vehicle_shape(rng)
                if x + 2 * hl > b:
                    break
                if rng.random() < cfg.parking_occupancy:
                    cy = side * (_LANE + 1.0 + rng.uniform(-0.15, 0.15))
                    boxes.add([x + hl, cy, hl, hw, rng.normal(0, 0.02), 0.0, h], refl, VEHICLE)
                x += 2 * hl + rng.uniform(0.8, 4.0)
    return boxes, cyls


def _roadworks(
    rng: np.random.Generator, cfg: WorldConfig, x_lo: float, x_hi: float, crossings: np.ndarray
) -> tuple[_Objects, _Objects, list[tuple[float, float, float]]]:
    """Obstacles on the robot's lane and the stretches ``(start, end, top y)`` they block."""
    boxes, cyls = _Objects(7), _Objects(5)
    blocks: list[tuple[float, float, float]] = []
    x = x_lo
    mean_gap = 100.0 / cfg.roadworks_rate if cfg.roadworks_rate > 0 else math.inf
    while True:
        x += 25.0 + rng.exponential(max(mean_gap - 25.0, 1.0))
        if x > x_hi:
            break
        if _in_intersection(x, crossings, 12.0):
            continue
        kind = int(rng.choice(4, p=[0.35, 0.3, 0.2, 0.15]))
        if kind == 0:  # a line of traffic cones, angled in from the kerb
            n = int(rng.integers(3, 7))
            spacing = rng.uniform(1.5, 2.5)
            y0, y1 = -_LANE + 0.3, rng.uniform(-2.2, -1.7)
            for i in range(n):
                y = y0 + (y1 - y0) * min(1.0, i / 2)
                cyls.add([x + i * spacing, y, rng.uniform(0.14, 0.2), 0.0, rng.uniform(0.5, 0.75)], rng.uniform(0.8, 0.95), STATIC)
            blocks.append((x - 0.2, x + (n - 1) * spacing + 0.2, y1 + 0.2))
        elif kind == 1:  # a striped barrier across the right part of the lane
            hw = rng.uniform(0.6, 0.9)
            cy = -_LANE + 0.2 + hw + rng.uniform(0.0, 0.3)
            boxes.add([x, cy, rng.uniform(0.12, 0.25), hw, rng.normal(0, 0.05), 0.0, rng.uniform(1.0, 1.2)], rng.uniform(0.7, 0.9), STATIC)
            blocks.append((x - 0.3, x + 0.3, cy + hw))
        elif kind == 2:  # a wheelie bin (black plastic) or a skip (dull painted steel)
            if rng.random() < 0.6:
                r = rng.uniform(0.3, 0.4)
                cy = rng.uniform(-_LANE + 0.5, -2.3)
                cyls.add([x, cy, r, 0.0, rng.uniform(0.85, 1.05)], rng.uniform(0.08, 0.2), STATIC)
                blocks.append((x - r, x + r, cy + r))
            else:
                hl, hw = rng.uniform(1.0, 1.8), rng.uniform(0.7, 0.9)
                cy = -_LANE + 0.3 + hw
                boxes.add([x + hl, cy, hl, hw, rng.normal(0, 0.03), 0.0, rng.uniform(1.0, 1.4)], rng.uniform(0.15, 0.3), STATIC)
                blocks.append((x, x + 2 * hl, cy + hw))
        else:  # debris: a low box or two
            for _ in range(int(rng.integers(1, 3))):
                hl, hw = rng.uniform(0.2, 0.5), rng.uniform(0.2, 0.5)
                cx, cy = x + rng.uniform(0, 2), rng.uniform(-_LANE + 0.5, -2.2)
                boxes.add([cx, cy, hl, hw, rng.uniform(0, math.pi), 0.0, rng.uniform(0.35, 0.8)], rng.uniform(0.1, 0.25), STATIC)
                blocks.append((cx - 0.7, cx + 0.7, cy + 0.7))
    return boxes, cyls, blocks


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


class _LanePath:
    """The lateral position of the robot's lane path: the lane centre, moved over at road works.

    At a road works stretch ``[start, end]`` whose obstacles reach up to ``top``, the path moves
    over to leave the robot's half-width plus 0.25 m of clearance, ramping in over the 6 m before
    it and back over the 10 m after it. Tabulated every 5 cm and interpolated.
    """

    def __init__(self, blocks: list[tuple[float, float, float]], half_width: float, x_lo: float, x_hi: float) -> None:
        self.grid = np.arange(x_lo - 50.0, x_hi + 250.0, 0.05)
        y = np.full_like(self.grid, _ROBOT_LANE)
        for start, end, top in blocks:
            target = max(_ROBOT_LANE, top + half_width + 0.25)
            ramp_in = _smoothstep((self.grid - (start - 7.0)) / 6.0)
            ramp_out = 1.0 - _smoothstep((self.grid - (end + 1.0)) / 10.0)
            y = np.maximum(y, _ROBOT_LANE + (target - _ROBOT_LANE) * np.minimum(ramp_in, ramp_out))
        self.values = y
        self.slopes = np.arctan(np.gradient(y, self.grid))

    def y(self, x: np.ndarray | float) -> np.ndarray:
        """Lateral position of the path at ``x``."""
        return np.interp(x, self.grid, self.values)

    def heading(self, x: np.ndarray | float) -> np.ndarray:
        """Heading (radians) of the path at ``x``."""
        return np.interp(x, self.grid, self.slopes)


def simulate_drive(cfg: WorldConfig, steps: int, seed: int) -> Drive:
    """Generate a world and drive the robot through it for ``steps`` time steps.

    Args:
        cfg: world parameters.
        steps: number of time steps (scans).
        seed: seed of this drive (its world, traffic and the robot's speed).

    Returns:
        The :class:`Drive`.

    Raises:
        ValueError: if ``steps < 1``.
    """
    if steps < 1:
        raise ValueError(f"a drive needs at least one step, got {steps}")
    dt = cfg.step_seconds
    world_rng, traffic_rng, robot_rng = _rng(seed, 0), _rng(seed, 1), _rng(seed, 2)
    x_lo, x_hi = -120.0, cfg.robot_speed[1] * 1.3 * steps * dt + 150.0
    crossings = _intersections(world_rng, cfg, x_lo, x_hi)
    s_boxes, s_cyls = _static_world(world_rng, cfg, x_lo, x_hi, crossings)
    w_boxes, w_cyls, blocks = _roadworks(world_rng, cfg, 15.0, x_hi - 100.0, crossings)
    for src, dst in ((w_boxes, s_boxes), (w_cyls, s_cyls)):
        dst.rows += src.rows
        dst.refl += src.refl
        dst.kind += src.kind
    static_boxes, static_box_refl, static_box_kind = s_boxes.arrays()
    static_cyls, static_cyl_refl, static_cyl_kind = s_cyls.arrays()
    path = _LanePath(blocks, cfg.corridor_width / 2, x_lo, x_hi)
    # Only fixed obstacles next to the road can enter the path: keep those, sorted along x, so
    # each step looks at the few near the robot.
    near_b = np.flatnonzero(np.abs(static_boxes[:, 1]) < _KERB + 3) if len(static_boxes) else np.zeros(0, np.int64)
    near_b = near_b[np.argsort(static_boxes[near_b, 0])]
    near_c = np.flatnonzero(np.abs(static_cyls[:, 1]) < _KERB + 3) if len(static_cyls) else np.zeros(0, np.int64)
    near_c = near_c[np.argsort(static_cyls[near_c, 0])]
    near_b_x, near_c_x = static_boxes[near_b, 0], static_cyls[near_c, 0]

    # Traffic. Vehicles: rows [x, speed, desired speed, half-length, half-width, height, refl];
    # pedestrians: rows [x, y, vx, vy, radius, height, refl, seconds left waiting].
    def new_vehicle(x: float, speed: float) -> list[float]:
        hl, hw, h, refl = _vehicle_shape(traffic_rng)
        return [x, speed, speed, hl, hw, h, refl]

    def new_pedestrian(x: float, y: float, vx: float, vy: float) -> list[float]:
        child = traffic_rng.random() < 0.15
        height = traffic_rng.uniform(1.15, 1.45) if child else traffic_rng.uniform(1.5, 1.95)
        radius = traffic_rng.uniform(0.16, 0.22) if child else traffic_rng.uniform(0.22, 0.32)
        return [x, y, vx, vy, radius, height, traffic_rng.uniform(0.25, 0.5), 0.0]

    # Start with traffic already on the street.
    lead_rows, oncoming_rows, ped_rows = [], [], []
    x = 20.0
    while x < 130.0:
        x += traffic_rng.exponential(60.0)
        lead_rows.append(new_vehicle(x, traffic_rng.uniform(3.5, 10.0)))
    x = -40.0
    while x < 130.0:
        x += traffic_rng.exponential(50.0)
        oncoming_rows.append(new_vehicle(x, -traffic_rng.uniform(6.0, 12.0)))
    for _ in range(traffic_rng.poisson(cfg.sidewalk_pedestrians * (x_hi - x_lo) / 100.0)):
        side = traffic_rng.choice([-1.0, 1.0])
        y = side * traffic_rng.uniform(_KERB + 0.6, _SIDEWALK - 0.4)
        vx = traffic_rng.choice([-1.0, 1.0]) * traffic_rng.uniform(0.9, 1.6)
        ped_rows.append(new_pedestrian(traffic_rng.uniform(x_lo, x_hi), y, vx, 0.0))
    lead = np.array(lead_rows, dtype=np.float64).reshape(-1, 7)
    oncoming = np.array(oncoming_rows, dtype=np.float64).reshape(-1, 7)
    peds = np.array(ped_rows, dtype=np.float64).reshape(-1, 8)

    base_speed = robot_rng.uniform(*cfg.robot_speed)
    desired = base_speed
    robot_x, speed = 0.0, desired * 0.8
    poses = np.zeros((steps, 3))
    speeds = np.zeros(steps)
    labels = np.zeros(steps, dtype=np.int64)
    label_dist = np.full(steps, np.inf)
    moving_boxes: list[np.ndarray] = []
    moving_box_refl: list[np.ndarray] = []
    moving_cyls: list[np.ndarray] = []
    moving_cyl_refl: list[np.ndarray] = []
    length, width = cfg.corridor_length, cfg.corridor_width

    for t in range(steps):
        pose = np.array([robot_x, float(path.y(robot_x)), float(path.heading(robot_x))])
        # The obstacles of this step, world frame.
        mb = np.zeros((len(lead) + len(oncoming), 7))
        mb[:, 0] = np.concatenate([lead[:, 0], oncoming[:, 0]])
        mb[: len(lead), 1] = path.y(lead[:, 0])
        mb[len(lead) :, 1] = _ONCOMING_LANE
        mb[:, 2] = np.concatenate([lead[:, 3], oncoming[:, 3]])
        mb[:, 3] = np.concatenate([lead[:, 4], oncoming[:, 4]])
        mb[: len(lead), 4] = path.heading(lead[:, 0])
        mb[:, 6] = np.concatenate([lead[:, 5], oncoming[:, 5]])
        pc = np.zeros((len(peds), 5))
        pc[:, 0], pc[:, 1], pc[:, 2], pc[:, 4] = peds[:, 0], peds[:, 1], peds[:, 4], peds[:, 5]
        moving_boxes.append(mb)
        moving_box_refl.append(np.concatenate([lead[:, 6], oncoming[:, 6]]))
        moving_cyls.append(pc)
        moving_cyl_refl.append(peds[:, 6].copy())

        # Ground truth: the nearest obstacle in the path.
        lo, hi = robot_x - 12.0, robot_x + length + 12.0
        ib = near_b[np.searchsorted(near_b_x, lo) : np.searchsorted(near_b_x, hi)]
        ic = near_c[np.searchsorted(near_c_x, lo) : np.searchsorted(near_c_x, hi)]
        close_mb = np.flatnonzero(np.abs(mb[:, 0] - robot_x) < length + 20.0)
        close_pc = np.flatnonzero(np.abs(pc[:, 0] - robot_x) < length + 20.0)
        d_sb, d_sc = path_distances(pose, static_boxes[ib], static_cyls[ic], length, width)
        d_mb, d_pc = path_distances(pose, mb[close_mb], pc[close_pc], length + 10.0, width)
        dists = np.concatenate([d_sb, d_sc, d_mb, d_pc])
        kinds = np.concatenate(
            [static_box_kind[ib], static_cyl_kind[ic], np.full(len(d_mb), VEHICLE), np.full(len(d_pc), PEDESTRIAN)]
        )
        if dists.size and dists.min() <= length:
            i = int(np.argmin(dists))
            labels[t], label_dist[t] = kinds[i], dists[i]
        poses[t], speeds[t] = pose, speed

        # The robot: its desired speed changes now and then; it brakes for pedestrians and
        # vehicles up to 10 m beyond the task's corridor, to stop about 4 m short of them.
        if robot_rng.random() < dt / 5.0:
            desired = base_speed * robot_rng.uniform(0.6, 1.25)
        movers = np.concatenate([d_mb, d_pc])
        stop_at = float(movers.min()) if movers.size else math.inf
        target = min(desired, max(0.0, (stop_at - 4.0) / 1.2)) if math.isfinite(stop_at) else desired
        fixed = np.concatenate([d_sb, d_sc])
        if fixed.size and fixed.min() <= length:  # slow down to pass road works
            target = min(target, 1.2 + 0.2 * float(fixed.min()))
        speed = float(np.clip(target, speed - 5.0 * dt, speed + 2.0 * dt))
        robot_x += speed * math.cos(pose[2]) * dt

        # Vehicles in the robot's lane follow each other and stop for crossing pedestrians.
        if len(lead):
            lead = lead[np.argsort(lead[:, 0])]
            front, back = lead[:, 0] + lead[:, 3], lead[:, 0] - lead[:, 3]
            gap = np.append(back[1:], math.inf) - front
            crossing = peds[:, 3] != 0.0
            if crossing.any():
                px, py = peds[crossing, 0], peds[crossing, 1]
                rel = px[None, :] - front[:, None]
                in_lane = np.abs(py[None, :] - path.y(lead[:, 0])[:, None]) < 1.6
                gap = np.minimum(gap, np.where(in_lane & (rel > -1.0), rel, math.inf).min(axis=1))
            target = np.minimum(lead[:, 2], np.maximum(0.0, (gap - 4.0) / 1.2))
            lead[:, 1] = np.clip(target, lead[:, 1] - 5.0 * dt, lead[:, 1] + 2.0 * dt)
            lead[:, 0] += lead[:, 1] * dt
        oncoming[:, 0] += oncoming[:, 1] * dt
        if len(peds):
            walking = peds[:, 7] <= 0
            peds[:, 7] = np.where(walking, 0.0, peds[:, 7] - dt)
            peds[:, 0] += np.where(walking, peds[:, 2], 0.0) * dt
            peds[:, 1] += np.where(walking, peds[:, 3], 0.0) * dt
            crossing = peds[:, 3] != 0.0
            # Now and then a crossing pedestrian hesitates mid-street.
            hesitate = crossing & (np.abs(peds[:, 1]) < _LANE + 2.0) & (traffic_rng.random(len(peds)) < 0.004)
            peds[:, 7] = np.where(hesitate, traffic_rng.uniform(0.5, 2.5, len(peds)), peds[:, 7])
            # Pedestrians that reached the far sidewalk walk along it.
            arrived = crossing & (np.abs(peds[:, 1]) > _KERB + 0.8) & (np.sign(peds[:, 1]) == np.sign(peds[:, 3]))
            if arrived.any():
                n = int(arrived.sum())
                peds[arrived, 3] = 0.0
                peds[arrived, 2] = traffic_rng.choice([-1.0, 1.0], n) * traffic_rng.uniform(0.9, 1.6, n)
        # Arrivals and departures, relative to the robot.
        horizon_x = robot_x + 120.0
        new_lead, new_oncoming, new_peds = [], [], []
        if traffic_rng.random() < cfg.lead_vehicle_rate * dt:
            if not len(lead) or lead[:, 0].max() < horizon_x - 10:
                new_lead.append(new_vehicle(horizon_x, traffic_rng.uniform(3.5, 10.0)))
        if traffic_rng.random() < cfg.pullout_rate * dt:
            # A car pulls out into the robot's lane a little ahead of it and speeds up.
            x_new = robot_x + traffic_rng.uniform(10.0, 30.0)
            if not len(lead) or np.abs(lead[:, 0] - x_new).min() > 12.0:
                car = new_vehicle(x_new, 0.0)
                car[2] = traffic_rng.uniform(3.0, 8.0)
                new_lead.append(car)
        if traffic_rng.random() < cfg.oncoming_rate * dt:
            new_oncoming.append(new_vehicle(horizon_x, -traffic_rng.uniform(6.0, 12.0)))
        if traffic_rng.random() < cfg.crossing_rate * dt:
            side = traffic_rng.choice([-1.0, 1.0])
            vy = -side * traffic_rng.uniform(1.0, 1.6)
            # Start where the pedestrian reaches the robot's lane a few metres ahead of it.
            to_lane = abs(side * (_KERB + 0.5) - _ROBOT_LANE) / abs(vy)
            cx = robot_x + speed * to_lane + traffic_rng.uniform(2.0, 25.0)
            group = 1 + int(traffic_rng.random() < 0.3) + int(traffic_rng.random() < 0.1)
            for k in range(group):
                new_peds.append(new_pedestrian(cx + 0.8 * k, side * (_KERB + 0.5 + 0.4 * k), traffic_rng.normal(0, 0.1), vy))
        if new_lead:
            lead = np.concatenate([lead, np.array(new_lead)])
        if new_oncoming:
            oncoming = np.concatenate([oncoming, np.array(new_oncoming)])
        if new_peds:
            peds = np.concatenate([peds, np.array(new_peds)])
        lead = lead[(lead[:, 0] > robot_x - 60.0) & (lead[:, 0] < robot_x + 200.0)]
        oncoming = oncoming[oncoming[:, 0] > robot_x - 80.0]
        peds = peds[(peds[:, 0] > x_lo) & (peds[:, 0] < x_hi)]

    def pad(items: list[np.ndarray], refl: list[np.ndarray], width_: int) -> tuple[np.ndarray, np.ndarray]:
        most = max(1, max(len(a) for a in items))
        out = np.zeros((steps, most, width_))
        out_refl = np.zeros((steps, most))
        for i, (a, r) in enumerate(zip(items, refl)):
            out[i, : len(a)] = a
            out_refl[i, : len(r)] = r
        return out, out_refl

    mbox, mbox_refl = pad(moving_boxes, moving_box_refl, 7)
    mcyl, mcyl_refl = pad(moving_cyls, moving_cyl_refl, 5)
    return Drive(
        pose=poses,
        speed=speeds,
        label=labels,
        label_distance=label_dist,
        static_boxes=static_boxes,
        static_box_refl=static_box_refl,
        static_box_kind=static_box_kind,
        static_cylinders=static_cyls,
        static_cylinder_refl=static_cyl_refl,
        static_cylinder_kind=static_cyl_kind,
        moving_boxes=mbox,
        moving_box_refl=mbox_refl,
        moving_box_kind=np.where(mbox[..., 2] > 0, VEHICLE, NONE),
        moving_cylinders=mcyl,
        moving_cylinder_refl=mcyl_refl,
        moving_cylinder_kind=np.where(mcyl[..., 2] > 0, PEDESTRIAN, NONE),
    )
