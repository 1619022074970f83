"""The LIDAR simulator: exact ray casting, exact ground truth, features, reproducibility."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from offbench.envs.lidar.features import (
    FeatureSpec,
    cloud_feature_names,
    cloud_features,
    path_descriptor,
    points_to_range_image,
    range_image_to_points,
    robot_features,
    scan_change,
)
from offbench.envs.lidar.render import scan_drive
from offbench.envs.lidar.scanner import NO_RETURN, Obstacles, ScannerSpec, cast_scans
from offbench.envs.lidar.world import (
    CLASS_NAMES,
    PEDESTRIAN,
    STATIC,
    VEHICLE,
    WorldConfig,
    path_distances,
    simulate_drive,
)

SPEC = ScannerSpec()


def obstacles(boxes=(), cylinders=(), box_refl=0.5, cyl_refl=0.5) -> Obstacles:
    b = torch.tensor([list(r) for r in boxes] or [[0.0] * 7], dtype=torch.float32)[None]
    c = torch.tensor([list(r) for r in cylinders] or [[0.0] * 5], dtype=torch.float32)[None]
    return Obstacles(b, torch.full(b.shape[:2], box_refl), c, torch.full(c.shape[:2], cyl_refl))


def column(azimuth: float) -> int:
    """The azimuth step nearest to ``azimuth`` radians."""
    return int(torch.argmin((SPEC.azimuths - azimuth).abs()))


def test_ground_ranges_are_exact_without_obstacles():
    ranges, intensity = cast_scans(SPEC, obstacles())
    elevations = SPEC.elevations
    for ring in range(SPEC.rings):
        e = float(elevations[ring])
        if e < 0:
            expected = SPEC.mount_height / math.sin(-e)
            assert ranges[0, ring] == pytest.approx(torch.full((SPEC.azimuth_steps,), expected), rel=1e-5)
            assert (intensity[0, ring] > 0).all()
        else:  # rising rays over empty ground: no return
            assert (ranges[0, ring] == NO_RETURN).all()


def test_side_wall_top_face_and_canopy_hits_are_exact():
    # A wall 10 m ahead (its near face at x = 9.5), a low long box to the left, a canopy behind.
    wall = (10.0, 0.0, 0.5, 5.0, 0.0, 0.0, 20.0)
    low = (0.0, 12.0, 30.0, 9.0, 0.0, 0.0, 0.5)  # near face at y = 3
    canopy = (-14.0, 0.0, 3.0, 2.5, 6.0)  # a disc of radius 3 at x = -14 from z = 2.5 to 6
    ranges, _ = cast_scans(SPEC, obstacles(boxes=[wall, low], cylinders=[canopy]))
    el = SPEC.elevations.tolist()
    ahead, left, behind = column(0.0), column(math.pi / 2), column(-math.pi)
    for ring, e in enumerate(el):
        # Straight ahead each ring meets the wall's face, unless it reaches the ground first.
        ground = SPEC.mount_height / math.tan(-e) if e < 0 else math.inf
        expected = min(9.5, ground) / math.cos(e)
        assert float(ranges[0, ring, ahead]) == pytest.approx(expected, rel=1e-5)
    # To the left, descending rings that clear the 0.5 m edge at 3 m come down on the top face.
    ring = el.index(min(el, key=lambda v: abs(v - math.radians(-5))))
    top = (0.5 - SPEC.mount_height) / math.tan(el[ring])
    assert 3.0 < top < 21.0
    assert float(ranges[0, ring, left]) == pytest.approx(top / math.cos(el[ring]), rel=1e-5)
    # Behind, a rising ring meets the canopy's bottom face (z = 2.5) inside its footprint.
    ring = el.index(min(el, key=lambda v: abs(v - math.radians(5))))
    bottom = (2.5 - SPEC.mount_height) / math.tan(el[ring])
    assert 11.0 <= bottom <= 17.0
    assert float(ranges[0, ring, behind]) == pytest.approx(bottom / math.cos(el[ring]), rel=1e-5)


def test_cylinder_hit_distance_and_reflectivity():
    ranges, intensity = cast_scans(SPEC, obstacles(cylinders=[(8.0, 0.0, 0.4, 0.0, 1.8)], cyl_refl=0.9))
    ring = int(torch.argmin(SPEC.elevations.abs()))  # the flattest ring hits at 1.2 m height
    e = float(SPEC.elevations[ring])
    assert float(ranges[0, ring, column(0.0)]) == pytest.approx(7.6 / math.cos(e), rel=1e-4)
    ground = cast_scans(SPEC, obstacles())[1]
    assert float(intensity[0, ring, column(0.0)]) > float(ground[0, 0, column(0.0)])


def test_noise_and_dropout_rates_and_batch_independence():
    room = [(10.0, 0.0, 0.5, 11.0, 0.0, 0.0, 20.0), (-10.0, 0.0, 0.5, 11.0, 0.0, 0.0, 20.0),
            (0.0, 10.0, 11.0, 0.5, 0.0, 0.0, 20.0), (0.0, -10.0, 11.0, 0.5, 0.0, 0.0, 20.0)]
    obs = obstacles(boxes=room)  # four walls: every laser returns
    clean, _ = cast_scans(SPEC, obs)
    assert (clean > 0).all()
    seeds = torch.tensor([11, 12], dtype=torch.int64)
    two = Obstacles(*(x.expand(2, *x.shape[1:]) for x in (obs.boxes, obs.box_reflectivity, obs.cylinders, obs.cylinder_reflectivity)))
    noisy, _ = cast_scans(SPEC, two, seeds=seeds)
    dropped = (noisy == 0) & (clean > 0)
    assert 0.015 < float(dropped.float().mean()) < 0.025
    kept = noisy > 0
    err = (noisy - clean)[kept]
    assert float(err.std()) == pytest.approx(SPEC.range_noise, rel=0.05)
    # Scan 1 alone equals scan 1 in the batch: noise is keyed by the scan's own seed.
    alone, _ = cast_scans(SPEC, obs, seeds=seeds[1:])
    assert torch.equal(alone[0], noisy[1])
    assert not torch.equal(noisy[0], noisy[1])


def _sampled_distance(box_or_circle, kind: str, length: float, width: float) -> float:
    """The nearest point of a footprint in the strip by dense sampling (the brute-force reference)."""
    u, v = np.meshgrid(np.linspace(-1, 1, 801), np.linspace(-1, 1, 801))
    if kind == "box":
        cx, cy, hl, hw, yaw = box_or_circle
        lx, ly = u * hl, v * hw
        x = cx + lx * math.cos(yaw) - ly * math.sin(yaw)
        y = cy + lx * math.sin(yaw) + ly * math.cos(yaw)
    else:
        cx, cy, r = box_or_circle
        inside = u * u + v * v <= 1
        x, y = (cx + r * u)[inside], (cy + r * v)[inside]
    ok = (x >= 0) & (x <= length) & (np.abs(y) <= width / 2)
    return float(x[ok].min()) if ok.any() else math.inf


@pytest.mark.parametrize(
    "box",
    [
        (8.0, 0.0, 1.0, 0.5, 0.0),  # straight ahead
        (6.0, 1.6, 1.0, 0.6, 0.0),  # half in the path
        (9.0, 2.0, 2.0, 0.4, 0.7),  # rotated, a corner reaches in
        (7.0, 0.0, 3.0, 3.0, 0.3),  # wider than the path: the strip's corners lie inside it
        (14.9, 0.0, 0.5, 0.5, 0.2),  # straddles the far end
        (5.0, 3.0, 1.0, 0.5, 0.0),  # beside the path
        (-3.0, 0.0, 1.0, 1.0, 0.0),  # behind the robot
    ],
)
def test_box_path_distance_matches_dense_sampling(box):
    pose = np.zeros(3)
    row = np.array([[*box, 0.0, 1.0]])
    db, _ = path_distances(pose, row, np.zeros((0, 5)), 15.0, 2.2)
    expected = _sampled_distance(box, "box", 15.0, 2.2)
    if math.isinf(expected):
        assert math.isinf(db[0])
    else:
        assert db[0] == pytest.approx(expected, abs=0.02)


@pytest.mark.parametrize("circle", [(6.0, 0.0, 0.3), (6.0, 1.3, 0.3), (6.0, 1.5, 0.3), (15.2, 0.0, 0.4), (0.1, 0.0, 0.3)])
def test_circle_path_distance_matches_dense_sampling(circle):
    pose = np.zeros(3)
    _, dc = path_distances(pose, np.zeros((0, 7)), np.array([[*circle, 0.0, 1.0]]), 15.0, 2.2)
    expected = _sampled_distance(circle, "circle", 15.0, 2.2)
    if math.isinf(expected):
        assert math.isinf(dc[0])
    else:
        assert dc[0] == pytest.approx(expected, abs=0.01)


def test_path_follows_the_robot_pose():
    # The same box seen from a robot that moved and turned: distances are in the robot's frame.
    pose = np.array([10.0, 5.0, math.pi / 2])
    box = np.array([[10.0, 13.0, 0.5, 1.0, 0.0, 0.0, 1.0]])  # 8 m ahead of the turned robot
    db, _ = path_distances(pose, box, np.zeros((0, 5)), 15.0, 2.2)
    assert db[0] == pytest.approx(7.0)  # its half-width 1.0 lies along the robot's heading


@pytest.fixture(scope="module")
def drive():
    return simulate_drive(WorldConfig(), 120, seed=3)


def test_drives_are_reproducible_and_seeded(drive):
    again = simulate_drive(WorldConfig(), 120, seed=3)
    other = simulate_drive(WorldConfig(), 120, seed=4)
    assert np.array_equal(drive.label, again.label) and np.array_equal(drive.pose, again.pose)
    assert not np.array_equal(drive.pose, other.pose)
    assert drive.label.min() >= 0 and drive.label.max() < len(CLASS_NAMES)
    finite = np.isfinite(drive.label_distance)
    assert np.array_equal(finite, drive.label != 0)
    assert (drive.label_distance[finite] <= WorldConfig().corridor_length).all()
    assert (drive.speed >= 0).all() and (drive.speed <= WorldConfig().robot_speed[1] * 1.25 + 1e-9).all()


def test_label_is_the_class_of_the_nearest_obstacle_in_the_path(drive):
    cfg = WorldConfig()
    for t in range(0, drive.steps, 7):
        boxes = np.concatenate([drive.static_boxes, drive.moving_boxes[t]])
        kinds_b = np.concatenate([drive.static_box_kind, drive.moving_box_kind[t]])
        cyls = np.concatenate([drive.static_cylinders, drive.moving_cylinders[t]])
        kinds_c = np.concatenate([drive.static_cylinder_kind, drive.moving_cylinder_kind[t]])
        db, dc = path_distances(drive.pose[t], boxes, cyls, cfg.corridor_length, cfg.corridor_width)
        dist = np.concatenate([db, dc])
        kinds = np.concatenate([kinds_b, kinds_c])
        if np.isfinite(dist).any():
            assert drive.label[t] == kinds[np.argmin(dist)]
            assert drive.label_distance[t] == pytest.approx(dist.min())
        else:
            assert drive.label[t] == 0


def test_scans_have_the_paper_payload_and_do_not_depend_on_batching(drive):
    first = [r for _, r, _ in scan_drive(drive, SPEC, 99, batch=16)]
    second = [r for _, r, _ in scan_drive(drive, SPEC, 99, batch=7)]
    a, b = torch.cat(first), torch.cat(second)
    assert torch.equal(a, b)
    payload = (a > 0).flatten(1).sum(1).float() * 16
    # A VLP-16 scan of a street: about 27,000 returns, about 430 KB (the paper measured 426 KB).
    assert 380_000 < float(payload.mean()) < 470_000


def test_features_see_what_is_in_the_path():
    fs = FeatureSpec()
    ped = (7.0, 0.0, 0.25, 0.0, 1.8)
    empty = cast_scans(SPEC, obstacles())
    person = cast_scans(SPEC, obstacles(cylinders=[ped], cyl_refl=0.4))
    cloud = cloud_features(SPEC, fs, torch.cat([empty[0], person[0]]), torch.cat([empty[1], person[1]]))
    names = cloud_feature_names(fs)
    assert cloud.shape == (2, len(names))
    near = names.index("nearest")
    assert float(cloud[0, near]) == pytest.approx(1.0)  # nothing: the far sentinel
    assert float(cloud[1, near]) * (fs.path_length + 1) == pytest.approx(6.75, abs=0.02)
    assert 1.4 < float(cloud[1, names.index("top")]) <= 1.8
    robot = robot_features(SPEC, fs, torch.cat([empty[0], person[0]]), torch.cat([empty[1], person[1]]))
    assert float(robot[1, 0]) < float(robot[0, 0])
    desc = path_descriptor(SPEC, fs, torch.cat([empty[0], person[0]]))
    assert torch.allclose(desc.norm(dim=1), torch.ones(2))
    assert float(((desc[0] - desc[1]) ** 2).sum()) > 0.05
    change = scan_change(SPEC, empty[0], person[0])
    assert 0.0 < float(change[0]) < 0.05
    assert float(scan_change(SPEC, empty[0], empty[0])[0]) == 0.0


def test_point_clouds_round_trip_through_the_range_image(drive):
    _, ranges, intensity = next(iter(scan_drive(drive, SPEC, 5, batch=2)))
    points = range_image_to_points(SPEC, ranges[0], intensity[0])
    assert points.shape == ((ranges[0] > 0).sum().item(), 4)
    back, back_i = points_to_range_image(SPEC, points)
    assert torch.allclose(back, ranges[0], atol=1e-3)
    assert torch.allclose(back_i, intensity[0], atol=1e-3)


def test_bad_point_clouds_are_refused():
    with pytest.raises(ValueError, match=r"\[P, 3\] or \[P, 4\]"):
        points_to_range_image(SPEC, torch.zeros(10, 5))
    with pytest.raises(ValueError, match="NaN"):
        points_to_range_image(SPEC, torch.tensor([[1.0, float("nan"), 0.0, 0.0]]))


def test_bad_configs_are_refused():
    with pytest.raises(ValueError, match="robot_speed"):
        WorldConfig(robot_speed=(5.0, 2.0))
    with pytest.raises(ValueError, match="dropout"):
        ScannerSpec(dropout=1.5)
    with pytest.raises(ValueError, match="robot_rings"):
        FeatureSpec(robot_rings=(1, 1))
    with pytest.raises(ValueError, match="at least one step"):
        simulate_drive(WorldConfig(), 0, 0)


def test_all_classes_occur_on_a_short_drive():
    labels = np.concatenate([simulate_drive(WorldConfig(), 300, seed=s).label for s in range(3)])
    present = set(np.unique(labels).tolist())
    assert {0, STATIC, PEDESTRIAN, VEHICLE} <= present
