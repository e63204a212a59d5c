"""The configs of the tracking stage: the tracker (:mod:`r3_ops.tracking.track`, whose docstring
explains the cost and the EKF) and tracking quality (:mod:`r3_ops.tracking.tracking_quality`),
which re-export them."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class TrackingConfig:
    """Parameters of the tracker (all standard deviations are 1-sigma)."""

    version: str = "2"
    dt_s: float = 0.1
    """s, time between consecutive frames (10 Hz)."""
    max_missed_frames: int = 5
    """frames; a track missing this many consecutive frames is deleted."""
    min_hits_to_report: int = 4
    """detections; a track is reported once it has been matched this many times (birth included),
    so that flickering detector clutter (a few frames long) is not reported as traffic."""
    report_max_missed: int = 2
    """frames; a track coasting for more consecutive frames than this is kept but not reported."""
    max_cost: float = 30.0
    """matching cost (dimensionless, see :mod:`r3_ops.tracking.track`) above which a pair is never matched."""
    max_distance_m: float = 4.0
    """m, largest centre distance between a predicted track and a detection that may match."""
    heading_cost_cap: float = 4.0
    """cap on the heading term of the cost (dimensionless), so one bad box yaw cannot split a track."""
    heading_gate_rad: float = 0.6
    """rad; a matched detection further than this in heading updates the position only."""
    size_weight: float = 1.0
    """weight of the size term of the cost."""
    size_std_m: float = 1.0
    """m, expected spread of detected box length and width about the track's size."""
    size_gain: float = 0.1
    """smallest gain of the running average of box length and width."""
    position_std_m: float = 0.3
    """m, detected box centre noise per axis."""
    heading_std_rad: float = 0.15
    """rad, detected box heading noise (modulo pi)."""
    jerk_std_mps3: float = 3.0
    """m/s^3, process noise: object jerk along its heading."""
    yaw_acceleration_std_rps2: float = 0.5
    """rad/s^2, process noise: object yaw acceleration."""
    position_process_std_m: float = 0.05
    """m per step, process noise on the object position (unmodelled motion)."""
    heading_process_std_rad: float = 0.01
    """rad per step, process noise on the object heading."""
    ego_jerk_std_mps3: float = 2.0
    """m/s^3, process noise: ego jerk."""
    ego_yaw_acceleration_std_rps2: float = 0.3
    """rad/s^2, process noise: ego yaw acceleration."""
    ego_speed_std_mps: float = 0.05
    """m/s, INS speed measurement noise."""
    ego_acceleration_std_mps2: float = 0.1
    """m/s^2, INS longitudinal acceleration measurement noise."""
    ego_yaw_rate_std_rps: float = 0.005
    """rad/s, INS yaw rate measurement noise."""
    initial_speed_std_mps: float = 10.0
    """m/s, prior spread of a new track's speed (its mean is 0)."""
    initial_acceleration_std_mps2: float = 1.0
    """m/s^2, prior spread of a new track's acceleration (mean 0)."""
    initial_yaw_rate_std_rps: float = 0.3
    """rad/s, prior spread of a new track's yaw rate (mean 0)."""
    reverse_flip_speed_mps: float = 1.0
    """m/s; a young track slower than minus this is turned round (see :mod:`r3_ops.tracking.track`)."""
    reverse_flip_max_hits: int = 10
    """detections; only tracks matched at most this often are turned round (an established track
    knows its direction from its motion, and a vehicle that really reverses keeps a negative v)."""

    def __post_init__(self) -> None:
        if self.dt_s <= 0:
            raise ValueError(f"TrackingConfig: dt_s must be positive, got {self.dt_s}")
        if self.max_missed_frames < 1:
            raise ValueError("TrackingConfig: max_missed_frames must be at least 1, "
                             f"got {self.max_missed_frames}")

    def _parameters(self) -> np.ndarray:
        """The numeric fields (after ``version``) as the float vector the numba kernels take,
        in :data:`PARAMETER_NAMES` order."""
        return np.array([getattr(self, name) for name in PARAMETER_NAMES], dtype=np.float64)


PARAMETER_NAMES: tuple[str, ...] = tuple(f.name for f in fields(TrackingConfig)
                                        if f.name != "version")
"""The fields in :meth:`TrackingConfig._parameters` order (the tracker's numba kernels read
them by position, :func:`r3_ops.tracking.track._index`)."""


@dataclass(frozen=True)
class QualityConfig:
    """What counts as a truth object and when a track matches it."""

    version: str = "1"
    max_range_m: float = 30.0
    """m, truth vehicles whose centre is within this distance of the ego origin are evaluated."""
    match_distance_m: float = 2.0
    """m, largest centre distance at which a track can match a truth box (CLEAR-MOT threshold)."""
    include_parked: bool = False
    """evaluate parked cars too (otherwise they are distractors)."""
    vehicle_classes: tuple[str, ...] = ("car", "suv", "van", "pickup", "bus", "articulated_bus", "truck",
                                        "semi_trailer")
    """truth classes evaluated (:data:`r3_ops.core.categories.VEHICLE_CLASSES`); other classes
    (pedestrians, street furniture) are distractors."""


@dataclass(frozen=True)
class NoiseConfig:
    """Noise turning truth boxes into detections."""

    version: str = "1"
    position_std_m: float = 0.2
    """m, Gaussian noise on the box centre, per axis."""
    heading_std_rad: float = 0.05
    """rad, Gaussian noise on the box heading."""
    flip_probability: float = 0.5
    """probability that a detection's heading is reported turned by 180 degrees."""
    size_std_m: float = 0.15
    """m, Gaussian noise on the box length and width."""
    dropout_probability: float = 0.05
    """probability that a truth box yields no detection in a frame."""
    max_range_m: float = 60.0
    """m, truth boxes beyond this distance from the ego origin are not detected."""
    include_parked: bool = True
    """detect parked cars too (a real detector sees them)."""
