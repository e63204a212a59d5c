"""The richer street (issue 13): vehicles of real sizes cast as parts (wheels, an underbody gap,
windows that return few rays), street furniture, pedestrians and cyclists, all labelled in the
ground truth."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from r3_ops.core.categories import NON_VEHICLE_CLASSES, VEHICLE_CLASSES
from r3_ops.sim.lidar import VLP16_HIRES, cast_sweep
from r3_ops.sim.presets import preset_scenarios
from r3_ops.sim.roads import build_network
from r3_ops.sim.scene import Material, Scene, empty_cylinders, heightmap_from_function
from r3_ops.sim.simulate import NON_VEHICLE_TRUTH_RANGE_M, simulate_dynamics
from r3_ops.sim.traffic import Traffic
from r3_ops.sim.vehicles import MODELS, SHAPES, draw_size, vehicle_parts


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_part_lies_inside_its_vehicles_envelope(seed):
    rng = np.random.default_rng(seed)
    n = 40
    classes = rng.integers(len(VEHICLE_CLASSES), size=n)
    sizes = np.array([draw_size(VEHICLE_CLASSES[c], rng) for c in classes])
    boxes = np.column_stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), rng.uniform(-1, 1, n),
                             sizes, rng.uniform(-math.pi, math.pi, n)])
    parts, materials, owner = vehicle_parts(boxes, classes)
    assert (np.diff(owner) != 0).sum() == n - 1  # each vehicle's parts are consecutive
    assert len(parts) == sum(len(SHAPES[VEHICLE_CLASSES[c]].parts) for c in classes) == len(materials)
    for part in parts:
        # the envelope the part belongs to: the one whose footprint holds the part's centre
        dx, dy = part[0] - boxes[:, 0], part[1] - boxes[:, 1]
        c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
        along, across = c * dx + s * dy, -s * dx + c * dy
        owner = np.flatnonzero((np.abs(along) <= boxes[:, 3] / 2 + 1e-9)
                               & (np.abs(across) <= boxes[:, 4] / 2 + 1e-9)
                               & np.isclose(part[6], boxes[:, 6]))
        assert len(owner) >= 1
        b = boxes[owner[0]]
        assert abs(along[owner[0]]) + part[3] / 2 <= b[3] / 2 + 1e-9
        assert abs(across[owner[0]]) + part[4] / 2 <= b[4] / 2 + 1e-9
        assert b[2] - 1e-9 <= part[2] and part[2] + part[5] <= b[2] + b[5] + 1e-9


def test_sizes_are_drawn_from_the_real_models_of_each_class():
    rng = np.random.default_rng(0)
    for name in VEHICLE_CLASSES:
        for _ in range(20):
            size = np.array(draw_size(name, rng))
            nearest = min(np.max(np.abs(size / np.array(m) - 1)) for m in MODELS[name])
            assert nearest <= 0.02 + 1e-12, (name, size)
    assert max(m[0] for m in MODELS["articulated_bus"]) == 18.75   # EU limit for articulated buses
    assert min(m[0] for m in MODELS["bus"]) >= 12.0
    with pytest.raises(ValueError, match="vehicle class 'tank'"):
        draw_size("tank", rng)


def test_the_traffic_refuses_a_class_mix_that_does_not_cover_every_class():
    from dataclasses import replace

    from r3_ops.config.sim import TRAFFIC

    network = build_network("fmtc", np.random.default_rng(0))
    with pytest.raises(ValueError, match="class_mix"):
        Traffic(network, replace(TRAFFIC, class_mix=(0.62, 0.26, 0.12)))


def _car_scene(solid: bool) -> tuple[Scene, np.ndarray]:
    """A flat road and one car 8 m to the left of the sensor, broadside: as parts or as a box."""
    ground = heightmap_from_function(-30.0, -30.0, 601, 601, 0.1, lambda x, y: np.zeros_like(x),
                                     lambda x, y: np.zeros_like(x, dtype=np.uint8))
    length, width, height = MODELS["car"][0]
    envelope = np.array([[0.0, 8.0, 0.0, length, width, height, 0.0]])
    if solid:
        boxes, materials = envelope, np.array([Material.VEHICLE], np.uint8)
    else:
        boxes, materials, _ = vehicle_parts(envelope, np.array([VEHICLE_CLASSES.index("car")]))
    return Scene(ground, boxes, materials, empty_cylinders(), np.zeros(0, np.uint8)), envelope[0]


def _sensor_at(height_m: float) -> np.ndarray:
    pose = np.eye(4)
    pose[2, 3] = height_m
    return pose


@pytest.mark.parametrize("seed", [0, 1])
def test_rays_pass_under_a_car_between_its_wheels_and_through_its_windows(seed):
    counts = {}
    for solid in (True, False):
        scene, (cx, cy, _, length, width, _, _) = _car_scene(solid)
        points = cast_sweep(scene, _sensor_at(0.6), VLP16_HIRES, np.random.default_rng(seed))
        x, y, z = points["x"], points["y"], points["z"] + 0.6
        # under the car between the axles, behind its near side (whose face returns low points too)
        footprint = (np.abs(x - cx) < length / 2 - 1.5) & (y > cy - width / 2 + 0.2) & (y < cy + width / 2)
        far_side = (np.abs(x - cx) < length / 2 - 1.5) & (y > cy + width / 2) & (y < cy + 12) & (z < 0.05)
        window = (np.abs(x - cx) < 1.0) & (z > 0.85) & (z < 1.30)
        face_y = cy - width / 2 + (0.0 if solid else 0.12)  # the glass is inset 0.12 m
        counts[solid] = {"under": int((footprint & (z < 0.1)).sum()), "beyond": int(far_side.sum()),
                         "window": int((window & (np.abs(y - face_y) < 0.08)).sum()),
                         "through": int((window & (y > cy - width / 2 + 0.25)).sum()),
                         "body": int(((np.abs(x - cx) < 1.0) & (z > 0.25) & (z < 0.75)
                                      & (np.abs(y - cy) < width / 2 + 0.05)).sum())}
    solid, parts = counts[True], counts[False]
    assert solid["under"] == 0 and solid["beyond"] == 0 and solid["through"] == 0
    assert parts["under"] > 0 or parts["beyond"] > 0          # the road under and behind the car shows
    assert parts["body"] >= 0.8 * solid["body"] > 0            # the body returns like a box
    assert 0 < parts["window"] <= 0.35 * solid["window"]       # glass reflects 15 % of the rays ...
    assert parts["through"] >= 0.5 * solid["window"]           # ... the others reach the seats or beyond


@pytest.fixture(scope="module")
def urban_truth():
    spec = next(s for s in preset_scenarios("tiny") if s.partition_key == "urban/any/expert")
    return simulate_dynamics(spec, 0).ground_truth


def test_the_ground_truth_labels_vehicles_and_non_vehicles_of_an_urban_drive(urban_truth):
    truth = urban_truth
    classes = Counter(truth["vehicle_class"].astype(str))
    assert set(classes) <= set(VEHICLE_CLASSES) | set(NON_VEHICLE_CLASSES)
    for name in ("car", "suv", "pedestrian", "bollard", "sign", "tree", "pole"):
        assert classes[name] > 0, (name, classes)
    non_vehicle = np.isin(truth["vehicle_class"].astype(str), NON_VEHICLE_CLASSES)
    assert np.hypot(truth["x"][non_vehicle], truth["y"][non_vehicle]).max() <= NON_VEHICLE_TRUTH_RANGE_M
    walking = np.isin(truth["vehicle_class"].astype(str), ["pedestrian", "cyclist"])
    assert not truth["parked"][walking].any() and truth["parked"][non_vehicle & ~walking].all()
    assert (truth["v"][truth["vehicle_class"] == "pedestrian"] < 3.0).all()
    for frame in np.unique(truth["frame"]):
        ids = truth["id"][truth["frame"] == frame]
        assert len(ids) == len(np.unique(ids))


def test_pedestrians_walk_at_walking_speed_and_stay_in_the_truth_while_near(urban_truth):
    truth = urban_truth
    ped = truth["vehicle_class"] == "pedestrian"
    ids, frames = truth["id"][ped], truth["frame"][ped]
    assert ((truth["v"][ped] > 0.3) & (truth["v"][ped] < 2.5)).all()
    seen = Counter(ids)
    assert max(seen.values()) >= 5 and len(np.unique(frames)) >= 5


@pytest.mark.parametrize("kind", ["fmtc", "urban", "highway"])
def test_every_network_has_labelled_furniture_and_parked_vehicles_only_of_vehicle_classes(kind):
    network = build_network(kind, np.random.default_rng(3))
    assert len(network.props) == len(network.props_class) > 0
    assert set(network.props_class) <= set(NON_VEHICLE_CLASSES)
    assert set(network.parked_class) <= set(VEHICLE_CLASSES)
    assert np.isfinite(network.props).all() and (network.props[:, 3:6] > 0).all()
    if kind == "urban":
        assert {"bollard", "bike_rack", "sign", "wall", "tree", "shrub"} <= set(network.props_class)
        assert len(network.walkers) > 0 and network.walkers.cyclist.any()
        # street trees overhang the parked cars: some crown covers some parked car's roof
        crowns = network.cylinders[network.cylinder_material == Material.FOLIAGE]
        near = np.hypot(network.parked[:, None, 0] - crowns[None, :, 0],
                        network.parked[:, None, 1] - crowns[None, :, 1]) < crowns[None, :, 3]
        assert near.any(axis=1).mean() > 0.1


def test_a_shrub_returns_from_inside_its_crown_not_only_from_its_surface():
    """Foliage is leaf clumps with gaps: rays go 0.3-1 m into a shrub before they return, as on
    real sweeps (a bush fills its box), unlike a wall or a car body."""
    from r3_ops.sim.lidar import VLP16_HIRES, cast_sweep, mount_pose
    from r3_ops.sim.scene import Scene, heightmap_from_function
    from r3_ops.sim.street import add_shrubs

    class Straight:
        def point(self, s, d):
            return np.asarray(s, float), np.broadcast_to(np.asarray(d, float), np.shape(s))

        def pose(self, s):
            s = np.asarray(s, float)
            return s, np.zeros_like(s), np.zeros_like(s)

    class Collect:
        boxes, props, classes = [], [], []

        def add_boxes(self, boxes, material):
            assert material == Material.FOLIAGE
            self.boxes.append(boxes)

        def add_props(self, name, envelopes):
            self.classes.append(name)
            self.props.append(envelopes)

    net = Collect()
    add_shrubs(net, Straight(), np.array([10.0]), np.array([0.0]), np.random.default_rng(4))
    assert net.classes == ["shrub"]
    radius = net.props[0][0, 3] / 2
    clumps = np.vstack(net.boxes)
    assert len(clumps) >= 5 and (clumps[:, 3:6] <= 0.5 + 1e-9).all()
    flat = heightmap_from_function(-5.0, -15.0, 60, 60, 0.5, lambda x, y: np.zeros_like(x),
                                   lambda x, y: np.zeros_like(x))
    scene = Scene(flat, clumps, np.full(len(clumps), int(Material.FOLIAGE), np.uint8), np.zeros((0, 5)),
                  np.zeros(0, np.uint8))
    hits = cast_sweep(scene, mount_pose(0.0, 0.0, 0.6, 0.0), VLP16_HIRES, np.random.default_rng(1))
    centre_distance = np.hypot(hits["x"] - 10.0, hits["y"])
    on = (centre_distance < radius + 0.1) & (hits["z"] > 0.05)
    inside = radius - centre_distance[on]          # how far inside the outline each return is, m
    assert on.sum() > 20
    assert np.percentile(inside, 90) > 0.3, np.percentile(inside, [10, 50, 90])


def test_street_furniture_of_a_simulated_urban_drive_is_not_reported_as_vehicles(tmp_path):
    """Issue 12: bollards, bike racks, barriers and signs are not vehicles. The production detector,
    configured from the log's own rig, on 20 frames of the tiny urban drive."""
    from dataclasses import replace

    import polars as pl

    from r3_ops.perception import detect, detection_quality, rigs
    from r3_ops.sim.simulate import write_scenario
    from r3_ops.sources.ingest import read_extrinsics, read_log

    spec = replace(next(s for s in preset_scenarios("tiny") if s.partition_key == "urban/any/expert"),
                   n_frames=20)
    path = write_scenario(spec, 1, tmp_path / f"{spec.name}.mcap", "tiny")
    points, _, truth, _ = read_log(path)
    points, truth = pl.from_arrow(points), pl.from_arrow(truth)
    furniture = ("bollard", "bike_rack", "barrier", "sign")
    assert truth.filter(pl.col("vehicle_class").is_in(furniture)).height > 0
    config = detect.rig_config(rigs.log_rig(read_extrinsics(path)), detect.DEFAULT)
    counts = detection_quality.scenario_counts(pl.from_arrow(detect.detect(points, config)), truth, [points])
    table = {row["object_class"]: row for row in detection_quality.class_table(counts).iter_rows(named=True)}
    assert sum(table[name]["reported_as_vehicle"] for name in furniture) == 0, table
    assert table["car"]["recall"] >= 0.8, table["car"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_testing_a_vehicles_envelope_first_gives_the_same_returns(seed):
    """The caster skips a vehicle's parts when the ray misses its envelope: same points as testing
    every part (a busy random street, two poses)."""
    rng = np.random.default_rng(seed)
    ground = heightmap_from_function(-80.0, -80.0, 801, 801, 0.2, lambda x, y: 0.02 * x,
                                     lambda x, y: np.zeros_like(x, dtype=np.uint8))
    n = 60
    classes = rng.integers(len(VEHICLE_CLASSES), size=n)
    sizes = np.array([draw_size(VEHICLE_CLASSES[c], rng) for c in classes])
    envelopes = np.column_stack([rng.uniform(-60, 60, n), rng.uniform(-60, 60, n), np.zeros(n), sizes,
                                 rng.uniform(-math.pi, math.pi, n)])
    envelopes[:, 2] = 0.02 * envelopes[:, 0]
    parts, materials, owner = vehicle_parts(envelopes, classes)
    walls = np.array([[0.0, 70.0, 0.0, 100.0, 0.3, 3.0, 0.0]])
    boxes = np.vstack([walls, parts])
    box_material = np.concatenate([[Material.CONCRETE], materials]).astype(np.uint8)
    cylinders = np.array([[5.0, 5.0, 0.1, 0.2, 5.0]])
    plain = Scene(ground, boxes, box_material, cylinders, np.array([Material.METAL], np.uint8))
    grouped = Scene(ground, boxes, box_material, cylinders, np.array([Material.METAL], np.uint8),
                    np.concatenate([[-1], owner]), envelopes)
    for x in (0.0, 20.0):
        pose = _sensor_at(0.6)
        pose[0, 3] = x
        a = cast_sweep(plain, pose, VLP16_HIRES, np.random.default_rng(seed))
        b = cast_sweep(grouped, pose, VLP16_HIRES, np.random.default_rng(seed))
        assert len(a) > 1000 and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("kind,seed", [("fmtc", 0), ("urban", 1), ("highway", 2)])
def test_a_ground_window_built_from_the_previous_one_equals_a_fresh_one(kind, seed):
    network = build_network(kind, np.random.default_rng(seed))
    rng = np.random.default_rng(seed)
    cx, cy = (float(c) for c in next(iter(network.routes.values())).path.xy[0])
    window = network.ground_window(cx, cy)
    # shifts as the simulator makes them (about 30 m along the road), diagonal, backwards, none,
    # less than a cell, and one with no overlap at all
    for dx, dy in [(31.3, 2.2), (-17.9, 24.4), (0.0, 0.0), (0.2, -0.1), (-45.0, -33.3), (400.0, 0.0)]:
        cx, cy = cx + dx + rng.normal(0, 0.01), cy + dy
        reused = network.ground_window(cx, cy, previous=window)
        fresh = network.ground_window(cx, cy)
        assert (reused.x0, reused.y0) == (fresh.x0, fresh.y0)
        np.testing.assert_array_equal(reused.height_m, fresh.height_m)
        np.testing.assert_array_equal(reused.material, fresh.material)
        window = reused
