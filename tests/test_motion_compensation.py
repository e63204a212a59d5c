"""Issue 12: the sweeps of one frame are motion-compensated to the frame time with the INS.

A hand-built log: the ego drives an arc at 25 m/s (90 km/h) and 0.3 rad/s past a static wall;
each sensor's points are the wall seen from the ego's pose at each point's firing time.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from r3_ops.logformat.contract import LIDAR_TOPICS, POINT_DTYPE, SENSOR_FRAMES, SENSORS, TOPICS
from r3_ops.logformat.writer import LogWriter, point_cloud2
from r3_ops.sources.ingest import IngestConfig, read_log

T0 = 1_700_000_000_000_000_000  # ns
SPEED = 25.0          # m/s: 90 km/h, the speed
YAW_RATE = 0.3        # rad/s: a gentle curve, so the rotation part of the model is exercised too
YAW0 = 0.4            # rad ccw from east at T0
PHASE_NS = {"front_left": 0, "front_right": 20_000_000, "rear": 40_000_000}  # as the simulator
FRAMES = 3
EXTRINSICS = {name: np.array([[math.cos(a), -math.sin(a), 0, x], [math.sin(a), math.cos(a), 0, y],
                              [0, 0, 1, 0.6], [0, 0, 0, 1.0]])
              for name, a, x, y in (("front_left", 0.8, 3.7, 0.9), ("front_right", -0.8, 3.7, -0.9),
                                    ("rear", math.pi, -0.9, 0.0))}
SUMMARY = {"data_name": "expert_scenario_001", "data_type": "expert", "n_frames": FRAMES,
           "location": {"highway": True, "urban": False, "FMTC": False}}


def ego_pose(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World x, y (m) and yaw (rad ccw from east) of base_link: the exact arc."""
    yaw = YAW0 + YAW_RATE * t_s
    radius = SPEED / YAW_RATE
    return radius * (np.sin(yaw) - math.sin(YAW0)), -radius * (np.cos(yaw) - math.cos(YAW0)), yaw


def wall(n: int, rng: np.random.Generator) -> np.ndarray:
    """World points of a static wall 2 m thick 15-35 m ahead-left of the start (all sensors
    "see" all of it: visibility does not matter here)."""
    s = rng.uniform(0, 20, n)
    c, sn = math.cos(YAW0), math.sin(YAW0)
    return np.stack([(15 + s) * c - 8 * sn + rng.uniform(0, 2, n) * c,
                     (15 + s) * sn + 8 * c + rng.uniform(0, 2, n) * sn, rng.uniform(0, 2, n)], 1)


def to_base_link(world: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    x, y, yaw = ego_pose(t_s)
    dx, dy = world[:, 0] - x, world[:, 1] - y
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * dx + s * dy, -s * dx + c * dy, world[:, 2]], 1)


def sensor_points(world: np.ndarray, sensor: str, stamp_ns: int, time_s: np.ndarray) -> np.ndarray:
    """The wall as ``sensor`` records it: each point from the pose at its capture time."""
    base = to_base_link(world, (stamp_ns - T0) / 1e9 + time_s)
    m = np.linalg.inv(EXTRINSICS[sensor])
    local = base @ m[:3, :3].T + m[:3, 3]
    points = np.zeros(len(world), POINT_DTYPE)
    for i, c in enumerate("xyz"):
        points[c] = local[:, i]
    points["time"] = time_s
    return points


def write(path: Path, world: np.ndarray, rng: np.random.Generator, with_time: bool = True) -> None:
    with LogWriter(path, SUMMARY) as log:
        log.tf_static(T0 - 100_000_000, EXTRINSICS)
        events = [(T0 + k * 20_000_000, "ins", None) for k in range(-5, 5 * FRAMES + 15)]
        events += [(T0 + k * 100_000_000 + PHASE_NS[s], "cloud", s) for s in SENSORS
                   for k in range(FRAMES)]
        for stamp, kind, sensor in sorted(events, key=lambda e: (e[0], e[1])):
            if kind == "ins":
                t = (stamp - T0) / 1e9
                _, _, yaw = ego_pose(np.array(t))
                log.fix(stamp, 37.0, 127.0, 30.0)
                log.imu(stamp, (math.pi / 2 - float(yaw)) % (2 * math.pi), YAW_RATE, 0.0,
                        SPEED * YAW_RATE)
                log.odom(stamp, SPEED, 0.0, YAW_RATE)
                continue
            time_s = np.sort(rng.uniform(0, 0.1, len(world))) if with_time else np.zeros(len(world))
            points = sensor_points(world, sensor, stamp, time_s)
            if with_time:
                log.point_cloud(sensor, stamp, points)
            else:  # a cloud without a time field: the sweep's stamp is every point's time
                fields = points[["x", "y", "z", "intensity", "ring"]]
                message = point_cloud2(np.ascontiguousarray(fields), stamp, SENSOR_FRAMES[sensor])
                log.write_ros2(LIDAR_TOPICS[sensor], TOPICS[LIDAR_TOPICS[sensor]], message, stamp)


@pytest.fixture(scope="module")
def wall_log(tmp_path_factory) -> tuple[Path, np.ndarray]:
    rng = np.random.default_rng(12)
    world = wall(400, rng)
    path = tmp_path_factory.mktemp("mc") / "wall.mcap"
    write(path, world, rng)
    return path, world


def frame_errors(path: Path, world: np.ndarray, config: IngestConfig) -> tuple[np.ndarray, dict]:
    """Per frame and sensor: each point's distance (m, in the plane) from where the wall is in
    base_link at the frame time (points keep their order within a sweep)."""
    points, _, _, stats = read_log(path, config)
    errors = np.zeros((FRAMES, len(SENSORS)))
    for frame in range(1, FRAMES + 1):
        truth = to_base_link(world, np.array((frame - 1) * 0.1))
        for index in range(len(SENSORS)):
            mask = (points["frame"].to_numpy() == frame) & (points["sensor"].to_numpy() == index)
            xy = np.stack([points[c].to_numpy()[mask] for c in "xy"], 1)
            assert len(xy) == len(world)
            errors[frame - 1, index] = np.hypot(*(xy - truth[:, :2]).T).max()
    return errors, stats


def test_compensated_sweeps_of_all_three_sensors_coincide_with_the_static_wall(wall_log):
    path, world = wall_log
    errors, stats = frame_errors(path, world, IngestConfig())
    assert errors.max() < 0.01  # m; float32 coordinates and the 1 ms integration grid
    assert stats["compensated_points"] == FRAMES * len(SENSORS) * len(world)
    assert stats["sweeps_without_point_time"] == 0


def test_without_compensation_the_wall_smears_by_the_distance_driven(wall_log):
    path, world = wall_log
    errors, stats = frame_errors(path, world, IngestConfig(motion_compensation=False))
    # the last points of the rear sweep are 40 + 100 ms late: 3.5 m driven (and 0.04 rad turned)
    assert 0.9 * SPEED * 0.14 < errors[:, 2].max() < 1.6 * SPEED * 0.14
    assert errors[:, 0].max() > 0.9 * SPEED * 0.1
    assert stats["compensated_points"] == 0


def test_a_cloud_without_time_field_is_compensated_per_sweep_and_counted(tmp_path):
    rng = np.random.default_rng(3)
    world = wall(200, rng)
    path = tmp_path / "no_time.mcap"
    write(path, world, rng, with_time=False)
    errors, stats = frame_errors(path, world, IngestConfig())
    assert errors.max() < 0.01  # every point was captured at its sweep's stamp
    assert stats["sweeps_without_point_time"] == FRAMES * len(SENSORS)
    raw, _ = frame_errors(path, world, IngestConfig(motion_compensation=False))
    assert raw[:, 2].max() > 0.9 * SPEED * 0.04  # the rear sweep starts 40 ms late


def test_a_message_delay_too_short_for_the_sweeps_is_refused():
    with pytest.raises(ValueError, match="max_message_delay_s"):
        IngestConfig(max_message_delay_s=0.12)
    IngestConfig(max_message_delay_s=0.12, motion_compensation=False)
