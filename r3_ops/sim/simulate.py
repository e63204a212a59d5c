"""The simulator's driver: one MCAP raw log (REFERENCE §3) plus a release-style summary per scenario.

Timing (all stamps from the scenario's start time): frame k at ``k / frame_rate_hz``; the three
LiDARs sweep at 10 Hz with phase offsets ``lidar_phase_s`` (front-left defines the frame); INS fix,
IMU and odometry at 50 Hz; lanes at 15 Hz; ground-truth objects at 10 Hz (frame times); the driver
decision at start, on every change and every ``decision_heartbeat_s``; ``/tf_static`` once.

Each scenario draws from its own random streams seeded by (seed, scenario name), so simulating one
partition gives the same bytes as simulating the whole preset; the dynamics stream is separate
from the sensor-noise streams, so :func:`simulate_dynamics` (no LiDAR, no files) sees exactly the
motion the logs contain.
"""

from __future__ import annotations

import json
import math
import os
import time
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from r3_ops.core.categories import VEHICLE_CLASSES, key_parts
from r3_ops.logformat.contract import SENSORS
from r3_ops.logformat.writer import LogWriter
from r3_ops.sim.behaviours import Behaviour, make_behaviour
from r3_ops.sim.lidar import DEFAULT_RIG, VLP16_HIRES, LidarConfig, SensorRig, SweepMotion, cast_sweep, ego_body_box
from r3_ops.sim.presets import ScenarioSpec, preset_scenarios
from r3_ops.sim.roads import RoadNetwork, Route, build_network
from r3_ops.sim.scene import Scene
from r3_ops.sim.street import walker_scene
from r3_ops.sim.vehicles import part_layout, place_parts
from r3_ops.sim.world import EgoConfig, EgoState, World
from r3_ops.config.sim import SIMULATOR, SimulatorConfig

EARTH_RADIUS_M = 6_378_137.0

NON_VEHICLE_TRUTH_RANGE_M = 50.0
"""Non-vehicles (street furniture, walls, poles, trees, people) enter the ground truth only within
this distance of the ego, the outer edge of the detection-quality range bins (0-15-30-50 m); the
many static props farther out would dominate the truth messages and are never evaluated."""


def scenario_seed(seed: int, name: str) -> np.random.SeedSequence:
    """The seed sequence of one scenario (independent of which other scenarios are simulated)."""
    return np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())])


@dataclass
class FrameState:
    """Everything sampled during one frame (0.1 s) of the dynamics."""

    frame: int
    time_s: float
    ego: list[EgoState]
    """Ego at the frame time and each following INS tick (5 states at 10 / 50 Hz)."""
    traffic: dict[str, np.ndarray]
    """Traffic at the frame time: boxes (N, 7) world, v, a, yaw_rate, ids, vehicle_class."""
    ego_pose: np.ndarray
    """4x4 world <- base_link at the frame time (with pitch and roll from the ground)."""
    lanes: list[tuple[float, np.ndarray]] = field(default_factory=list)
    """(stamp s, (4, 4) coefficients) of the lane messages inside this frame."""


def _ego_pose(network: RoadNetwork, e: EgoState, config: EgoConfig) -> np.ndarray:
    c, s = math.cos(e.yaw), math.sin(e.yaw)
    L, half_w = config.wheelbase_m, 0.8
    xs = np.array([e.x, e.x + L * c, e.x + 0.5 * L * c - half_w * s, e.x + 0.5 * L * c + half_w * s])
    ys = np.array([e.y, e.y + L * s, e.y + 0.5 * L * s + half_w * c, e.y + 0.5 * L * s - half_w * c])
    z = network.ground_height(xs, ys)
    pitch = -math.atan2(z[1] - z[0], L)
    roll = math.atan2(z[2] - z[3], 2 * half_w)
    cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    pose = np.eye(4)
    pose[:3, :3] = rz @ ry @ rx
    pose[:3, 3] = (e.x, e.y, z[0])
    return pose


def lane_model(route: Route, x: float, y: float, yaw: float, s: float, d: float,
               fit_range_m: float = 40.0) -> np.ndarray:
    """Four cubic lane models in the ego frame, (4, 4) rows lane, columns c0..c3 (Z = c3 X^3 +
    c2 X^2 + c1 X + c0, Z left of the ego X metres ahead): [0] right and [1] left boundary of the
    ego's lane, [2] the next boundary to the right, [3] the next to the left."""
    right, left = route.lane_boundaries(d)
    w = route.lane_width_m
    offsets = np.array([right, left, right - w, left + w])
    ahead = s + np.linspace(0.0, fit_range_m, 21)
    px, py, h = route.path.pose(ahead)
    c, sn = math.cos(yaw), math.sin(yaw)
    wx = px[None, :] - offsets[:, None] * np.sin(h)[None, :] - x
    wy = py[None, :] + offsets[:, None] * np.cos(h)[None, :] - y
    X = wx * c + wy * sn
    Z = -wx * sn + wy * c
    V = X[:, :, None] ** np.arange(4)[None, None, :]          # (4 lanes, samples, 4 powers)
    scale = np.array([1.0, 1e-1, 1e-2, 1e-3])                 # conditioning: fit in units of 10 m
    Vs = V * scale
    # weighted fit: the offset at the ego (X = 0) is pinned, near range counts most (as a camera
    # lane model is most accurate near the car)
    weight = 1.0 / (1.0 + (np.linspace(0.0, fit_range_m, 21) / 10.0) ** 2)
    weight[0] = 1e3
    normal = np.einsum("lsi,lsj,s->lij", Vs, Vs, weight)
    rhs = np.einsum("lsi,ls,s->li", Vs, Z, weight)
    return np.linalg.solve(normal, rhs[:, :, None])[:, :, 0] * scale


def run_dynamics(spec: ScenarioSpec, seed: int, config: SimulatorConfig = SIMULATOR,
                 ego_config: EgoConfig = EgoConfig()) -> tuple[World, Iterator[FrameState]]:
    """Build the scenario's world and return it with a generator of its frames."""
    seq = scenario_seed(seed, spec.name)
    dyn_seq, _ = seq.spawn(2)
    rng = np.random.default_rng(dyn_seq)
    duration = spec.n_frames / config.frame_rate_hz
    behaviour: Behaviour = make_behaviour(spec.behaviour, rng, duration)
    length = 30.0 * duration + 1500.0
    network = build_network(behaviour.kind, rng, length)
    behaviour.prepare(network)
    network.finish()
    ego = behaviour.initial_state(network)
    world = World(network, behaviour.route, ego, rng, duration, ego_config)
    world.behaviour = behaviour
    behaviour.setup(world)
    return world, _frames(world, spec, config, rng)


def _frames(world: World, spec: ScenarioSpec, config: SimulatorConfig, rng: np.random.Generator
            ) -> Iterator[FrameState]:
    behaviour = world.behaviour
    dt = 1.0 / config.ins_rate_hz
    steps = int(round(config.ins_rate_hz / config.frame_rate_hz))
    lane_period = 1.0 / config.lane_rate_hz
    next_lane = 0
    tr = world.traffic
    for k in range(spec.n_frames):
        t = k / config.frame_rate_hz
        boxes = tr.world_boxes((world.ego.x, world.ego.y))
        snapshot = {"boxes": boxes, "v": tr.v.copy(), "a": tr.a.copy(), "yaw_rate": tr.yaw_rate.copy(),
                    "ids": tr.ids.copy(), "vehicle_class": tr.vehicle_class.copy()}
        pose = _ego_pose(world.network, world.ego, world.ego_config)
        egos: list[EgoState] = []
        lanes: list[tuple[float, np.ndarray]] = []
        for j in range(steps):
            tj = t + j * dt
            e = world.ego
            egos.append(EgoState(**vars(e)))
            while next_lane * lane_period < tj + dt - 1e-9 and next_lane * lane_period < (k + 1) / config.frame_rate_hz - 1e-9:
                tl = next_lane * lane_period
                lag = tl - tj
                if lag < -1e-9:  # belongs to this tick's interval start (only at j == 0)
                    lag = 0.0
                yaw = e.yaw + e.yaw_rate * lag
                x = e.x + e.v * lag * math.cos(e.yaw + 0.5 * e.yaw_rate * lag)
                y = e.y + e.v * lag * math.sin(e.yaw + 0.5 * e.yaw_rate * lag)
                lanes.append((tl, lane_model(world.route, x, y, yaw, e.s + e.v * lag, e.d, config.lane_fit_range_m)))
                next_lane += 1
            cmd = behaviour.command(world, tj)
            world.ego_substep(dt, cmd)
        override = behaviour.traffic_accel(world, t)
        tr.step(1.0 / config.frame_rate_hz, world.actor(), rng, override)
        yield FrameState(k, t, egos, snapshot, pose, lanes)


@dataclass
class Dynamics:
    """Per-frame ego and ground truth of one scenario (no sensors)."""

    spec: ScenarioSpec
    ego: dict[str, np.ndarray]
    """time_s, x, y (world m), yaw_rad (ccw from east), speed_mps, accel_lon_mps2, accel_lat_mps2,
    yaw_rate_rps, lane_deviation_m, decision, ins_accel_lon_mps2 (peak over the frame's 50 Hz ticks)."""
    ground_truth: dict[str, np.ndarray]
    """Columns of r3_ops.core.schemas.GROUND_TRUTH (frame, id, vehicle_class, parked, x, y, z, theta, v,
    ax, omega, l, w, h), base_link."""


def _traffic_at(boxes: np.ndarray, traffic: dict[str, np.ndarray], sel: np.ndarray, tau: float) -> np.ndarray:
    """Copies of the vehicles' world ``boxes`` (rows ``sel`` of the frame's traffic) ``tau`` s after
    the frame time: constant acceleration and yaw rate along their heading."""
    vb = boxes.copy()
    if tau > 0 and len(vb):
        v, a, om = traffic["v"][sel], traffic["a"][sel], traffic["yaw_rate"][sel]
        dist = v * tau + 0.5 * a * tau ** 2
        mid = vb[:, 6] + 0.5 * om * tau
        vb[:, 0] += dist * np.cos(mid)
        vb[:, 1] += dist * np.sin(mid)
        vb[:, 6] += om * tau
    return vb


def _ground_truth(network: RoadNetwork, snapshot: dict[str, np.ndarray], pose: np.ndarray,
                  ego: EgoState, range_m: float, time_s: float) -> dict[str, np.ndarray]:
    """Truth objects within ``range_m`` of the ego at scenario time ``time_s``: traffic, parked
    vehicles, then labelled non-vehicles (props, pedestrians and cyclists), in base_link."""
    boxes = snapshot["boxes"]
    walkers = network.walkers
    wb = walkers.boxes_at(time_s)
    walking = np.nonzero(np.hypot(wb[:, 0] - pose[0, 3], wb[:, 1] - pose[1, 3]) <= NON_VEHICLE_TRUTH_RANGE_M + 5)[0]
    wb = wb[walking]
    wb[:, 2] = network.ground_height(wb[:, 0], wb[:, 1])
    parts = [boxes, network.parked, network.props, wb]
    allb = np.vstack(parts)
    n_t, n_p, n_q, n_w = (len(b) for b in parts)
    ids = np.concatenate([snapshot["ids"], 1_000_000 + np.arange(n_p), 2_000_000 + np.arange(n_q),
                          3_000_000 + walking])
    classes = [VEHICLE_CLASSES[c] for c in snapshot["vehicle_class"]] + list(network.parked_class) \
        + list(network.props_class) + ["cyclist" if c else "pedestrian" for c in walkers.cyclist[walking]]
    is_parked = np.concatenate([np.zeros(n_t, bool), np.ones(n_p + n_q, bool), np.zeros(n_w, bool)])
    zeros = np.zeros(n_p + n_q)
    v = np.concatenate([snapshot["v"], zeros, np.abs(walkers.speed[walking])])
    a = np.concatenate([snapshot["a"], zeros, np.zeros(n_w)])
    om = np.concatenate([snapshot["yaw_rate"], zeros, np.zeros(n_w)])
    centre = np.column_stack([allb[:, 0], allb[:, 1], allb[:, 2] + 0.5 * allb[:, 5], np.ones(len(allb))])
    base = centre @ np.linalg.inv(pose).T
    near = np.hypot(base[:, 0], base[:, 1]) <= np.where(np.arange(len(allb)) < n_t + n_p, range_m,
                                                         min(range_m, NON_VEHICLE_TRUTH_RANGE_M))
    theta = np.angle(np.exp(1j * (allb[:, 6] - ego.yaw)))
    sel = np.nonzero(near)[0]
    return {"id": ids[sel].astype(np.int64), "vehicle_class": np.array([classes[i] for i in sel], dtype=object),
            "parked": is_parked[sel], "x": base[sel, 0], "y": base[sel, 1], "z": base[sel, 2],
            "theta": theta[sel], "v": v[sel], "ax": a[sel], "omega": om[sel], "l": allb[sel, 3],
            "w": allb[sel, 4], "h": allb[sel, 5]}


def simulate_dynamics(spec: ScenarioSpec, seed: int, config: SimulatorConfig = SIMULATOR) -> Dynamics:
    """Run one scenario's dynamics only (no LiDAR, no files): per-frame ego and ground truth."""
    world, frames = run_dynamics(spec, seed, config)
    ego_rows, gt_parts = [], []
    for fs in frames:
        e = fs.ego[0]
        lane = fs.lanes[0][1] if fs.lanes and abs(fs.lanes[0][0] - fs.time_s) < 1e-9 else \
            lane_model(world.route, e.x, e.y, e.yaw, e.s, e.d, config.lane_fit_range_m)
        ego_rows.append((fs.time_s, e.x, e.y, e.yaw, e.v, e.a, e.v * e.yaw_rate, e.yaw_rate,
                         0.5 * (lane[0, 0] + lane[1, 0]), e.decision,
                         max((abs(s.a) for s in fs.ego), default=0.0)))
        gt = _ground_truth(world.network, fs.traffic, fs.ego_pose, e, config.ground_truth_range_m, fs.time_s)
        gt["frame"] = np.full(len(gt["id"]), fs.frame + 1, np.int32)
        gt_parts.append(gt)
    names = ("time_s", "x", "y", "yaw_rad", "speed_mps", "accel_lon_mps2", "accel_lat_mps2", "yaw_rate_rps",
             "lane_deviation_m", "decision", "ins_peak_abs_accel_mps2")
    arr = np.array(ego_rows, dtype=np.float64).reshape(-1, len(names))
    ego = {n: arr[:, i] for i, n in enumerate(names)}
    ego["decision"] = ego["decision"].astype(np.int8)
    gt = {k: np.concatenate([p[k] for p in gt_parts]) if gt_parts else np.zeros(0) for k in gt_parts[0]} \
        if gt_parts else {}
    return Dynamics(spec, ego, gt)


def _summary(spec: ScenarioSpec, preset: str, seed: int, config: SimulatorConfig) -> dict:
    out = spec.summary()
    out.update({"source": "r3_ops.sim", "preset": preset, "seed": int(seed), "behaviour": spec.behaviour,
                "simulator_version": config.version})
    return out


def world_to_geodetic(x: float, y: float, config: SimulatorConfig = SIMULATOR) -> tuple[float, float]:
    """Latitude and longitude (deg) of world point (x east, y north, m): a local tangent plane
    at the config's reference point on a sphere of the WGS 84 equatorial radius."""
    lat0 = math.radians(config.reference_lat_deg)
    lat = config.reference_lat_deg + math.degrees(y / EARTH_RADIUS_M)
    lon = config.reference_lon_deg + math.degrees(x / (EARTH_RADIUS_M * math.cos(lat0)))
    return lat, lon


@dataclass
class StepTimes:
    """Seconds spent per part of the simulation (profiling)."""

    dynamics: float = 0.0
    scene: float = 0.0
    casting: float = 0.0
    writing: float = 0.0
    frames: int = 0


def write_scenario(spec: ScenarioSpec, seed: int, path: Path, preset: str, config: SimulatorConfig = SIMULATOR,
                   lidar: LidarConfig = VLP16_HIRES, rig: SensorRig = DEFAULT_RIG,
                   times: StepTimes | None = None) -> Path:
    """Simulate one scenario and write its MCAP log at ``path`` (atomic) and the summary beside it."""
    times = times if times is not None else StepTimes()
    seq = scenario_seed(seed, spec.name)
    _, sensor_seq = seq.spawn(2)
    lidar_seqs = sensor_seq.spawn(len(SENSORS) + 1)
    ego_cfg = EgoConfig(body_x_m=(rig.body[0], rig.body[1]), width_m=rig.body[3] - rig.body[2])
    world, frames = run_dynamics(spec, seed, config, ego_cfg)
    summary = _summary(spec, preset, seed, config)
    start_ns = int((config.start_epoch_s + 3600 * (int(spec.name.rsplit("_", 1)[1]) - 1)) * 1e9)
    if spec.data_type == "abnormal":
        start_ns += 500 * 3600 * 10 ** 9
    path.parent.mkdir(parents=True, exist_ok=True)
    with LogWriter(path, summary) as log:
        writer = _FrameWriter(log, world.network, config, lidar, rig, start_ns, times,
                              [np.random.default_rng(s) for s in lidar_seqs[:-1]],
                              np.random.default_rng(lidar_seqs[-1]))
        log.tf_static(writer.ns(0.0), dict(rig.mounts))
        t0 = time.perf_counter()
        for fs in frames:
            times.dynamics += time.perf_counter() - t0
            writer.sweeps(fs)
            t5 = time.perf_counter()
            writer.ins_lanes_truth(fs)
            t0 = time.perf_counter()
            times.writing += t0 - t5
            times.frames += 1
    summary_path = path.with_name(path.name[: -len(".mcap")] + ".summary.json")
    tmp = summary_path.with_name(f".{summary_path.name}.{os.getpid()}.partial")
    tmp.write_text(json.dumps(summary, indent=4) + "\n")
    os.replace(tmp, summary_path)
    return path


class SceneBuilder:
    """The scenes around the ego along one scenario (the log writer's and
    :func:`r3_ops.sim.rig_sweeps.rig_sweeps`'): the ground window is re-centred only when the
    ego has moved ``window_recentre_m``, and built from the previous one."""

    def __init__(self, network: RoadNetwork, config: SimulatorConfig) -> None:
        self.network, self.config = network, config
        self.window = None
        self.window_centre = (math.inf, math.inf)

    def scene(self, fs, at: float) -> Scene:
        """The scene around the ego ``at`` s after the frame time: ground window, street clutter,
        traffic moved on to then (with its velocities), pedestrians and cyclists."""
        config, net = self.config, self.network
        e0 = fs.ego[0]
        if math.hypot(e0.x - self.window_centre[0], e0.y - self.window_centre[1]) > config.window_recentre_m:
            lead = 0.5 * config.window_recentre_m
            cx, cy = e0.x + lead * math.cos(e0.yaw), e0.y + lead * math.sin(e0.yaw)
            self.window = net.ground_window(cx, cy, previous=self.window)
            self.window_centre = (cx, cy)
        sb, sbm, sc, scm, sbg = net.clutter_near(e0.x, e0.y, config.scene_range_m)
        boxes = fs.traffic["boxes"]
        vsel = np.nonzero(np.hypot(boxes[:, 0] - e0.x, boxes[:, 1] - e0.y) < config.scene_range_m)[0]
        envelopes = _traffic_at(boxes[vsel], fs.traffic, vsel, at)
        layout = part_layout(envelopes, fs.traffic["vehicle_class"][vsel])
        speed = fs.traffic["v"][vsel] + fs.traffic["a"][vsel] * at
        v_velocity = speed[:, None] * np.column_stack([np.cos(envelopes[:, 6]), np.sin(envelopes[:, 6])])
        walkers = net.walkers
        everyone = walkers.boxes_at(fs.time_s)
        wsel = np.nonzero(np.hypot(*(everyone[:, :2] - [e0.x, e0.y]).T) < config.scene_range_m)[0]
        wb = everyone[wsel]  # walkers keep their heading within the sweep
        w_velocity = np.abs(walkers.speed[wsel])[:, None] * np.column_stack([np.cos(wb[:, 6]), np.sin(wb[:, 6])])
        wb[:, :2] += w_velocity * at
        wb[:, 2] = net.ground_height(wb[:, 0], wb[:, 1])
        cyclist = walkers.cyclist[wsel]
        pb, pbm, pc, pcm = walker_scene(wb, cyclist)
        return Scene(self.window, np.vstack([sb, place_parts(layout, envelopes), pb]),
                     np.concatenate([sbm, layout.material, pbm]), np.vstack([sc, pc]), np.concatenate([scm, pcm]),
                     np.concatenate([sbg, layout.owner + len(net.parked), np.full(len(pb), -1, np.int64)]),
                     np.vstack([net.parked, envelopes]),
                     box_velocity=np.vstack([np.zeros((len(sb), 2)), v_velocity[layout.owner],
                                             np.vstack([w_velocity[cyclist]] * 2)]),
                     cylinder_velocity=np.vstack([np.zeros((len(sc), 2)), w_velocity[~cyclist]]),
                     group_velocity=np.vstack([np.zeros((len(net.parked), 2)), v_velocity]))


def ego_pose_at(fs: FrameState, tau: float, dt_ins: float) -> np.ndarray:
    """4x4 world <- base_link ``tau`` s after the frame time: the latest INS tick's state moved
    on at its speed and yaw rate (the frame time's ground attitude kept)."""
    j = min(int(tau / dt_ins + 1e-9), len(fs.ego) - 1)
    e, e0 = fs.ego[j], fs.ego[0]
    lag = tau - j * dt_ins
    yaw = e.yaw + e.yaw_rate * lag
    pose = fs.ego_pose.copy()
    c, s = math.cos(yaw - e0.yaw), math.sin(yaw - e0.yaw)
    pose[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ pose[:3, :3]
    pose[0, 3] = e.x + e.v * lag * math.cos(e.yaw + 0.5 * e.yaw_rate * lag)
    pose[1, 3] = e.y + e.v * lag * math.sin(e.yaw + 0.5 * e.yaw_rate * lag)
    return pose


class _FrameWriter:
    """Writes one scenario's frames into its log: the three sweeps ray cast against the scene
    around the ego, then INS, decisions, lanes and ground truth (random draws in a fixed order,
    so a seed gives the same bytes)."""

    def __init__(self, log: LogWriter, network: RoadNetwork, config: SimulatorConfig,
                 lidar: LidarConfig, rig: SensorRig, start_ns: int, times: StepTimes,
                 lidar_rngs: list[np.random.Generator], noise: np.random.Generator) -> None:
        self.log, self.network, self.config, self.lidar, self.rig = log, network, config, lidar, rig
        self.start_ns, self.times, self.lidar_rngs, self.noise = start_ns, times, lidar_rngs, noise
        self.dt_ins = 1.0 / config.ins_rate_hz
        self.phase_steps = [int(round(p / self.dt_ins)) for p in config.lidar_phase_s]
        self.scenes = SceneBuilder(network, config)
        self.last_decision, self.last_decision_t = None, -math.inf

    def ns(self, t: float) -> int:
        """Log stamp of scenario time ``t`` (s)."""
        return self.start_ns + int(round(t * 1e9))

    def sweeps(self, fs) -> None:
        """The frame's three LiDAR sweeps, each starting at its sensor's phase offset, against one
        scene at the middle of the three sweeps; every ray is cast from the sensor pose at its own
        firing time against the objects moved on at their velocities to that time (issue 12)."""
        times = self.times
        t1 = time.perf_counter()
        sweep_s = 1.0 / self.lidar.rate_hz
        starts = [steps * self.dt_ins for steps in self.phase_steps]
        at = float(np.mean(starts)) + 0.5 * sweep_s  # the scene's time after the frame time, s
        scene = self.scenes.scene(fs, at)
        base = ego_pose_at(fs, at, self.dt_ins)
        body = ego_body_box(base, self.rig)
        times.scene += time.perf_counter() - t1
        for si, sensor in enumerate(SENSORS):
            t3 = time.perf_counter()
            mount, start = self.rig.mounts[sensor], starts[si]
            motion = SweepMotion.between(ego_pose_at(fs, start, self.dt_ins) @ mount,
                                         ego_pose_at(fs, start + sweep_s, self.dt_ins) @ mount, sweep_s, at - start)
            points = cast_sweep(scene, base @ mount, self.lidar, self.lidar_rngs[si], body, motion)
            t4 = time.perf_counter()
            times.casting += t4 - t3
            self.log.point_cloud(sensor, self.ns(fs.time_s + start), points)
            times.writing += time.perf_counter() - t4

    def ins_lanes_truth(self, fs) -> None:
        """The frame's INS samples and decisions, lane messages and ground-truth objects."""
        config, noise, log, ns = self.config, self.noise, self.log, self.ns
        for j, e in enumerate(fs.ego):
            tj = fs.time_s + j * self.dt_ins
            lat, lon = world_to_geodetic(e.x + noise.normal(0, config.position_noise_m),
                                         e.y + noise.normal(0, config.position_noise_m), config)
            log.fix(ns(tj), lat, lon, config.reference_alt_m + float(fs.ego_pose[2, 3]))
            heading = (math.pi / 2 - e.yaw) % (2 * math.pi)
            yaw_rate = e.yaw_rate + noise.normal(0, config.yaw_rate_noise_rps)
            log.imu(ns(tj), heading, yaw_rate, e.a + noise.normal(0, config.accel_noise_mps2),
                    e.v * e.yaw_rate + noise.normal(0, config.accel_noise_mps2))
            log.odom(ns(tj), e.v, 0.0, yaw_rate)
            if e.decision != self.last_decision \
                    or tj - self.last_decision_t >= config.decision_heartbeat_s - 1e-9:
                log.decision(ns(tj), int(e.decision))
                self.last_decision, self.last_decision_t = e.decision, tj
        for tl, coeffs in fs.lanes:
            c = coeffs.copy()
            c[:, 0] = np.round((c[:, 0] + noise.normal(0, config.lane_noise_m, 4)) / config.lane_quantum_m) \
                * config.lane_quantum_m
            log.lanes(ns(tl), c)
        gt = _ground_truth(self.network, fs.traffic, fs.ego_pose, fs.ego[0], config.ground_truth_range_m,
                           fs.time_s)
        log.ground_truth(ns(fs.time_s), gt)


def scenario_path(out_dir: str | os.PathLike, spec: ScenarioSpec) -> Path:
    """``out_dir/<location>/<road_type>/<hazards>/<scenario>.mcap``."""
    parts = key_parts(spec.partition_key)
    return Path(out_dir) / parts["location"] / parts["road_type"] / parts["hazards"] / f"{spec.name}.mcap"


def simulate(preset: str, seed: int, out_dir: str | os.PathLike, partition_keys: Sequence[str] | None = None,
             progress: Callable[[str], None] | None = None, config: SimulatorConfig = SIMULATOR) -> list[Path]:
    """Simulate ``preset`` (``tiny``, ``small``, ``paper``) with ``seed`` into ``out_dir``; only the
    scenarios of ``partition_keys`` when given. Returns the written MCAP paths."""
    specs = preset_scenarios(preset)
    if partition_keys is not None:
        wanted = set(partition_keys)
        unknown = wanted - {s.partition_key for s in specs}
        if unknown:
            raise ValueError(f"simulate: unknown partition keys {sorted(unknown)}")
        specs = [s for s in specs if s.partition_key in wanted]
    written = []
    for spec in specs:
        t = time.perf_counter()
        path = write_scenario(spec, seed, scenario_path(out_dir, spec), preset, config)
        written.append(path)
        if progress is not None:
            progress(f"{spec.partition_key}/{spec.name}: {spec.behaviour}, {spec.n_frames} frames, "
                     f"{path.stat().st_size / 1e6:.1f} MB, {time.perf_counter() - t:.1f} s")
    return written


__all__ = ["SIMULATOR", "SimulatorConfig", "Dynamics", "ScenarioSpec", "SceneBuilder", "ego_pose_at", "lane_model",
           "preset_scenarios",
           "run_dynamics", "scenario_path", "simulate", "simulate_dynamics", "write_scenario"]
