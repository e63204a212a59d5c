"""Sensor rigs: which LiDAR models sit where, and the ego body (issue 12).

The detector takes everything it needs to know about the sensors from a :class:`Rig`, not from a
per-dataset preset: the height of the sensors above the ground, the laser elevations (beam
layout) and the ego body box whose returns are the car itself. :func:`detection_config` turns a
rig into the one :class:`~r3_ops.perception.detect.DetectionConfig` used for every rig.

A rig comes from

- a small TOML file (:func:`load_rig`; the files for the public datasets the project checks
  against ship in ``r3_ops/perception/rigs/``): the frame the points are in, where the ground is under its
  origin, the sensors (model name from :data:`SENSOR_MODELS`, position) and the body box;
- a log's ``/tf_static`` extrinsics plus such a file naming each sensor frame's model
  (:func:`rig_from_extrinsics`): the poses come from the log, the models and the body from the
  file.

The catalogue's beam elevations are the datasheets' / user manuals' laser tables (cited per
model). Only the set of elevations matters to the detector (their order is irrelevant).
"""

from __future__ import annotations

import fnmatch
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from r3_ops.config.perception import PROJECT_RIG_FILE, RIG_DIR

__all__ = ["RIG_DIR", "PROJECT_RIG_FILE", "SensorModel", "sensor_model", "MountedSensor", "Rig",
           "load_rig", "shipped_rigs", "rig_for_source", "log_rig", "rig_from_extrinsics"]


@dataclass(frozen=True)
class SensorModel:
    """A mechanical spinning LiDAR model."""

    name: str
    elevations_deg: tuple[float, ...]
    """Laser elevations, deg (positive up)."""
    max_range_m: float
    """Specified range, m."""
    datasheet: str
    """Where the numbers come from."""

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)


def _steps(start: float, stop: float, count: int) -> tuple[float, ...]:
    return tuple(round(float(e), 3) for e in np.linspace(start, stop, count))


# Velodyne VLP-16 datasheet (63-9229 Rev C): 16 lasers, -15..+15 deg, 2 deg apart, 100 m.
VLP16 = SensorModel("VLP-16", _steps(-15.0, 15.0, 16), 100.0,
                    "Velodyne VLP-16 datasheet 63-9229 Rev C: +-15 deg, 2.0 deg resolution")
# Velodyne Puck Hi-Res datasheet (63-9318 Rev B): 16 lasers, -10..+10 deg, 1.33 deg apart, 100 m.
VLP16_HIRES = SensorModel("VLP-16 Hi-Res", _steps(-10.0, 10.0, 16), 100.0,
                          "Velodyne Puck Hi-Res datasheet 63-9318 Rev B: +-10 deg, 1.33 deg")
# Velodyne VLP-32C user manual (63-9325 Rev B), table 9-2 "laser elevation angles", 200 m.
VLP32C = SensorModel("VLP-32C", tuple(sorted((
    -25.0, -1.0, -1.667, -15.639, -11.31, 0.0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148,
    -5.333, 1.333, 0.667, -4.0, -4.667, 1.667, 1.0, -3.667, -3.333, 3.333, 2.333, -2.667, -3.0,
    7.0, 4.667, -2.333, -2.0, 15.0, 10.333, -1.333))), 200.0,
    "Velodyne VLP-32C user manual 63-9325 Rev B, vertical angles table")
# Velodyne HDL-32E datasheet (97-0038 Rev M): 32 lasers, +10.67..-30.67 deg, 1.33 deg apart, 100 m.
HDL32E = SensorModel("HDL-32E", _steps(-30.67, 10.67, 32), 100.0,
                     "Velodyne HDL-32E datasheet 97-0038 Rev M: +10.67 to -30.67 deg, 1.33 deg")
# Velodyne HDL-64E S2 datasheet: 64 lasers, +2..-24.9 deg; upper block of 32 about 1/3 deg apart
# (+2 to -8.33), lower block about 1/2 deg apart (-8.83 to -24.33); 120 m.
HDL64E = SensorModel("HDL-64E", tuple(sorted(_steps(2.0, -8.33, 32) + _steps(-8.83, -24.33, 32))),
                     120.0, "Velodyne HDL-64E S2 datasheet: +2 to -24.9 deg, ~0.4 deg")
# Ouster OS1-64 (Gen 1 datasheet, rev. 2019): 64 beams uniform over 33.2 deg (+16.6..-16.6), 120 m.
OS1_64 = SensorModel("OS1-64", _steps(-16.6, 16.6, 64), 120.0,
                     "Ouster OS1 Gen1 datasheet: 33.2 deg vertical FOV, 64 uniform beams")
# Ouster OS1-128 (Rev 6 datasheet): 128 beams uniform over 45 deg (+22.5..-22.5), 120 m.
OS1_128 = SensorModel("OS1-128", _steps(-22.5, 22.5, 128), 120.0,
                      "Ouster OS1 Rev 6 datasheet: 45 deg vertical FOV, 128 uniform beams")
# Hesai Pandar40P user manual, section 1.3 laser distribution: +15, +11, +8, +5, +3, then
# 0.33 deg steps from +2 to -6, 1 deg steps to -14, then -19 and -25; 200 m.
PANDAR40P = SensorModel("Pandar40P", tuple(sorted(
    (15.0, 11.0, 8.0, 5.0, 3.0) + _steps(2.0, -6.0, 25) + _steps(-7.0, -14.0, 8) + (-19.0, -25.0))),
    200.0, "Hesai Pandar40P user manual, laser distribution: +15 to -25 deg")
# Hesai Pandar40M user manual, laser distribution: 1 deg steps +7..+3, 0.33 deg +2..-6, 1 deg
# -7..-16; 120 m. SUSTech POINTS' sensor (the data's rings measure +7.1..-15.7 deg: this layout).
PANDAR40M = SensorModel("Pandar40M", tuple(sorted(
    _steps(7.0, 3.0, 5) + _steps(2.0, -6.0, 25) + _steps(-7.0, -16.0, 10))), 120.0,
    "Hesai Pandar40M user manual, laser distribution: +7 to -16 deg")
# Hesai Pandar64 user manual, section 1.3 laser distribution: +15, +11, +8, +5, +3, then
# 0.167 deg steps from +2 to -6, 1 deg steps to -14, then -19 and -25; 200 m.
PANDAR64 = SensorModel("Pandar64", tuple(sorted(
    (15.0, 11.0, 8.0, 5.0, 3.0) + _steps(2.0, -6.0, 49) + _steps(-7.0, -14.0, 8) + (-19.0, -25.0))),
    200.0, "Hesai Pandar64 user manual, laser distribution: +15 to -25 deg")

SENSOR_MODELS: Mapping[str, SensorModel] = {m.name: m for m in (
    VLP16, VLP16_HIRES, VLP32C, HDL32E, HDL64E, OS1_64, OS1_128, PANDAR40P, PANDAR40M, PANDAR64)}
"""The catalogue, by model name."""


def sensor_model(name: str) -> SensorModel:
    try:
        return SENSOR_MODELS[name]
    except KeyError:
        raise ValueError(f"unknown LiDAR model {name!r}; the catalogue has {sorted(SENSOR_MODELS)}") \
            from None


@dataclass(frozen=True)
class MountedSensor:
    """One LiDAR of a rig: its model and its pose in the points' frame."""

    name: str
    model: SensorModel
    position_m: tuple[float, float, float]
    """Optical centre (x, y, z) in the points' frame, m."""
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class Rig:
    """The sensors and the ego body, in the frame the points are given in."""

    name: str
    frame: str
    """What the points' frame is (e.g. ``base_link``, ``velodyne``)."""
    ground_z_m: float
    """Height of the ground under the frame's origin, m (0 in ``base_link``; minus the mounting
    height in a sensor frame)."""
    sensors: tuple[MountedSensor, ...]
    body: tuple[float, float, float, float, float, float] | None = None
    """Ego body box x_min, x_max, y_min, y_max, z_min, z_max in the points' frame, m: returns
    inside it are the car itself (the self-filter); None: the sensor cannot see the car."""
    sources: tuple[str, ...] = ()
    """Folder-name patterns (fnmatch) of the recorded sources taken with this rig."""
    vehicle_categories: tuple[str, ...] = ()
    """The source's label categories that are vehicles (the dataset's names)."""
    notes: str = ""

    @property
    def sensor_z_m(self) -> float:
        """Mean optical-centre height of the sensors in the points' frame, m."""
        return float(np.mean([s.position_m[2] for s in self.sensors]))

    @property
    def sensor_height_m(self) -> float:
        """Mean sensor height above the ground, m."""
        return self.sensor_z_m - self.ground_z_m

    @property
    def elevations_deg(self) -> tuple[float, ...]:
        """Every laser elevation of the rig's sensors (sorted, distinct), deg."""
        return tuple(sorted({e for s in self.sensors for e in s.model.elevations_deg}))


def _rig_from_dict(data: dict, where: str) -> Rig:
    try:
        sensors = tuple(MountedSensor(name=s["name"], model=sensor_model(s["model"]),
                                      position_m=tuple(float(v) for v in s["position_m"]),
                                      yaw_deg=float(s.get("yaw_deg", 0.0)))
                        for s in data["sensor"])
        body = data.get("body_m")
        return Rig(name=data["name"], frame=data["frame"], ground_z_m=float(data["ground_z_m"]),
                   sensors=sensors, body=tuple(float(v) for v in body) if body else None,
                   sources=tuple(data.get("sources", ())),
                   vehicle_categories=tuple(data.get("vehicle_categories", ())),
                   notes=data.get("notes", ""))
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{where}: not a rig description ({error})") from error


def load_rig(path: str | Path) -> Rig:
    """A rig from a TOML file (see ``r3_ops/perception/rigs/*.toml``)."""
    path = Path(path)
    with path.open("rb") as handle:
        return _rig_from_dict(tomllib.load(handle), str(path))


def shipped_rigs() -> list[Rig]:
    """Every rig file shipped in :data:`RIG_DIR`."""
    return [load_rig(p) for p in sorted(RIG_DIR.glob("*.toml"))]


def rig_for_source(folder: str | Path) -> Rig:
    """The shipped rig whose ``sources`` patterns match a recorded source's folder name."""
    name = Path(folder).name
    for rig in shipped_rigs():
        if any(fnmatch.fnmatch(name, pattern) for pattern in rig.sources):
            return rig
    raise ValueError(f"{folder}: no rig in {RIG_DIR} describes source {name!r} (give one with --rig)")


def log_rig(extrinsics: Mapping[str, np.ndarray], models: str | Path = PROJECT_RIG_FILE) -> Rig:
    """The rig of a log: its ``/tf_static`` poses (LiDAR name -> ``base_link <- sensor``, as
    :attr:`r3_ops.sources.ingest.LogIngest.extrinsics` gives them) with the sensor models and
    body of the rig file ``models`` (default: the project's car)."""
    return rig_from_extrinsics(extrinsics, load_rig(models))


def rig_from_extrinsics(extrinsics: Mapping[str, np.ndarray], models: Rig) -> Rig:
    """A rig with the sensor poses of a log's ``/tf_static`` (``base_link <- sensor frame`` 4x4
    per sensor frame) and the models and body of ``models`` (a rig file whose sensor names are
    the log's frame names; its positions are replaced)."""
    by_name = {s.name: s for s in models.sensors}
    sensors = []
    for frame, matrix in extrinsics.items():
        if frame not in by_name:
            raise ValueError(f"/tf_static frame {frame!r} has no model in rig {models.name!r} "
                             f"(it names {sorted(by_name)})")
        m = np.asarray(matrix, dtype=np.float64)
        sensors.append(MountedSensor(frame, by_name[frame].model, tuple(float(v) for v in m[:3, 3]),
                                     float(np.degrees(np.arctan2(m[1, 0], m[0, 0])))))
    return Rig(models.name, models.frame, models.ground_z_m, tuple(sensors), models.body,
               models.sources, models.vehicle_categories, models.notes)
