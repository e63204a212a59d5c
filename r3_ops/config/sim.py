"""The simulator's configs (:mod:`r3_ops.sim`): rates and noise of the logs, road geometry,
traffic, the expert driver, nuisance parity, the ego car and the LiDAR model.

Here rather than beside the simulator's code so that ``raw_logs``' code version (derived from
these values, :func:`r3_assets.assets.raw_logs.raw_code_version`) is known without importing the
simulator (scipy, numba). Each is re-exported by the module that uses it (``SIMULATOR`` by
:mod:`r3_ops.sim.simulate`, ``ROADS`` by :mod:`r3_ops.sim.roads`, ...).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SimulatorConfig:
    """Rates, sensor timing and noise of the simulated logs."""

    version: str = "6"
    frame_rate_hz: float = 10.0
    """Frame (front-left sweep) rate, Hz; ground truth uses it too."""
    ins_rate_hz: float = 50.0
    """INS fix / IMU / odometry rate, Hz (the ego is integrated at this rate)."""
    lane_rate_hz: float = 15.0
    """Lane sensor rate, Hz."""
    decision_heartbeat_s: float = 1.0
    """Decision messages repeat at least this often, s."""
    lidar_phase_s: tuple[float, float, float] = (0.0, 0.02, 0.04)
    """Sweep start offsets of front_left, front_right, rear after the frame time, s (multiples of
    the INS period)."""
    ground_truth_range_m: float = 100.0
    """Vehicles within this distance of base_link are reported, m."""
    scene_range_m: float = 110.0
    """Static clutter and vehicles farther than this are left out of the ray casting, m."""
    window_recentre_m: float = 30.0
    """The ground window is rebuilt when the ego moves this far from its centre, m."""
    reference_lat_deg: float = 37.3654
    reference_lon_deg: float = 126.7246
    """Latitude / longitude of the world origin (near the FMTC test track), deg."""
    reference_alt_m: float = 30.0
    """Altitude of world z = 0, m."""
    start_epoch_s: int = 1_627_549_200
    """Stamp of scenario 1's start (2021-07-29T09:00:00Z), s; scenario n starts n - 1 hours later."""
    position_noise_m: float = 0.02
    accel_noise_mps2: float = 0.03
    yaw_rate_noise_rps: float = 0.002
    lane_noise_m: float = 0.02
    """Lane offset noise (c0), m."""
    lane_quantum_m: float = 1.0 / 256.0
    """The lane sensor reports c0 in steps of 1/256 m (as the release shows)."""
    lane_fit_range_m: float = 40.0
    """Lane polynomials are fitted over this distance ahead, m."""

    def __post_init__(self) -> None:
        ins_period = 1.0 / self.ins_rate_hz
        steps = self.ins_rate_hz / self.frame_rate_hz
        if abs(steps - round(steps)) > 1e-9:
            raise ValueError("SimulatorConfig: ins_rate_hz must be a multiple of frame_rate_hz")
        for phase in self.lidar_phase_s:
            if abs(phase / ins_period - round(phase / ins_period)) > 1e-9 or not 0 <= phase < 0.05:
                raise ValueError(f"SimulatorConfig: lidar phase {phase} s must be a multiple of the INS "
                                 f"period below 0.05 s")


SIMULATOR = SimulatorConfig()


@dataclass(frozen=True)
class RoadConfig:
    """Geometry of the three road kinds."""

    version: str = "1"
    step_m: float = 0.5
    """Path sampling step, m."""
    lane_width_m: float = 3.5
    """Lane width on the FMTC track and urban roads, m."""
    highway_lane_width_m: float = 3.6
    """Lane width on the highway, m."""
    crown_slope: float = 0.02
    """Cross slope of the road crown (height drop per metre from the centre line)."""
    curb_height_m: float = 0.15
    """Curb step between the road edge and the sidewalk, m."""
    sidewalk_m: float = 3.0
    """Sidewalk width behind the curb, m."""
    fmtc_half_length_m: float = 420.0
    """Half length of the FMTC straight road (crossroad in the middle, roundabouts at both ends), m."""
    urban_block_m: float = 130.0
    """Urban block pitch (street centre line to street centre line), m."""
    light_cycle_s: float = 60.0
    """Traffic light cycle: green, amber, all-red for each axis in turn, s."""
    amber_s: float = 3.0
    all_red_s: float = 2.0
    window_half_size_m: float = 72.0
    """Half size of the ground heightmap window around the ego, m."""
    window_resolution_m: float = 0.5
    """Heightmap cell size, m."""


ROADS = RoadConfig()


@dataclass(frozen=True)
class TrafficConfig:
    """IDM / MOBIL parameters and traffic density."""

    version: str = "1"
    max_accel_mps2: float = 1.4
    """IDM maximum acceleration a, m/s^2."""
    comfortable_decel_mps2: float = 2.0
    """IDM comfortable deceleration b, m/s^2."""
    time_headway_s: float = 1.5
    """IDM desired time headway T, s."""
    min_gap_m: float = 2.0
    """IDM jam distance s0, m."""
    accel_exponent: float = 4.0
    """IDM acceleration exponent delta."""
    max_decel_mps2: float = 9.0
    """Physical braking limit, m/s^2."""
    politeness: float = 0.3
    """MOBIL politeness factor p."""
    lane_change_threshold_mps2: float = 0.25
    """MOBIL incentive threshold, m/s^2."""
    safe_decel_mps2: float = 3.5
    """MOBIL safety criterion: the new follower must not need to brake harder, m/s^2."""
    keep_right_bias_mps2: float = 0.15
    """MOBIL asymmetric bias towards the right lane, m/s^2."""
    lane_change_duration_s: float = 4.0
    """Duration of a traffic lane change, s."""
    lane_change_interval_s: float = 1.0
    """How often each vehicle evaluates MOBIL, s."""
    recycle_distance_m: float = 240.0
    """Vehicles farther than this from the ego reappear elsewhere, m."""
    spawn_distance_m: tuple[float, float] = (130.0, 210.0)
    """Distance band from the ego where recycled vehicles reappear (out of LiDAR range), m."""
    class_mix: tuple[float, ...] = (0.47, 0.30, 0.05, 0.06, 0.02, 0.005, 0.06, 0.035)
    """Probabilities of the classes of :data:`r3_ops.sim.vehicles.VEHICLE_CLASSES` (car, suv, van,
    pickup, bus, articulated_bus, truck, semi_trailer) for new vehicles. An assumption shaped on
    Korea's registered fleet (passenger cars about 81 %, vans and buses about 3 %, trucks about 14 %):
    passenger cars split into cars and SUVs about 60/40 as in recent sales, heavy vehicles 12 % of
    the traffic as the simulator had before it knew buses and combinations."""
    urban_class_mix: tuple[float, ...] = (0.50, 0.32, 0.06, 0.07, 0.05, 0.0, 0.0, 0.0)
    """The same on the urban grid: city buses, no trucks or articulated vehicles on its 16 m corners."""
    curve_accel_mps2: float = 2.5
    """Traffic slows for curves so that v^2 * curvature stays below this, m/s^2."""
    corridor_margin_m: float = 0.3
    """Extra lateral clearance for a vehicle to count as 'in my corridor', m."""


TRAFFIC = TrafficConfig()


@dataclass(frozen=True)
class ExpertConfig:
    """The expert driver."""

    version: str = "2"
    comfortable_lateral_accel_mps2: float = 1.8
    """Curve speed limit: v <= sqrt(a_lat / curvature), m/s^2."""
    max_accel_mps2: float = 1.5
    max_decel_mps2: float = 3.5
    """Braking the expert allows itself (IDM output is clipped), m/s^2."""
    time_headway_s: float = 1.8
    """Expert IDM time headway, s."""
    signal_s: float = 2.0
    """Turn signal before a lane change starts, s."""
    lane_change_s: float = 5.0
    """Duration of an expert lane change, s."""
    lane_change_gain_mps2: float = 0.5
    """MOBIL incentive threshold for the expert, m/s^2."""
    safe_decel_mps2: float = 1.5
    """The new follower must not need to brake harder than this, m/s^2."""


EXPERT = ExpertConfig()


@dataclass(frozen=True)
class NuisanceConfig:
    """What expert and abnormal scenarios of one location share (issue 13, nuisance parity): the
    background traffic (routes, density, speeds, exclusion zone), the start stretch of the
    straight-road situations and the benign encounters that give expert drives the extra vehicle
    a hazard puts in an abnormal scenario. Only the ego's behaviour and its hazard's actors
    differ between the classes."""

    version: str = "1"
    fmtc_background_per_km_lane: float = 0.6
    """Background vehicles per km per lane on every FMTC road, both directions and the cross road.
    ``CalibrationReport.suggested_density`` of :func:`r3_ops.sim.calibration.calibration_report`
    (small preset, seed 0, run at 0.6) asks for 0.436 to match the release's FMTC objects per frame
    (both classes pooled), but at 0.44 the hazard vehicles stand out (leakage AUROC 0.629 > 0.6,
    object count alone 0.677); 0.6 keeps the leakage at 0.558 (README, nuisance table): leakage
    first, calibration second, until expert encounters match hazard exposure better."""
    fmtc_routes: tuple[str, ...] = ("main_east", "main_west", "cross_north", "cross_south")
    speeds_mps: tuple[float, float] = (9.0, 13.9)
    """Desired speed range of background traffic (FMTC limit 50 km/h), m/s."""
    exclude_m: float = 40.0
    """No background vehicle starts closer to the ego, m (the hazard actors are placed apart)."""
    start_x_m: tuple[float, float] = (-410.0, -250.0)
    """Straight-road abnormal situations start on main_east in this x range (the west half,
    before the crossroad), m."""
    encounter_gap_m: tuple[float, float] = (20.0, 45.0)
    """Benign encounter (expert): the vehicle appears this far ahead, m (within the release's
    object range)."""
    encounter_speed_ratio: tuple[float, float] = (0.0, 0.8)
    """... moving at this share of the ego's speed (0 = stopped, as a stopped hazard)."""
    encounter_oncoming_share: float = 0.5
    """Share of encounters coming the other way (oncoming_vehicle, overtaking's oncoming variant,
    right_of_way and the crossing traffic of red_light: about half of the hazard vehicles), at
    twice the gap (they close at twice the speed)."""


NUISANCE = NuisanceConfig()


@dataclass(frozen=True)
class EgoConfig:
    """The ego car (Hyundai Ioniq-like) and its low-level control."""

    version: str = "1"
    wheelbase_m: float = 2.70
    body_x_m: tuple[float, float] = (-0.80, 3.67)
    """Body extent along x in base_link (rear, front), m."""
    width_m: float = 1.82
    max_lateral_accel_mps2: float = 9.0
    """Friction limit on v * yaw_rate, m/s^2."""
    max_decel_mps2: float = 9.5
    """Braking limit, m/s^2."""
    max_accel_mps2: float = 6.0
    """Traction limit, m/s^2."""

    @property
    def length_m(self) -> float:
        return self.body_x_m[1] - self.body_x_m[0]

    @property
    def centre_offset_m(self) -> float:
        """Distance from the rear axle forward to the body centre, m."""
        return 0.5 * (self.body_x_m[0] + self.body_x_m[1])


EGO = EgoConfig()


@dataclass(frozen=True)
class LidarConfig:
    """Velodyne VLP-16 Hi-Res sensor model."""

    elevations_deg: tuple[float, ...] = (
        -10.00, 0.67, -8.67, 2.00, -7.33, 3.33, -6.00, 4.67,
        -4.67, 6.00, -3.33, 7.33, -2.00, 8.67, -0.67, 10.00,
    )
    """Laser elevations in firing order (index = ring), deg."""
    azimuth_steps: int = 1800
    """Firing cycles per revolution (0.2 deg at 10 Hz)."""
    rate_hz: float = 10.0
    """Revolutions per second, Hz."""
    start_azimuth_deg: float = 180.0
    """Sensor-frame azimuth (ccw from +x) of the sweep's first firing, deg; 180 = cut behind."""
    max_range_m: float = 100.0
    """Farthest return, m."""
    min_range_m: float = 0.5
    """Nearest return (closer hits block the ray and return nothing), m."""
    range_noise_m: float = 0.015
    """Gaussian range noise standard deviation, m."""
    range_quantum_m: float = 0.002
    """Range resolution: ranges are rounded to multiples of this, m."""
    dropout: float = 0.005
    """Probability that a ray with a hit returns nothing, 0..1."""
    intensity_ambient: float = 0.2
    """Share of the intensity independent of the angle of incidence, 0..1."""
    azimuth_bins: int = 360
    """Culling bins per revolution (performance only; results do not depend on it)."""
    ground_block_cells: int = 8
    """Cells per side of a ground max-height block (performance only)."""
    version: str = "2"

    def __post_init__(self) -> None:
        if len(self.elevations_deg) < 1 or self.azimuth_steps < 1 or self.rate_hz <= 0:
            raise ValueError(f"LidarConfig: need lasers, azimuth_steps >= 1, rate_hz > 0; got {self}")
        if not 0 < self.min_range_m < self.max_range_m:
            raise ValueError(f"LidarConfig: need 0 < min_range_m < max_range_m, got {self.min_range_m}, "
                             f"{self.max_range_m}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"LidarConfig: dropout must be in [0, 1), got {self.dropout}")

    @property
    def rays_per_sweep(self) -> int:
        """Lasers x azimuth steps (28,800 for the default)."""
        return len(self.elevations_deg) * self.azimuth_steps


VLP16_HIRES = LidarConfig()
