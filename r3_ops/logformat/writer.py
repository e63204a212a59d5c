"""The raw-log format (REFERENCE §3): one MCAP file per scenario, written by :class:`LogWriter`.

ROS 2 profile, ``ros2msg`` schemas (full texts from :mod:`r3_ops.logformat.rosmsg`), CDR messages encoded
with ``mcap-ros2-support``, zstd chunks, chunk, summary and data-section CRCs on. Every message's
``log_time`` equals its header stamp. Topics:

==========================  ==============================  ==========================================
topic                       type                            written by
==========================  ==============================  ==========================================
``/lidar/<sensor>/points``  ``sensor_msgs/msg/PointCloud2``  :meth:`LogWriter.point_cloud`
``/tf_static``              ``tf2_msgs/msg/TFMessage``       :meth:`LogWriter.tf_static`
``/ins/fix``                ``sensor_msgs/msg/NavSatFix``    :meth:`LogWriter.fix`
``/ins/imu``                ``sensor_msgs/msg/Imu``          :meth:`LogWriter.imu`
``/ins/odom``               ``nav_msgs/msg/Odometry``        :meth:`LogWriter.odom`
``/mobileye/lanes``         ``r3_msgs/msg/LaneArray``        :meth:`LogWriter.lanes`
``/ego/decision``           ``r3_msgs/msg/Decision``         :meth:`LogWriter.decision`
``/ground_truth/objects``   ``r3_msgs/msg/ObjectArray``      :meth:`LogWriter.ground_truth`
==========================  ==============================  ==========================================

The scenario's release-style ``summary.json`` dict is stored as the MCAP ``Metadata`` record
``r3.scenario``, flattened to strings (``{"location": {"FMTC": True}}`` -> ``"location.FMTC":
"true"``); :func:`flatten_summary` does the flattening.

Frames: point clouds in their sensor's frame (:data:`SENSOR_FRAMES`); ``/tf_static`` holds
``base_link`` -> sensor frame; IMU, odometry, lanes, decision and ground truth are in ``base_link``;
the fix in ``ins``. Conventions: the IMU orientation is the ENU yaw quaternion
(``yaw_enu = pi/2 - heading``, heading clockwise from north as in the release), angular velocity z
counter-clockwise positive, linear acceleration x longitudinal and y lateral (left positive).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np
from mcap.records import Schema
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set
from mcap_ros2._dynamic import EncoderFunction, serialize_dynamic

from r3_ops.logformat import rosmsg
from r3_ops.logformat.contract import (BASE_FRAME, DECISION_TOPIC, FIX_TOPIC, GROUND_TRUTH_FIELDS,
                                      GROUND_TRUTH_TOPIC, IMU_TOPIC, INS_FRAME, LANES_TOPIC,
                                      LIDAR_TOPICS, METADATA_NAME, ODOM_TOPIC, POINT_DTYPE,
                                      POINT_FIELD_TYPES, SENSOR_FRAMES, TF_TOPIC, TOPICS)


_POINT_FIELD_CODES = {np.dtype(v).kind + str(np.dtype(v).itemsize): k
                      for k, v in POINT_FIELD_TYPES.items()}

_IDENTITY_9 = [0.0] * 9
_IDENTITY_36 = [0.0] * 36


def flatten_summary(summary: Mapping[str, Any]) -> dict[str, str]:
    """A summary dict as MCAP metadata strings: nested keys joined with ``.``, booleans
    ``"true"``/``"false"``, everything else ``str()``.

    >>> flatten_summary({"data_name": "x", "n_frames": 3, "location": {"FMTC": True}})
    {'data_name': 'x', 'n_frames': '3', 'location.FMTC': 'true'}
    """
    flat: dict[str, str] = {}

    def put(prefix: str, value: Any) -> None:
        if isinstance(value, Mapping):
            for key, item in value.items():
                put(f"{prefix}.{key}" if prefix else str(key), item)
        elif isinstance(value, (bool, np.bool_)):
            flat[prefix] = "true" if value else "false"
        else:
            flat[prefix] = str(value)

    put("", summary)
    return flat


def stamp(stamp_ns: int) -> dict[str, int]:
    """``builtin_interfaces/Time`` of a nanosecond timestamp."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def header(stamp_ns: int, frame_id: str) -> dict[str, Any]:
    """``std_msgs/Header``."""
    return {"stamp": stamp(stamp_ns), "frame_id": frame_id}


def yaw_quaternion(yaw_rad: float) -> dict[str, float]:
    """``geometry_msgs/Quaternion`` of a rotation by ``yaw_rad`` about z."""
    return {"x": 0.0, "y": 0.0, "z": float(np.sin(yaw_rad / 2)), "w": float(np.cos(yaw_rad / 2))}


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` of a 3x3 rotation matrix (Shepperd's method, w >= 0)."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    candidates = np.array([trace, m[0, 0], m[1, 1], m[2, 2]])
    k = int(np.argmax(candidates))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    quaternion = np.array(q)
    quaternion /= np.linalg.norm(quaternion)
    return -quaternion if quaternion[3] < 0 else quaternion


def point_cloud2(points: np.ndarray, stamp_ns: int, frame_id: str) -> dict[str, Any]:
    """``sensor_msgs/msg/PointCloud2`` dict of a structured point array (any numeric fields,
    packed little-endian as the array's dtype lays them out; one row, ``width`` = point count)."""
    if points.dtype.names is None:
        raise ValueError(f"frame {frame_id!r}: points must be a structured array, got {points.dtype}")
    fields = []
    for name in points.dtype.names:
        field_dtype, offset = points.dtype.fields[name][:2]
        base = field_dtype.base
        code = _POINT_FIELD_CODES.get(base.kind + str(base.itemsize))
        if code is None:
            raise ValueError(f"frame {frame_id!r}: field {name!r} has dtype {base}, which "
                             f"PointCloud2 cannot carry")
        count = int(np.prod(field_dtype.shape)) if field_dtype.shape else 1
        fields.append({"name": name, "offset": int(offset), "datatype": code, "count": count})
    data = np.ascontiguousarray(points)
    big_endian = any(points.dtype.fields[n][0].base.byteorder == ">" for n in points.dtype.names)
    return {
        "header": header(stamp_ns, frame_id),
        "height": 1,
        "width": int(data.shape[0]),
        "fields": fields,
        "is_bigendian": big_endian,
        "point_step": int(points.dtype.itemsize),
        "row_step": int(points.dtype.itemsize * data.shape[0]),
        "data": data.tobytes(),
        "is_dense": bool(np.isfinite(data["x"]).all()) if "x" in points.dtype.names else True,
    }


class LogWriter:
    """One scenario's raw log (REFERENCE §3); a context manager.

    The file is written to a temporary name beside ``path`` (``.<name>.<pid>.partial``) and renamed
    into place when the ``with`` block ends without an exception; on an exception the temporary
    file is removed and ``path`` is left untouched.

    >>> import tempfile, pathlib
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "s.mcap"
    >>> with LogWriter(target, {"data_name": "s"}) as log:
    ...     log.decision(1_000_000_000, 1)
    >>> target.exists()
    True
    """

    def __init__(self, path: str | os.PathLike, summary: Mapping[str, Any], *,
                 chunk_size: int = 1024 * 1024) -> None:
        """``summary``: the release-style ``summary.json`` dict, stored as metadata
        ``r3.scenario``; ``chunk_size``: bytes of uncompressed messages per zstd chunk."""
        self.path = Path(path)
        self._temporary = self.path.with_name(f".{self.path.name}.{os.getpid()}.partial")
        self._schemas: dict[tuple[str, str], Schema] = {}
        self._encoders: dict[int, EncoderFunction] = {}
        self._channels: dict[str, int] = {}
        self._channel_schema: dict[str, int] = {}
        metadata = flatten_summary(summary)
        self._file: IO[bytes] | None = open(self._temporary, "wb")
        try:
            self._writer = McapWriter(self._file, chunk_size=chunk_size,
                                      compression=CompressionType.ZSTD, enable_crcs=True,
                                      enable_data_crcs=True)
            self._writer.start(profile="ros2", library="r3-pipeline mcap-ros2-support")
            self._writer.add_metadata(METADATA_NAME, metadata)
        except BaseException:
            self.abort()
            raise

    # ----------------------------------------------------------------------------- context manager
    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 traceback: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def close(self) -> None:
        """Finish the MCAP (summary, footer), flush to disk and rename into place."""
        if self._file is None:
            return
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self._temporary, self.path)
        except BaseException:
            self.abort()
            raise
        self._file = None

    def abort(self) -> None:
        """Discard the log: close and delete the temporary file (``path`` is not touched)."""
        if self._file is None:
            return
        self._file.close()
        self._file = None
        self._temporary.unlink(missing_ok=True)

    # ----------------------------------------------------------------------------- generic writers
    def write_ros2(self, topic: str, type_name: str, message: Mapping[str, Any], stamp_ns: int,
                   definition: str | None = None) -> None:
        """Write any ROS 2 message dict on ``topic`` (CDR) with ``log_time = stamp_ns``.

        ``definition`` defaults to :func:`r3_ops.logformat.rosmsg.definition` of ``type_name``; pass a text
        to write a type the log format does not define. One type per topic.
        """
        text = rosmsg.definition(type_name) if definition is None else definition
        key = (SchemaEncoding.ROS2, type_name)
        schema = self._schemas.get(key)
        if schema is None:
            data = text.encode()
            schema_id = self._writer.register_schema(type_name, SchemaEncoding.ROS2, data)
            schema = Schema(id=schema_id, name=type_name, encoding=SchemaEncoding.ROS2, data=data)
            self._schemas[key] = schema
            self._encoders[schema_id] = serialize_dynamic(type_name, text)[type_name]
        channel_id = self._channel(topic, schema, MessageEncoding.CDR)
        self._add(channel_id, stamp_ns, self._encoders[schema.id](message))

    def write_protobuf(self, topic: str, message: Any, stamp_ns: int) -> None:
        """Write a protobuf message (e.g. ``foxglove.PointCloud``) on ``topic``."""
        type_name = type(message).DESCRIPTOR.full_name
        key = (SchemaEncoding.Protobuf, type_name)
        schema = self._schemas.get(key)
        if schema is None:
            data = build_file_descriptor_set(type(message)).SerializeToString()
            schema_id = self._writer.register_schema(type_name, SchemaEncoding.Protobuf, data)
            schema = Schema(id=schema_id, name=type_name, encoding=SchemaEncoding.Protobuf,
                            data=data)
            self._schemas[key] = schema
        channel_id = self._channel(topic, schema, MessageEncoding.Protobuf)
        self._add(channel_id, stamp_ns, message.SerializeToString())

    def _channel(self, topic: str, schema: Schema, encoding: str) -> int:
        channel_id = self._channels.get(topic)
        if channel_id is None:
            channel_id = self._writer.register_channel(topic=topic, message_encoding=encoding,
                                                       schema_id=schema.id)
            self._channels[topic] = channel_id
            self._channel_schema[topic] = schema.id
        elif self._channel_schema[topic] != schema.id:
            raise ValueError(f"{self.path}: topic {topic!r} already carries another schema; "
                             f"cannot write {schema.name!r} on it")
        return channel_id

    def _add(self, channel_id: int, stamp_ns: int, data: bytes) -> None:
        if self._file is None:
            raise ValueError(f"{self.path}: log already closed")
        self._writer.add_message(channel_id=channel_id, log_time=int(stamp_ns),
                                 publish_time=int(stamp_ns), data=data)

    # ----------------------------------------------------------------------------- the contract's topics
    def tf_static(self, stamp_ns: int, extrinsics: Mapping[str, np.ndarray]) -> None:
        """``/tf_static``: sensor name -> 4x4 homogeneous transform ``base_link <- sensor frame``
        (maps sensor-frame points into ``base_link``; translation in m)."""
        transforms = []
        for sensor, matrix in extrinsics.items():
            if sensor not in SENSOR_FRAMES:
                raise ValueError(f"{self.path}: topic '{TF_TOPIC}': unknown sensor {sensor!r}; "
                                 f"expected one of {sorted(SENSOR_FRAMES)}")
            m = np.asarray(matrix, dtype=np.float64)
            if m.shape != (4, 4) or not np.allclose(m[3], [0, 0, 0, 1]):
                raise ValueError(f"{self.path}: topic '{TF_TOPIC}': extrinsics of {sensor!r} must "
                                 f"be a 4x4 homogeneous transform, got {m.tolist()}")
            qx, qy, qz, qw = matrix_to_quaternion(m[:3, :3])
            transforms.append({
                "header": header(stamp_ns, BASE_FRAME),
                "child_frame_id": SENSOR_FRAMES[sensor],
                "transform": {
                    "translation": {"x": float(m[0, 3]), "y": float(m[1, 3]), "z": float(m[2, 3])},
                    "rotation": {"x": float(qx), "y": float(qy), "z": float(qz), "w": float(qw)},
                },
            })
        self.write_ros2(TF_TOPIC, TOPICS[TF_TOPIC], {"transforms": transforms},
                        stamp_ns)

    def point_cloud(self, sensor: str, stamp_ns: int, points: np.ndarray) -> None:
        """``/lidar/<sensor>/points``: a :data:`POINT_DTYPE` array in the sensor's frame as a
        PointCloud2 (x, y, z, intensity float32, ring uint16, time float32 s since sweep start;
        ``point_step`` 22)."""
        if sensor not in SENSOR_FRAMES:
            raise ValueError(f"{self.path}: unknown sensor {sensor!r}; expected one of "
                             f"{sorted(SENSOR_FRAMES)}")
        if points.dtype != POINT_DTYPE:
            raise ValueError(f"{self.path}: topic '{LIDAR_TOPICS[sensor]}': points have dtype "
                             f"{points.dtype}, expected POINT_DTYPE {POINT_DTYPE}")
        self.write_ros2(LIDAR_TOPICS[sensor], TOPICS[LIDAR_TOPICS[sensor]],
                        point_cloud2(points, stamp_ns, SENSOR_FRAMES[sensor]), stamp_ns)

    def fix(self, stamp_ns: int, latitude_deg: float, longitude_deg: float,
            altitude_m: float) -> None:
        """``/ins/fix``: WGS-84 latitude and longitude (deg), altitude (m)."""
        self.write_ros2(FIX_TOPIC, TOPICS[FIX_TOPIC], {
            "header": header(stamp_ns, INS_FRAME),
            "status": {"status": 0, "service": 1},
            "latitude": float(latitude_deg), "longitude": float(longitude_deg),
            "altitude": float(altitude_m),
            "position_covariance": _IDENTITY_9, "position_covariance_type": 0,
        }, stamp_ns)

    def imu(self, stamp_ns: int, heading_rad: float, yaw_rate_rps: float, accel_lon_mps2: float,
            accel_lat_mps2: float) -> None:
        """``/ins/imu``: heading (rad, clockwise from north) stored as the ENU yaw quaternion
        (``yaw = pi/2 - heading``); yaw rate (rad/s, counter-clockwise positive) as angular
        velocity z; longitudinal / lateral acceleration (m/s^2) as linear acceleration x / y."""
        self.write_ros2(IMU_TOPIC, TOPICS[IMU_TOPIC], {
            "header": header(stamp_ns, BASE_FRAME),
            "orientation": yaw_quaternion(np.pi / 2 - float(heading_rad)),
            "orientation_covariance": _IDENTITY_9,
            "angular_velocity": {"x": 0.0, "y": 0.0, "z": float(yaw_rate_rps)},
            "angular_velocity_covariance": _IDENTITY_9,
            "linear_acceleration": {"x": float(accel_lon_mps2), "y": float(accel_lat_mps2),
                                    "z": 0.0},
            "linear_acceleration_covariance": _IDENTITY_9,
        }, stamp_ns)

    def odom(self, stamp_ns: int, speed_mps: float, lateral_speed_mps: float,
             yaw_rate_rps: float) -> None:
        """``/ins/odom``: twist in ``base_link`` (m/s forward, m/s left, rad/s counter-clockwise);
        the pose is not estimated (identity)."""
        self.write_ros2(ODOM_TOPIC, TOPICS[ODOM_TOPIC], {
            "header": header(stamp_ns, "odom"),
            "child_frame_id": BASE_FRAME,
            "pose": {"pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                              "orientation": yaw_quaternion(0.0)},
                     "covariance": _IDENTITY_36},
            "twist": {"twist": {"linear": {"x": float(speed_mps), "y": float(lateral_speed_mps),
                                           "z": 0.0},
                                "angular": {"x": 0.0, "y": 0.0, "z": float(yaw_rate_rps)}},
                      "covariance": _IDENTITY_36},
        }, stamp_ns)

    def lanes(self, stamp_ns: int, coefficients: np.ndarray) -> None:
        """``/mobileye/lanes``: (4, 4) array, row i = lane i, columns c0..c3
        (``Z = c3 X^3 + c2 X^2 + c1 X + c0``, m)."""
        c = np.asarray(coefficients, dtype=np.float64)
        if c.shape != (4, 4):
            raise ValueError(f"{self.path}: topic '{LANES_TOPIC}': coefficients must have shape "
                             f"(4, 4), got {c.shape}")
        self.write_ros2(LANES_TOPIC, TOPICS[LANES_TOPIC], {
            "header": header(stamp_ns, BASE_FRAME),
            "lanes": [{"c0": float(r[0]), "c1": float(r[1]), "c2": float(r[2]), "c3": float(r[3])}
                      for r in c],
        }, stamp_ns)

    def decision(self, stamp_ns: int, code: int) -> None:
        """``/ego/decision``: the driver's opaque decision code (int8)."""
        self.write_ros2(DECISION_TOPIC, TOPICS[DECISION_TOPIC],
                        {"header": header(stamp_ns, BASE_FRAME), "code": int(code)}, stamp_ns)

    def ground_truth(self, stamp_ns: int, objects: Mapping[str, np.ndarray]) -> None:
        """``/ground_truth/objects``: equal-length columns :data:`GROUND_TRUTH_FIELDS` (id,
        vehicle_class, parked, x, y, z, theta, v, ax, omega, l, w, h; base_link, m, rad, m/s)."""
        missing = [f for f in GROUND_TRUTH_FIELDS if f not in objects]
        if missing:
            raise ValueError(f"{self.path}: topic '{GROUND_TRUTH_TOPIC}': missing columns "
                             f"{missing}")
        lengths = {len(objects[f]) for f in GROUND_TRUTH_FIELDS}
        if len(lengths) != 1:
            raise ValueError(f"{self.path}: topic '{GROUND_TRUTH_TOPIC}': columns have different "
                             f"lengths {sorted(lengths)}")
        columns = {f: np.asarray(objects[f]).tolist() for f in GROUND_TRUTH_FIELDS}
        rows = [
            {"id": int(columns["id"][i]), "vehicle_class": str(columns["vehicle_class"][i]),
             "parked": bool(columns["parked"][i]),
             **{f: float(columns[f][i]) for f in GROUND_TRUTH_FIELDS[3:]}}
            for i in range(lengths.pop())
        ]
        self.write_ros2(GROUND_TRUTH_TOPIC, TOPICS[GROUND_TRUTH_TOPIC],
                        {"header": header(stamp_ns, BASE_FRAME), "objects": rows}, stamp_ns)
