"""Simulated frames as another car's LiDARs would see them (issue 12): any beam layout, any mount.

The project's logs carry the recording car's three low VLP-16s. To learn and check a vehicle
decision that holds on other rigs (a roof-mounted 32-, 40- or 64-beam sensor, as on the recorded
sources in ``../shared/data/real-lidar``), the same simulated streets are cast again from other
sensors: :func:`rig_sweeps` runs a scenario's dynamics exactly as :func:`~r3_ops.sim.simulate.write_scenario`
does (same seed, same traffic, same street) and, every ``every`` frames, casts one sweep per
sensor against the frame's scene and returns the points in base_link with the frame's ground
truth. No log is written.

Each sweep is cast with the sensor at rest at the scene's time (the middle of a 100 ms sweep,
:data:`SCENE_TIME_S` after the frame time; moving objects still move during it) and its points are
moved into base_link at the frame time, the frame the ground truth is given in: what an ingest
with motion compensation to the frame time yields.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from r3_ops.config.sim import SIMULATOR, LidarConfig, SimulatorConfig
from r3_ops.sim.lidar import SensorRig, SweepMotion, cast_sweep, ego_body_box
from r3_ops.sim.presets import ScenarioSpec
from r3_ops.sim.simulate import SceneBuilder, _ground_truth, ego_pose_at, run_dynamics, scenario_seed
from r3_ops.sim.world import EgoConfig

SCENE_TIME_S = 0.05
"""Time after the frame time at which each sweep's scene and sensor pose hold, s: the middle of
one revolution at 10 Hz."""


@dataclass(frozen=True)
class SimulatedSensor:
    """One LiDAR of another rig: its beam layout and its pose on the ego car."""

    lidar: LidarConfig
    mount: np.ndarray
    """4x4 ``base_link <- sensor`` transform (base_link: origin on the ground under the rear axle)."""


@dataclass(frozen=True)
class RigFrame:
    """One frame of a scenario seen by a rig."""

    frame: int
    """Frame number as in the logs' ground truth (1-based)."""
    points: np.ndarray
    """(N, 3) float64 returns of every sensor, base_link at the frame time, m."""
    ground_truth: dict[str, np.ndarray]
    """Columns of the logs' ground truth (id, vehicle_class, parked, x, y, z, theta, v, ax, omega,
    l, w, h), base_link."""


def rig_sweeps(spec: ScenarioSpec, seed: int, sensors: Sequence[SimulatedSensor],
               body: tuple[float, float, float, float, float, float], every: int = 1,
               config: SimulatorConfig = SIMULATOR) -> Iterator[RigFrame]:
    """Every ``every``-th frame of scenario ``spec`` (seed ``seed``) as ``sensors`` see it.

    ``body``: the ego body box (x_min, x_max, y_min, y_max, z_min, z_max in base_link, m); it
    blocks rays and returns nothing (a roof sensor's own roof). The sensors' random draws come
    from streams of their own, seeded by (seed, scenario name), so a call gives the same points
    every time.
    """
    if every < 1:
        raise ValueError(f"rig_sweeps: every must be >= 1, got {every}")
    if not sensors:
        raise ValueError("rig_sweeps: need at least one sensor")
    ego_config = EgoConfig(body_x_m=(body[0], body[1]), width_m=body[3] - body[2])
    world, frames = run_dynamics(spec, seed, config, ego_config)
    rngs = [np.random.default_rng(s) for s in
            scenario_seed(seed, spec.name).spawn(3)[2].spawn(len(sensors))]
    body_rig = SensorRig(body=body)
    builder = SceneBuilder(world.network, config)
    dt_ins = 1.0 / config.ins_rate_hz
    for fs in frames:
        if fs.frame % every:
            continue
        scene = builder.scene(fs, SCENE_TIME_S)
        base = ego_pose_at(fs, SCENE_TIME_S, dt_ins)
        occluder = ego_body_box(base, body_rig)
        to_frame = np.linalg.inv(fs.ego_pose) @ base
        parts = []
        for sensor, rng in zip(sensors, rngs):
            mount = np.asarray(sensor.mount, dtype=np.float64)
            hits = cast_sweep(scene, base @ mount, sensor.lidar, rng, occluder,
                              SweepMotion(reference_s=SCENE_TIME_S))
            xyz1 = np.column_stack([hits["x"], hits["y"], hits["z"], np.ones(len(hits))]).astype(np.float64)
            parts.append((xyz1 @ (to_frame @ mount).T)[:, :3])
        truth = _ground_truth(world.network, fs.traffic, fs.ego_pose, fs.ego[0],
                              config.ground_truth_range_m, fs.time_s)
        yield RigFrame(fs.frame + 1, np.vstack(parts), truth)


__all__ = ["SCENE_TIME_S", "SimulatedSensor", "RigFrame", "rig_sweeps"]
