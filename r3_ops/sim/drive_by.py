"""A drive-by log with exact truth (issue 12): the ego at constant speed on a flat straight road,
one vehicle on a parallel lane at its own constant speed, every sweep cast by the simulator's LiDAR
model (:func:`~r3_ops.sim.lidar.cast_sweep`) while both move.

The three sensors of :data:`~r3_ops.sim.lidar.DEFAULT_RIG` start their sweeps at the simulator's
phase offsets (:attr:`~r3_ops.config.sim.SimulatorConfig.lidar_phase_s`: 0, 20 and 40 ms after the frame
time) and take 100 ms to turn, so a point is captured up to 140 ms after its frame time. The log
carries what a real one does (``/tf_static``, INS at 50 Hz, PointCloud2 with a per-point ``time``);
the truth is a closed form of time (:func:`vehicle_in_base_link`), so a box can be judged at any
instant, e.g. at its capture time.

World frame: x east along the road, y north; the ego drives along +x on y = 0 from x = 0 at the
first frame; the other vehicle's centre is at ``(gap_m + other_speed_mps t, lateral_m)``, heading
+x when its speed is positive and -x (oncoming) when negative.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from r3_ops.config.sim import VLP16_HIRES, SimulatorConfig
from r3_ops.core.categories import VEHICLE_CLASSES
from r3_ops.logformat.contract import SENSORS
from r3_ops.logformat.writer import LogWriter
from r3_ops.sim.lidar import DEFAULT_RIG, SweepMotion, cast_sweep, ego_body_box
from r3_ops.sim.scene import MATERIAL, Scene, empty_cylinders, heightmap_from_function
from r3_ops.sim.vehicles import MODELS, part_layout, place_parts

START_NS = 1_700_000_000_000_000_000
"""Stamp of the first frame, ns."""
INS_PERIOD_NS = 20_000_000
"""50 Hz INS, as the simulator writes it."""


@dataclass(frozen=True)
class DriveBy:
    """One drive-by: the ego's and the other vehicle's speeds (m/s) and where the other starts."""

    ego_speed_mps: float = 25.0
    """90 km/h, the issue's speed."""
    other_speed_mps: float = 25.0
    """Over ground along +x; negative: oncoming; 0: parked."""
    gap_m: float = 8.0
    """The other vehicle's centre ahead of base_link at the first frame, m."""
    lateral_m: float = -3.5
    """Its centre's offset to the left of the ego's path, m (-3.5: the lane to the right)."""
    vehicle_class: str = "car"
    n_frames: int = 25
    """2.5 s: long enough for a track's speed to settle (about 1 s from a standing start)."""

    def __post_init__(self) -> None:
        if self.vehicle_class not in VEHICLE_CLASSES:
            raise ValueError(f"DriveBy: unknown vehicle class {self.vehicle_class!r}; "
                             f"expected one of {VEHICLE_CLASSES}")
        if self.n_frames < 1:
            raise ValueError(f"DriveBy: n_frames must be >= 1, got {self.n_frames}")

    @property
    def size_m(self) -> tuple[float, float, float]:
        """Length, width, height of the other vehicle: its class's nominal model, m."""
        return MODELS[self.vehicle_class][0]


def vehicle_in_base_link(drive: DriveBy, frame_time_s: np.ndarray, dt_s: np.ndarray | float = 0.0
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the other vehicle's centre is ``dt_s`` after ``frame_time_s`` (s since the first
    frame), in ``base_link`` at ``frame_time_s``: x, y (m) and heading (rad)."""
    t = np.asarray(frame_time_s, dtype=np.float64)
    x = drive.gap_m + drive.other_speed_mps * (t + dt_s) - drive.ego_speed_mps * t
    heading = np.pi if drive.other_speed_mps < 0 else 0.0
    return x, np.full_like(x, drive.lateral_m), np.full_like(x, heading)


def _ego_pose(drive: DriveBy, t_s: float) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = drive.ego_speed_mps * t_s
    return pose


def _road(drive: DriveBy):
    """A flat asphalt heightmap (0.5 m cells) reaching 110 m beyond where either car goes."""
    span = 0.1 * drive.n_frames
    x0 = min(0.0, drive.gap_m + min(0.0, drive.other_speed_mps) * span) - 110.0
    x1 = max(drive.ego_speed_mps * span, drive.gap_m + max(0.0, drive.other_speed_mps) * span) + 110.0
    return heightmap_from_function(x0, -110.0, int((x1 - x0) / 0.5) + 1, 441, 0.5,
                                   lambda x, y: np.zeros_like(x),
                                   lambda x, y: np.full(x.shape, MATERIAL["asphalt"]))


def _scene(drive: DriveBy, t_s: float, road) -> Scene:
    """The ``road`` and the vehicle at ``t_s`` (s since the first frame), with its velocity."""
    length, width, height = drive.size_m
    heading = math.pi if drive.other_speed_mps < 0 else 0.0
    envelope = np.array([[drive.gap_m + drive.other_speed_mps * t_s, drive.lateral_m, 0.0,
                          length, width, height, heading]])
    layout = part_layout(envelope, np.array([VEHICLE_CLASSES.index(drive.vehicle_class)]))
    velocity = np.array([[abs(drive.other_speed_mps) * math.cos(heading), 0.0]])
    return Scene(road, place_parts(layout, envelope), layout.material, empty_cylinders(),
                 np.zeros(0, np.uint8), box_group=np.zeros(len(layout.owner), np.int64),
                 groups=envelope, box_velocity=velocity[layout.owner], group_velocity=velocity)


def write_drive_by(path: str | Path, drive: DriveBy = DriveBy(), seed: int = 0) -> Path:
    """Write the drive-by as an MCAP log (the simulator's topics; no lanes, decisions or ground
    truth messages: the truth is :func:`vehicle_in_base_link`). Returns ``path``."""
    path = Path(path)
    phases = SimulatorConfig().lidar_phase_s
    sweep_s = 1.0 / VLP16_HIRES.rate_hz
    rng = np.random.default_rng(seed)
    road = _road(drive)  # one heightmap for every sweep
    summary = {"data_name": "expert_scenario_001", "data_type": "expert", "n_frames": drive.n_frames,
               "location": {"highway": True, "urban": False, "FMTC": False}}
    with LogWriter(path, summary) as log:
        log.tf_static(START_NS - 100_000_000, dict(DEFAULT_RIG.mounts))
        events = [(START_NS + k * INS_PERIOD_NS, 0, "") for k in range(-5, 5 * drive.n_frames + 10)]
        events += [(START_NS + int(round((k * 0.1 + phases[i]) * 1e9)), 1, sensor)
                   for k in range(drive.n_frames) for i, sensor in enumerate(SENSORS)]
        for stamp, kind, sensor in sorted(events):
            if kind == 0:
                log.fix(stamp, 37.0, 127.0, 30.0)
                log.imu(stamp, math.pi / 2, 0.0, 0.0, 0.0)   # east, cw from north
                log.odom(stamp, drive.ego_speed_mps, 0.0, 0.0)
                continue
            start = (stamp - START_NS) / 1e9
            base = _ego_pose(drive, start)
            motion = SweepMotion((drive.ego_speed_mps, 0.0, 0.0), 0.0, 0.0)
            points = cast_sweep(_scene(drive, start, road), base @ DEFAULT_RIG.mounts[sensor], VLP16_HIRES,
                                rng, ego_body_box(base, DEFAULT_RIG), motion)
            log.point_cloud(sensor, stamp, points)
    return path
