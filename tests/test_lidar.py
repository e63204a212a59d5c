"""VLP-16 Hi-Res ray caster: geometry against analytic answers, occlusion, noise, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from r3_ops.sim.lidar import (
    DEFAULT_RIG, POINT_DTYPE, LidarConfig, SweepMotion, VLP16_HIRES, cast_sweep, ego_body_box,
)
from r3_ops.sim.scene import (
    MATERIAL, REFLECTIVITY, Scene, empty_boxes, empty_cylinders, heightmap_from_function,
)
from support.bench import bench_module

SENSOR_HEIGHT_M = 0.6
NOISE_FREE = LidarConfig(range_noise_m=0.0, range_quantum_m=1e-6, dropout=0.0)


def _bench_module():
    return bench_module("lidar")


def _scene(height_fn=None, material_fn=None, boxes=None, box_material=None, cylinders=None,
           cylinder_material=None, resolution_m=0.2, half_size_m=110.0) -> Scene:
    n = int(round(2 * half_size_m / resolution_m)) + 1
    ground = heightmap_from_function(
        -half_size_m, -half_size_m, n, n, resolution_m,
        height_fn or (lambda x, y: np.zeros_like(x)),
        material_fn or (lambda x, y: np.full(x.shape, MATERIAL["asphalt"])),
    )
    boxes = empty_boxes() if boxes is None else np.asarray(boxes, dtype=np.float64)
    cylinders = empty_cylinders() if cylinders is None else np.asarray(cylinders, dtype=np.float64)
    box_material = np.full(len(boxes), MATERIAL["vehicle"], np.uint8) if box_material is None else box_material
    if cylinder_material is None:
        cylinder_material = np.full(len(cylinders), MATERIAL["metal"], np.uint8)
    return Scene(ground, boxes, np.asarray(box_material, np.uint8), cylinders,
                 np.asarray(cylinder_material, np.uint8))


def _pose(x=0.0, y=0.0, z=SENSOR_HEIGHT_M, yaw=0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:3, 3] = (x, y, z)
    return pose


def _to_frame(points: np.ndarray, frame_from_sensor: np.ndarray) -> np.ndarray:
    xyz1 = np.column_stack([points["x"], points["y"], points["z"], np.ones(len(points))]).astype(np.float64)
    return (xyz1 @ frame_from_sensor.T)[:, :3]


def _range(points: np.ndarray) -> np.ndarray:
    return np.sqrt(points["x"].astype(np.float64) ** 2 + points["y"] ** 2 + points["z"] ** 2)


@pytest.fixture(scope="module")
def flat_sweep() -> np.ndarray:
    return cast_sweep(_scene(), _pose(), VLP16_HIRES, np.random.default_rng(1))


def test_sweep_has_point_dtype_in_sensor_frame(flat_sweep):
    assert flat_sweep.dtype == POINT_DTYPE
    assert np.all(flat_sweep["ring"] < len(VLP16_HIRES.elevations_deg))


def test_flat_ground_returns_at_analytic_range_for_each_elevation(flat_sweep):
    ranges = _range(flat_sweep)
    for ring, elevation_deg in enumerate(VLP16_HIRES.elevations_deg):
        on_ring = flat_sweep["ring"] == ring
        if elevation_deg >= 0:
            assert not on_ring.any(), f"ring {ring} (+{elevation_deg} deg) must not hit flat ground below"
            continue
        expected_m = SENSOR_HEIGHT_M / np.sin(np.radians(-elevation_deg))
        assert on_ring.sum() >= VLP16_HIRES.azimuth_steps * (1 - 4 * VLP16_HIRES.dropout)
        assert abs(ranges[on_ring].mean() - expected_m) < 0.002, (ring, ranges[on_ring].mean(), expected_m)
        noise_m = ranges[on_ring].std()
        assert 0.8 * VLP16_HIRES.range_noise_m < noise_m < 1.2 * VLP16_HIRES.range_noise_m, (ring, noise_m)
        # every return lies on the ground plane (noise is along the ray, so z scales with the range)
        z_world = flat_sweep["z"][on_ring] + SENSOR_HEIGHT_M
        assert np.all(np.abs(z_world) < 5 * VLP16_HIRES.range_noise_m * np.sin(np.radians(-elevation_deg)) + 1e-4)


def test_ranges_are_quantised_to_two_millimetres(flat_sweep):
    quanta = _range(flat_sweep) / VLP16_HIRES.range_quantum_m
    assert np.all(np.abs(quanta - np.round(quanta)) < 0.01)


def test_box_and_pole_returns_lie_on_their_surfaces_within_noise():
    box = (12.0, 3.0, 0.0, 4.5, 1.8, 1.5, 0.4)
    pole = (-8.0, -4.0, 0.0, 0.15, 5.0)
    scene = _scene(boxes=[box], cylinders=[pole])
    points = _to_frame(cast_sweep(scene, _pose(), VLP16_HIRES, np.random.default_rng(2)), _pose())
    above_ground = points[:, 2] > 0.1
    cx, cy, zb, length, width, height, yaw = box
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = points[:, 0] - cx, points[:, 1] - cy
    local = np.column_stack([c * dx + s * dy, -s * dx + c * dy, points[:, 2] - (zb + height / 2)])
    half = np.array([length, width, height]) / 2
    outside = np.maximum(np.abs(local) - half, 0.0)
    box_distance = np.where(np.all(np.abs(local) <= half, axis=1), -np.min(half - np.abs(local), axis=1),
                            np.linalg.norm(outside, axis=1))
    near_box = np.hypot(dx, dy) < 4.0
    on_box = above_ground & near_box
    assert on_box.sum() > 300
    assert np.all(np.abs(box_distance[on_box]) < 5 * VLP16_HIRES.range_noise_m)
    radial = np.hypot(points[:, 0] - pole[0], points[:, 1] - pole[1])
    on_pole = above_ground & (radial < 1.0)
    assert on_pole.sum() > 30
    assert np.all(np.abs(radial[on_pole] - pole[3]) < 5 * VLP16_HIRES.range_noise_m)
    # nothing else stands above the flat ground
    assert np.all(on_box | on_pole | ~above_ground)


def test_points_per_sweep_at_most_28800_and_about_half_return_on_open_flat_road(flat_sweep):
    assert VLP16_HIRES.rays_per_sweep == 28_800
    assert len(flat_sweep) <= VLP16_HIRES.rays_per_sweep
    fraction = len(flat_sweep) / VLP16_HIRES.rays_per_sweep
    downward = sum(e < 0 for e in VLP16_HIRES.elevations_deg) / len(VLP16_HIRES.elevations_deg)
    assert downward * (1 - 3 * VLP16_HIRES.dropout) < fraction <= downward
    assert 0.45 < fraction <= 0.5


def test_every_point_within_max_range_of_the_sensor():
    # a ring of walls straddling the 100 m limit, on a 3 % slope that rises to meet the upper lasers
    angles = np.radians(np.arange(0.0, 360.0, 10.0))
    walls = [(100.0 * np.cos(a), 100.0 * np.sin(a), -5.0, 1.0, 20.0, 30.0, a) for a in angles]
    scene = _scene(height_fn=lambda x, y: 0.03 * x, boxes=walls, half_size_m=120.0)
    points = cast_sweep(scene, _pose(), VLP16_HIRES, np.random.default_rng(3))
    ranges = _range(points)
    assert len(points) <= VLP16_HIRES.rays_per_sweep
    assert ranges.max() <= VLP16_HIRES.max_range_m + 1e-4
    assert ranges.min() >= VLP16_HIRES.min_range_m
    assert np.sum(ranges > 99.0) > 100  # the walls at 99.5 m are seen, so the bound is exercised


@pytest.fixture(scope="module")
def crowned_road_rig():
    bench = _bench_module()
    ground_scene = _scene(height_fn=bench.demo_height, material_fn=bench.demo_material, half_size_m=60.0)
    yaw = 0.7
    world_from_base = _pose(5.0, 1.5, 0.0, yaw)
    world_from_base[2, 3] = float(ground_scene.ground.height_at(np.array([5.0]), np.array([1.5]))[0])
    return ground_scene, world_from_base


def test_no_return_comes_from_inside_the_ego_body(crowned_road_rig):
    scene, world_from_base = crowned_road_rig
    occluder = ego_body_box(world_from_base, DEFAULT_RIG)
    x0, x1, y0, y1, z0, z1 = DEFAULT_RIG.body
    for name, mount in DEFAULT_RIG.mounts.items():
        points = cast_sweep(scene, world_from_base @ mount, VLP16_HIRES, np.random.default_rng(4), occluder)
        base = _to_frame(points, mount)
        inside = ((base[:, 0] > x0) & (base[:, 0] < x1) & (base[:, 1] > y0) & (base[:, 1] < y1)
                  & (base[:, 2] > z0) & (base[:, 2] < z1))
        assert not inside.any(), f"{name}: {inside.sum()} returns inside the ego body"
        assert 0.2 * VLP16_HIRES.rays_per_sweep < len(points) <= VLP16_HIRES.rays_per_sweep


def _largest_azimuth_gap(points: np.ndarray) -> tuple[float, float]:
    """Largest gap (deg) between consecutive azimuths of the -10 deg ring, and its middle (deg)."""
    ring = points[points["ring"] == int(np.argmin(VLP16_HIRES.elevations_deg))]
    azimuth = np.sort(np.degrees(np.arctan2(ring["y"], ring["x"])))
    gaps = np.diff(np.concatenate([azimuth, azimuth[:1] + 360.0]))
    k = int(np.argmax(gaps))
    return float(gaps[k]), float((azimuth[k] + gaps[k] / 2 + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("name, min_gap_deg", [("front_left", 60.0), ("front_right", 60.0), ("rear", 150.0)])
def test_ego_body_occludes_a_sector_facing_the_body(crowned_road_rig, name, min_gap_deg):
    scene, world_from_base = crowned_road_rig
    pose = world_from_base @ DEFAULT_RIG.mounts[name]
    free = cast_sweep(scene, pose, VLP16_HIRES, np.random.default_rng(5))
    occluded = cast_sweep(scene, pose, VLP16_HIRES, np.random.default_rng(5), ego_body_box(world_from_base, DEFAULT_RIG))
    assert _largest_azimuth_gap(free)[0] < 2.0
    gap_deg, middle_deg = _largest_azimuth_gap(occluded)
    assert gap_deg > min_gap_deg
    x0, x1, y0, y1, z0, z1 = DEFAULT_RIG.body
    body_centre = np.linalg.inv(DEFAULT_RIG.mounts[name]) @ np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.5, 1.0])
    towards_body_deg = np.degrees(np.arctan2(body_centre[1], body_centre[0]))
    assert abs((middle_deg - towards_body_deg + 180.0) % 360.0 - 180.0) < gap_deg / 2


def test_curb_step_shows_as_a_jump_in_ring_radius():
    curb_y_m, curb_m = 4.0, 0.15
    scene = _scene(height_fn=lambda x, y: np.where(y > curb_y_m + 0.05, curb_m, 0.0), resolution_m=0.1,
                   half_size_m=60.0)
    sweep = cast_sweep(scene, _pose(), VLP16_HIRES, np.random.default_rng(6))
    points = _to_frame(sweep, _pose())
    radius = np.hypot(points[:, 0], points[:, 1])
    ring = int(np.argmin(np.abs(np.asarray(VLP16_HIRES.elevations_deg) + 6.0)))  # the -6 deg laser
    tangent = np.tan(np.radians(-VLP16_HIRES.elevations_deg[ring]))
    on_ring = sweep["ring"] == ring
    road = on_ring & (points[:, 1] < curb_y_m - 0.1)
    sidewalk = on_ring & (points[:, 1] > curb_y_m + 0.15)
    assert road.sum() > 1000 and sidewalk.sum() > 100
    assert np.all(np.abs(radius[road] - SENSOR_HEIGHT_M / tangent) < 0.1)
    assert np.all(np.abs(radius[sidewalk] - (SENSOR_HEIGHT_M - curb_m) / tangent) < 0.1)
    assert np.all(np.abs(points[sidewalk, 2] - curb_m) < 0.02)
    # steeper lasers hit the curb's face: returns between road and sidewalk height at the curb line
    face = (np.abs(points[:, 1] - (curb_y_m + 0.05)) < 0.1) & (points[:, 2] > 0.03) & (points[:, 2] < curb_m - 0.03)
    assert face.sum() > 20


def test_same_seed_gives_identical_sweep_and_another_seed_differs(crowned_road_rig):
    scene, world_from_base = crowned_road_rig
    pose = world_from_base @ DEFAULT_RIG.mounts["front_left"]
    occluder = ego_body_box(world_from_base, DEFAULT_RIG)
    first = cast_sweep(scene, pose, VLP16_HIRES, np.random.default_rng(7), occluder)
    again = cast_sweep(scene, pose, VLP16_HIRES, np.random.default_rng(7), occluder)
    other = cast_sweep(scene, pose, VLP16_HIRES, np.random.default_rng(8), occluder)
    assert first.tobytes() == again.tobytes()
    assert first.tobytes() != other.tobytes()
    common = min(len(first), len(other))
    assert np.mean(first["x"][:common] != other["x"][:common]) > 0.5


def test_intensity_depends_on_material_and_incidence():
    paint, asphalt = MATERIAL["lane_paint"], MATERIAL["asphalt"]
    scene = _scene(material_fn=lambda x, y: np.where(x > 0, paint, asphalt))
    points = cast_sweep(scene, _pose(), NOISE_FREE, np.random.default_rng(9))
    world_x = points["x"]
    ambient = NOISE_FREE.intensity_ambient
    for ring in (0, 14):  # the steepest (-10 deg) and the most grazing (-0.67 deg) laser
        sin_e = np.sin(np.radians(-NOISE_FREE.elevations_deg[ring]))
        for material, side in ((paint, world_x > 0.5), (asphalt, world_x < -0.5)):
            selected = (points["ring"] == ring) & side
            expected = 255.0 * REFLECTIVITY[material] * (ambient + (1 - ambient) * sin_e)
            assert selected.sum() > 500
            # 8-bit calibrated reflectivity, as the VLP-16 reports it: the nearest integer
            np.testing.assert_allclose(points["intensity"][selected], expected, atol=0.5 + 1e-3)
    assert np.array_equal(points["intensity"], np.round(points["intensity"]))
    assert points["intensity"].min() >= 0 and points["intensity"].max() <= 255
    steep, grazing = points["ring"] == 0, points["ring"] == 14
    for side in (world_x > 0.5, world_x < -0.5):
        assert points["intensity"][steep & side].min() > points["intensity"][grazing & side].max()
    assert points["intensity"][steep & (world_x > 0.5)].min() > points["intensity"][steep & (world_x < -0.5)].max()
    # a box face seen head-on is brighter than the same face seen obliquely
    facing = _scene(boxes=[(10.0, 0.0, 0.0, 1.0, 4.0, 2.0, 0.0), (-10.0, 0.0, 0.0, 1.0, 4.0, 2.0, np.radians(60))])
    box_points = cast_sweep(facing, _pose(), NOISE_FREE, np.random.default_rng(9))
    elevated = box_points["z"] > 0.0
    head_on = box_points["intensity"][elevated & (box_points["x"] > 0)]
    oblique = box_points["intensity"][elevated & (box_points["x"] < 0)]
    assert head_on.size > 50 and oblique.size > 50
    assert np.median(head_on) > 1.3 * np.median(oblique)


def test_time_is_seconds_since_sweep_start_from_azimuth(flat_sweep):
    time_s = flat_sweep["time"].astype(np.float64)
    assert time_s.min() >= 0.0 and time_s.max() < 1.0 / VLP16_HIRES.rate_hz
    assert np.all(np.diff(time_s) > 0)
    azimuth = np.arctan2(flat_sweep["y"], flat_sweep["x"]).astype(np.float64)
    expected = np.radians(VLP16_HIRES.start_azimuth_deg) - 2 * np.pi * VLP16_HIRES.rate_hz * time_s
    error = (azimuth - expected + np.pi) % (2 * np.pi) - np.pi
    assert np.all(np.abs(error) < 1e-4)


def test_caster_agrees_with_pure_numpy_reference_on_a_cluttered_scene():
    bench = _bench_module()
    scene, world_from_base = bench.demo_scene()
    pose = world_from_base @ DEFAULT_RIG.mounts["front_right"]
    occluder = ego_body_box(world_from_base, DEFAULT_RIG)
    config = LidarConfig(range_noise_m=0.0, range_quantum_m=1e-6, dropout=0.0, azimuth_steps=450)  # 0.8 deg
    ours = bench.numba_ranges(cast_sweep(scene, pose, config, np.random.default_rng(0), occluder), config)
    reference = bench.reference_ranges(scene, pose, config, occluder)
    assert np.mean(np.isfinite(ours) == np.isfinite(reference)) > 0.999
    both = np.isfinite(ours) & np.isfinite(reference)
    assert both.sum() > 0.4 * config.rays_per_sweep
    assert np.mean(np.abs(ours[both] - reference[both]) < 0.01) > 0.999


def _moving_street(speed_mps: float) -> Scene:
    """A street at rest but for two cars driving past at ``speed_mps`` (opposite ways) and a walker."""
    boxes = np.array([(15.0, 4.0, 0.0, 4.5, 1.8, 1.5, 0.0), (-10.0, -4.0, 0.0, 4.5, 1.8, 1.5, np.pi),
                      (0.0, 12.0, 0.0, 60.0, 0.5, 3.0, 0.0), (30.0, -8.0, 0.0, 2.0, 2.0, 2.0, 0.3)])
    base = _scene(boxes=boxes, cylinders=[(5.0, -6.0, 0.0, 0.25, 1.75), (-20.0, 6.0, 0.0, 0.15, 3.0)])
    return Scene(base.ground, base.boxes, base.box_material, base.cylinders, base.cylinder_material,
                 box_velocity=np.array([(speed_mps, 0.0), (-speed_mps, 0.0), (0.0, 0.0), (0.0, 0.0)]),
                 cylinder_velocity=np.array([(0.0, 1.4), (0.0, 0.0)]))


def _world_at_firing(points: np.ndarray, pose: np.ndarray, motion: SweepMotion) -> np.ndarray:
    """Sensor-frame points moved into the world with the sensor pose at each point's firing time."""
    tau = points["time"].astype(np.float64) - motion.reference_s
    local = np.column_stack([points["x"], points["y"], points["z"]]).astype(np.float64) @ pose[:3, :3].T
    c, s = np.cos(motion.yaw_rate_rps * tau), np.sin(motion.yaw_rate_rps * tau)
    world = np.column_stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]])
    return world + pose[:3, 3] + np.outer(tau, motion.velocity_mps)


@pytest.mark.parametrize("speed_mps", [0.0, 25.0])
def test_returns_of_moving_boxes_lie_on_them_where_they_were_at_each_firing_time(speed_mps):
    scene = _moving_street(speed_mps)
    motion = SweepMotion((25.0, 0.0, 0.0), 0.4, 0.05)  # the sensor at 90 km/h, turning
    pose = _pose()
    points = cast_sweep(scene, pose, NOISE_FREE, np.random.default_rng(3), motion=motion)
    world = _world_at_firing(points, pose, motion)
    tau = points["time"].astype(np.float64) - motion.reference_s
    for k in (0, 1):  # the cars: each return on the box moved to its firing time
        box = scene.boxes[k]
        cx = box[0] + scene.box_velocity[k, 0] * tau
        local_x = (world[:, 0] - cx) * np.cos(box[6]) + (world[:, 1] - box[1]) * np.sin(box[6])
        local_y = -(world[:, 0] - cx) * np.sin(box[6]) + (world[:, 1] - box[1]) * np.cos(box[6])
        near = (np.abs(local_x) < box[3] / 2 + 0.3) & (np.abs(local_y) < box[4] / 2 + 0.3) & (world[:, 2] > 0.1)
        assert near.sum() > 100
        outside = np.maximum(np.abs(local_x[near]) - box[3] / 2, np.abs(local_y[near]) - box[4] / 2)
        assert np.all(outside < 0.01), outside.max()  # on the surface (top or sides), not smeared
    # the wall at rest: returns at y = 11.75 m (its face) within the range quantum
    wall = (np.abs(world[:, 1] - 11.75) < 0.3) & (world[:, 2] > 0.1) & (np.abs(world[:, 0]) < 25)
    assert wall.sum() > 200
    assert np.all(np.abs(world[wall, 1] - 11.75) < 0.01)


def test_culling_is_conservative_for_moving_sensor_and_objects():
    """With motion the cull's widened intervals lose nothing: the sweep equals the one cast with a
    single culling bin (every object tested by every ray)."""
    scene = _moving_street(30.0)
    for motion in (SweepMotion((30.0, -5.0, 0.2), -0.6, 0.0), SweepMotion((-20.0, 3.0, 0.0), 0.5, 0.1)):
        fine = cast_sweep(scene, _pose(yaw=0.7), NOISE_FREE, np.random.default_rng(4), motion=motion)
        one_bin = LidarConfig(range_noise_m=0.0, range_quantum_m=1e-6, dropout=0.0, azimuth_bins=1)
        everything = cast_sweep(scene, _pose(yaw=0.7), one_bin, np.random.default_rng(4), motion=motion)
        assert len(fine) > 10_000
        np.testing.assert_array_equal(fine, everything)


def test_ego_body_box_encloses_the_pitched_body_and_keeps_sensors_outside():
    pitch = np.radians(6.0)
    world_from_base = np.eye(4)
    world_from_base[:3, :3] = [[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]]
    world_from_base[:3, 3] = (3.0, -2.0, 1.0)
    box = ego_body_box(world_from_base, DEFAULT_RIG)[0]
    x0, x1, y0, y1, z0, z1 = DEFAULT_RIG.body
    corners = np.array([[x, y, z, 1.0] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)]) @ world_from_base.T
    assert box[2] <= corners[:, 2].min() + 1e-9 and box[2] + box[5] >= corners[:, 2].max() - 1e-9
    assert box[3] == pytest.approx(x1 - x0) and box[4] == pytest.approx(y1 - y0)
    for name, mount in DEFAULT_RIG.mounts.items():
        sensor = (world_from_base @ mount)[:3, 3]
        c, s = np.cos(box[6]), np.sin(box[6])
        dx, dy = sensor[0] - box[0], sensor[1] - box[1]
        local = (c * dx + s * dy, -s * dx + c * dy)
        assert abs(local[0]) > box[3] / 2 or abs(local[1]) > box[4] / 2, name


def test_cast_sweep_rejects_a_malformed_pose_and_occluders():
    scene = _scene(half_size_m=10.0)
    with pytest.raises(ValueError, match="world_from_sensor"):
        cast_sweep(scene, np.eye(3), VLP16_HIRES, np.random.default_rng(0))
    with pytest.raises(ValueError, match="occluders"):
        cast_sweep(scene, _pose(), VLP16_HIRES, np.random.default_rng(0), np.zeros((1, 5)))


def test_scene_velocities_of_the_wrong_shape_or_not_finite_are_refused():
    base = _moving_street(10.0)
    with pytest.raises(ValueError, match="box_velocity"):
        Scene(base.ground, base.boxes, base.box_material, base.cylinders, base.cylinder_material,
              box_velocity=np.zeros((len(base.boxes) + 1, 2)))
    broken = Scene(base.ground, base.boxes, base.box_material, base.cylinders, base.cylinder_material,
                   cylinder_velocity=np.full((len(base.cylinders), 2), np.nan))
    with pytest.raises(ValueError, match="cylinder_velocity"):
        cast_sweep(broken, _pose(), VLP16_HIRES, np.random.default_rng(0))


def _bilinear(height: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    i = np.minimum(np.floor(u).astype(int), height.shape[1] - 2)
    j = np.minimum(np.floor(v).astype(int), height.shape[0] - 2)
    fu, fv = u - i, v - j
    h = height.astype(np.float64)
    return ((1 - fu) * (1 - fv) * h[j, i] + fu * (1 - fv) * h[j, i + 1] + (1 - fu) * fv * h[j + 1, i]
            + fu * fv * h[j + 1, i + 1])


@pytest.mark.parametrize("cells", [1, 4, 32])
def test_tile_planes_bound_the_bilinear_ground_from_above_and_are_tight_on_a_grade(cells):
    from r3_ops.sim.lidar import _tile_planes

    rng = np.random.default_rng(cells)
    ny, nx = 47, 70  # not multiples of the tile size: the last tiles are partial
    v, u = np.mgrid[0:ny, 0:nx].astype(np.float64)
    grade = 0.03 * u - 0.05 * v
    rough = grade + 0.4 * np.sin(0.3 * u) * np.cos(0.2 * v) + np.where(u > 33, 0.15, 0.0) \
        + rng.normal(0, 0.02, (ny, nx))
    for height, tight in ((grade.astype(np.float32), True), (rough.astype(np.float32), False)):
        planes = _tile_planes(height, cells)
        assert planes.shape == ((ny - 2) // cells + 1, (nx - 2) // cells + 1, 3)
        pu, pv = rng.uniform(0, nx - 1, 20_000), rng.uniform(0, ny - 1, 20_000)
        ti = np.minimum(np.floor(pu).astype(int), nx - 2) // cells
        tj = np.minimum(np.floor(pv).astype(int), ny - 2) // cells
        c0, cu, cv = planes[tj, ti, 0], planes[tj, ti, 1], planes[tj, ti, 2]
        gap = c0 + cu * pu + cv * pv - _bilinear(height, pu, pv)
        assert gap.min() >= 0.0  # an upper bound everywhere, between the corners too
        if tight:  # a tile's maximum height would sit up to 0.08 * cells m above a grade
            assert gap.max() < 1e-4


def test_caster_agrees_with_pure_numpy_reference_on_hills_that_rise_above_the_sensor():
    bench = _bench_module()

    def hills(x, y):  # a 6 % climb ahead, cross slope, undulation and a 0.3 m step: upward rays hit too
        return (0.06 * np.maximum(x, 0.0) - 0.03 * y + 0.5 * np.sin(0.15 * x) * np.cos(0.1 * y)
                + np.where(y < -9.0, 0.3, 0.0))

    boxes = [(20.0, 3.0, float(hills(np.array(20.0), np.array(3.0))), 4.5, 1.8, 1.5, 0.2)]
    scene = _scene(height_fn=hills, boxes=boxes, resolution_m=0.5, half_size_m=72.0)
    config = LidarConfig(range_noise_m=0.0, range_quantum_m=1e-6, dropout=0.0, azimuth_steps=450)
    pose = _pose(z=float(hills(np.array(0.0), np.array(0.0))) + 1.9)
    ours = bench.numba_ranges(cast_sweep(scene, pose, config, np.random.default_rng(0)), config)
    reference = bench.reference_ranges(scene, pose, config, step_m=0.05)
    assert np.mean(np.isfinite(ours) == np.isfinite(reference)) > 0.999
    both = np.isfinite(ours) & np.isfinite(reference)
    upward = (np.asarray(config.elevations_deg) > 0)[np.arange(config.rays_per_sweep) % len(config.elevations_deg)]
    assert (both & upward).sum() > 100  # rays above the horizon that meet the climb
    assert np.mean(np.abs(ours[both] - reference[both]) < 0.01) > 0.999


@pytest.mark.parametrize("seed", [0, 5, 9])
def test_an_occluders_azimuth_bins_hold_every_point_of_it_seen_from_the_sensor(seed):
    from r3_ops.sim.lidar import _azimuth_bin, _occluders_in_sensor

    rng = np.random.default_rng(seed)
    n_bins = VLP16_HIRES.azimuth_bins
    # boxes beside the sensor (as the ego body is: a few cm away), across the +-pi seam, and far
    boxes = np.array([(-1.55, 0.0, -0.6, 3.0, 1.8, 1.5, 0.0), (rng.uniform(-8, -3), rng.uniform(-0.5, 0.5), -0.5,
                      2.0, 1.0, 1.0, rng.uniform(-1, 1)), (20.0, 20.0, 0.0, 4.0, 2.0, 1.5, rng.uniform(-3, 3)),
                      (0.3, 0.0, -2.0, 1.0, 1.0, 1.0, 0.0)])  # the last under the sensor: every bin
    sensor_from_world = np.linalg.inv(_pose(z=0.3, yaw=rng.uniform(-np.pi, np.pi)))
    _, _, _, bins = _occluders_in_sensor(boxes, sensor_from_world, n_bins)
    for k, (cx, cy, zb, length, width, height, yaw) in enumerate(boxes):
        local = rng.uniform(-0.5, 0.5, (20_000, 3)) * [length, width, height]
        c, s = np.cos(yaw), np.sin(yaw)
        world = np.column_stack([cx + c * local[:, 0] - s * local[:, 1], cy + s * local[:, 0] + c * local[:, 1],
                                 zb + 0.5 * height + local[:, 2], np.ones(len(local))])
        sensor = world @ sensor_from_world.T
        seen = np.unique(_azimuth_bin(np.arctan2(sensor[:, 1], sensor[:, 0]), n_bins))
        assert bins[k, seen].all()
        assert bins[k].sum() <= len(seen) + 4 or k == 3  # tight: the span and a bin each side
    assert bins[3].all()
