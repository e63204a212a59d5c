"""Parked cars in a row (r3_ops.perception.split): a cluster holding several cars is cut between
their roofs when a roof sensor sees them from above; single cars, walls and the project's low rig
are left whole. Scenes are cast by the simulator's LiDAR from a roof-mounted Pandar64 (PandaSet's
sensor) and from the project's three VLP-16s; real sweeps in test_lidar_eval."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from r3_ops.core.categories import VEHICLE_CLASSES
from r3_ops.perception.clustering import cluster_points
from r3_ops.perception.detect import DEFAULT, detect_frame, rig_config
from r3_ops.perception.ground import segment_ground
from r3_ops.perception.rigs import load_rig, PROJECT_RIG_FILE
from r3_ops.perception.split import split_rows
from r3_ops.sim.scene import Material, Scene, empty_cylinders, heightmap_from_function
from r3_ops.sim.lidar import cast_sweep
from r3_ops.sim.vehicle_training import TrainingRig, rig_sensors
from r3_ops.sim.vehicles import MODELS, vehicle_parts

NO_SPLIT = replace(DEFAULT, split=replace(DEFAULT.split, min_extent_m=np.inf))

ROOF = TrainingRig("Pandar64", z_m=1.95)


def _scene(boxes: list[tuple[float, float, float, float, float, float, float]], classes: list[str],
           walls: list[tuple[float, float, float, float, float, float, float]] = ()) -> Scene:
    """A flat road with vehicles (envelopes cx, cy, z_bottom, l, w, h, yaw, cast as their parts) and
    plain boxes in the same layout."""
    ground = heightmap_from_function(-40.0, -40.0, 801, 801, 0.1, lambda x, y: np.zeros_like(x),
                                     lambda x, y: np.zeros_like(x, dtype=np.uint8))
    envelope = np.array(boxes, dtype=np.float64).reshape(-1, 7)
    parts, materials, _ = vehicle_parts(envelope, np.array([VEHICLE_CLASSES.index(c) for c in classes]))
    if walls:
        parts = np.vstack([parts, np.array(walls, dtype=np.float64)])
        materials = np.concatenate([materials, np.full(len(walls), Material.CONCRETE, np.uint8)])
    return Scene(ground, parts, materials, empty_cylinders(), np.zeros(0, np.uint8))


def _sweep(scene: Scene, rig: TrainingRig, seed: int) -> tuple[np.ndarray, object]:
    """Returns of ``rig``'s sensors in base_link (N, 3) and the detector's rig."""
    sensors, _, detector_rig = rig_sensors(rig)
    parts = []
    for k, sensor in enumerate(sensors):
        hits = cast_sweep(scene, sensor.mount, sensor.lidar, np.random.default_rng([seed, k]))
        xyz1 = np.column_stack([hits["x"], hits["y"], hits["z"], np.ones(len(hits))])
        parts.append((xyz1 @ np.asarray(sensor.mount).T)[:, :3])
    return np.vstack(parts), detector_rig


def _row(n: int, gap_m: float, y_m: float = -6.0, x0_m: float = 4.0) -> tuple[list, list[str]]:
    """``n`` cars (the first nominal model) parked along the kerb, ``gap_m`` between bumpers."""
    length, width, height = MODELS["car"][0]
    boxes = [(x0_m + i * (length + gap_m), y_m, 0.0, length, width, height, 0.0) for i in range(n)]
    return boxes, ["car"] * n


def _found(objects: dict, boxes: list) -> int:
    return sum(bool(np.any(np.hypot(objects["cx"] - b[0], objects["cy"] - b[1]) <= 1.0)) for b in boxes)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("gap_m", [0.25, 0.4])
def test_cars_parked_bumper_to_bumper_are_reported_one_by_one_from_a_roof_sensor(seed, gap_m):
    boxes, classes = _row(3, gap_m)
    points, rig = _sweep(_scene(boxes, classes), ROOF, seed)
    whole = detect_frame(points, rig_config(rig, NO_SPLIT))
    cut = detect_frame(points, rig_config(rig, DEFAULT))
    assert _found(whole, boxes) == 0          # one cluster of three cars: too long for a car
    assert _found(cut, boxes) == 3
    assert cut["length"].max() < 6.0


@pytest.mark.parametrize("seed", [0, 1])
def test_a_single_car_and_a_wall_are_not_cut(seed):
    boxes, classes = _row(1, 0.0)
    wall = [(7.0, 9.75, 0.0, 14.0, 0.3, 1.6, 0.0)]  # 14 m long, 1.6 m high, 9.6 m to the left
    points, rig = _sweep(_scene(boxes, classes, wall), ROOF, seed)
    config = rig_config(rig, DEFAULT)
    ground = segment_ground(points, config.ground)
    obstacles, height = points[ground.keep], ground.height_above_ground_m[ground.keep]
    labels, hulls = cluster_points(obstacles, config.cluster)
    k = hulls.point_count.size
    top = np.array([height[labels == j].max() for j in range(k)])
    extent = np.array([np.hypot(*np.ptp(obstacles[labels == j, :2], axis=0)) for j in range(k)])
    assert (extent > config.split.min_extent_m).sum() >= 2  # the car and the wall are tested
    cut, _ = split_rows(obstacles, height, labels, hulls, top, extent, np.full(k, 1.95),
                        config.ground.max_height_m, config.split)
    assert cut is labels
    objects = detect_frame(points, config)
    assert _found(objects, boxes) == 1 and objects["cx"].size == 1


def test_the_project_rig_never_cuts_a_cluster_it_sees_from_below():
    """Three VLP-16s 0.6 m high see a wall's upper band as ring stripes, so the split step is off
    for clusters seen from below: the detections with and without it are the same (the three cars
    stay one 14.5 m cluster, which the filter drops: the limit of this choice, see split.py)."""
    boxes, classes = _row(3, 0.3)
    points, _ = _sweep(_scene(boxes, classes), TrainingRig("project"), 0)
    rig = load_rig(PROJECT_RIG_FILE)
    with_split = detect_frame(points, rig_config(rig, DEFAULT))
    without = detect_frame(points, rig_config(rig, NO_SPLIT))
    assert with_split.keys() == without.keys()
    for name in with_split:
        np.testing.assert_array_equal(with_split[name], without[name])
