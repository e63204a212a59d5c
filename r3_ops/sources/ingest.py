"""MCAP raw-log ingest (REFERENCE §3, issue 3): one log -> per-frame point clouds and ego states.

A **frame** is one sweep of the front-left LiDAR; frames are numbered 1, 2, ... in stamp order.
At each frame's time ``t`` (the sweep's header stamp):

- the other two LiDARs contribute their sweep nearest to ``t``, if it is within
  ``max_sensor_offset_s``; otherwise the frame is kept and flagged (``has_front_right`` /
  ``has_rear`` false);
- the INS (``/ins/fix``, ``/ins/imu``, ``/ins/odom``) is interpolated linearly between the samples
  bracketing ``t`` (the heading on the circle); when ``t`` is not bracketed by samples at most
  ``max_ins_gap_s`` apart, the nearest sample is held and the frame is incomplete;
- the lane models and the decision are the latest message stamped at or before ``t``;
- points are transformed into ``base_link`` with the extrinsics from ``/tf_static`` (composed
  along the frame tree when needed; never hard-coded);
- with ``motion_compensation`` (the default), every point is then moved from its capture time to
  the frame time (issue 12; see *Motion compensation* below).

Motion compensation. A LiDAR sweep takes 100 ms and the three sweeps of a frame start up to
``max_sensor_offset_s`` apart, so at 25 m/s the ego moves metres while a frame is captured. A
point's capture time is its sweep's header stamp plus its ``time`` field (s since the stamp) when
the cloud carries one, else the stamp itself (counted in ``sweeps_without_point_time``). The model
is planar rigid motion of ``base_link``: the speed (``/ins/odom`` ``twist.linear.x``, along
base_link x; lateral speed, pitch and roll are ignored) and the heading (``/ins/imu``
orientation, unwrapped) are interpolated linearly between INS samples (i.e. constant
acceleration and constant yaw rate between samples; held beyond the first / last sample), and
integrated on a 1 ms grid (midpoint rule) into the ego's planar pose over the frame's capture
interval. Each point's ``x``, ``y`` in ``base_link`` at its capture time is mapped to
``base_link`` at the frame time by the relative pose (``z`` unchanged). This assumes the world
is static: a vehicle that moves itself still appears where it was when it was seen (its own
motion between its capture and the frame time is not undone). The INS samples from
``max_sensor_offset_s`` before a frame until the stream has moved ``max_message_delay_s`` past
it are buffered, so ``max_message_delay_s`` must exceed ``max_sensor_offset_s`` plus
``sweep_duration_s``. Points moved are counted in ``compensated_points``.

Point clouds may be ``sensor_msgs/msg/PointCloud2`` with any field layout, point step, row step
and endianness the message declares (fields ``x``, ``y``, ``z`` required, any numeric type;
``intensity`` and ``ring`` optional, 0 when absent; ``time`` optional, any numeric type, s since
the header stamp), or ``foxglove.PointCloud`` (protobuf; its
``pose`` is applied before the extrinsics). Any other schema on a LiDAR topic is an error.

The log is read in one streaming pass in log-time order; a frame is assembled once the stream has
moved ``max_message_delay_s`` past its time, so at most a few frames and the samples around them
are buffered, whatever the log's length.

Bad input: errors name the file and the topic or frame (``ValueError``); the repairs below are
documented and counted in :attr:`LogIngest.stats`:

=============================  =================================================================
``dropped_nonfinite_points``   points with a NaN/inf coordinate or intensity are dropped
``empty_sweeps``               sweeps with no (finite) point are kept; the frame is incomplete
``duplicate_messages``         a message whose header stamp equals its topic's previous one is
                               dropped (the first is kept)
``out_of_order_messages``      a message whose header stamp is earlier than its topic's previous
                               one (in log-time order) is dropped; messages merely *written* out
                               of log-time order are put back in order by the MCAP reader and
                               need no repair
``unused_sweeps``              front-right / rear sweeps no frame was matched with
``unmatched_ground_truth``     ground-truth messages not within ``max_sensor_offset_s`` of a frame
``frames_with_nonfinite_ins``  frames whose INS values (interpolated or held) include a NaN/inf:
                               kept with those values, but incomplete (never ``complete=true``)
=============================  =================================================================

Errors: truncated file (no footer / summary), a chunk failing its CRC or its decompression, a
missing LiDAR / INS / ``/tf_static`` topic, a LiDAR topic with another schema, a cloud without
``x``/``y``/``z`` or with a layout its data does not fill, a cloud whose frame has no transform to
``base_link``, a log without the ``r3.scenario`` metadata.
"""

from __future__ import annotations

import math
import os
import struct
import sys
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, NamedTuple

import numba
import numpy as np
import pyarrow as pa
import zstandard
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from r3_ops.core.categories import check_scenario_name
from r3_ops.core.schemas import EGO_STATES, GROUND_TRUTH, LANE_COLUMNS, POINT_CLOUDS
from r3_ops.logformat.contract import (BASE_FRAME, DECISION_TOPIC, FIX_TOPIC, GROUND_TRUTH_TOPIC,
                                      IMU_TOPIC, LANES_TOPIC, LIDAR_TOPICS, METADATA_NAME,
                                      ODOM_TOPIC, POINT_FIELD_TYPES, SENSOR_FRAMES, SENSORS,
                                      TF_TOPIC, TOPICS)
from r3_ops.config.sources import IngestConfig

MAGIC = b"\x89MCAP0\r\n"
_NATIVE = "<" if sys.byteorder == "little" else ">"

POINT_CLOUD2_SCHEMAS = frozenset({"sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2"})
FOXGLOVE_SCHEMA = "foxglove.PointCloud"

def _accepted(topic: str) -> frozenset[str]:
    """The contract's type of ``topic`` and its ROS 1 style spelling (``pkg/Name``)."""
    name = TOPICS[topic]
    return frozenset({name, name.replace("/msg/", "/")})


INS_SCHEMAS: dict[str, frozenset[str]] = {t: _accepted(t) for t in (FIX_TOPIC, IMU_TOPIC, ODOM_TOPIC)}
OPTIONAL_SCHEMAS: dict[str, frozenset[str]] = {
    t: frozenset({TOPICS[t]}) for t in (LANES_TOPIC, DECISION_TOPIC, GROUND_TRUTH_TOPIC)}
TF_SCHEMAS = _accepted(TF_TOPIC)

# foxglove.PackedElementField.NumericType -> numpy type (little-endian)
FOXGLOVE_TYPES: dict[int, str] = {1: "u1", 2: "i1", 3: "u2", 4: "i2", 5: "u4", 6: "i4", 7: "f4",
                                  8: "f8"}

INTENSITY_NAMES = ("intensity", "i", "reflectivity")
RING_NAMES = ("ring", "laser_id", "channel")
TIME_NAME = "time"
"""The per-point capture time field, s since the cloud's stamp (Velodyne driver convention)."""

_GRID_NS = 1_000_000
"""Step of the ego-motion integration grid, ns (1 ms: at 25 m/s and 1 rad/s the midpoint rule's
position error over 150 ms is far below a millimetre)."""

STAT_KEYS: tuple[str, ...] = (
    "frames", "points", "incomplete_frames", "dropped_nonfinite_points", "empty_sweeps",
    "duplicate_messages", "out_of_order_messages", "frames_without_front_right",
    "frames_without_rear", "frames_without_lanes", "frames_without_ins", "unused_sweeps",
    "ground_truth_objects", "unmatched_ground_truth", "messages", "bytes",
    "frames_with_nonfinite_ins", "compensated_points", "sweeps_without_point_time",
)


class Sweep(NamedTuple):
    """One decoded LiDAR sweep in ``base_link``, non-finite points already dropped."""

    stamp_ns: int
    x: np.ndarray          # (n,) float32, m, base_link
    y: np.ndarray
    z: np.ndarray
    intensity: np.ndarray  # (n,) float32
    ring: np.ndarray       # (n,) uint16
    time: np.ndarray | None = None  # (n,) float32 s since stamp_ns; None: no per-point time


class Cloud(NamedTuple):
    """A decoded point cloud in its own frame (before the extrinsics): strided views into the
    message's data, native byte order, their declared numeric types."""

    frame_id: str
    stamp_ns: int
    x: np.ndarray          # (n,) m
    y: np.ndarray
    z: np.ndarray
    intensity: np.ndarray  # (n,), zeros when the cloud has no intensity field
    ring: np.ndarray       # (n,), zeros when the cloud has no ring field
    pose: np.ndarray | None  # 4x4 cloud origin in frame_id (foxglove.PointCloud), else None
    time: np.ndarray | None = None  # (n,) float32 s since stamp_ns, None without a time field


def _signature(coordinate: Any) -> Any:
    """Kernel signature: read-only strided inputs (views into message bytes), writable outputs."""
    t = numba.types

    def read(dtype: Any) -> Any:
        return t.Array(dtype, 1, "A", readonly=True)

    out32 = t.Array(t.float32, 1, "C")
    return t.int64(read(coordinate), read(coordinate), read(coordinate), read(t.float32),
                   read(t.uint16), read(t.float32), t.Array(t.float64, 2, "C", readonly=True),
                   out32, out32, out32, out32, t.Array(t.uint16, 1, "C"), out32)


@numba.njit([_signature(numba.types.float32), _signature(numba.types.float64)], cache=True,
            nogil=True)
def _transform_finite(x, y, z, intensity, ring, time, m, out_x, out_y, out_z, out_i, out_r,  # noqa: PLR0913
                      out_t):
    """Transform points with the 4x4 ``m`` (float64 arithmetic, float32 results), keeping only
    points whose coordinates and intensity are finite (with their ring and time); returns how
    many were kept."""
    kept = 0
    for k in range(x.shape[0]):
        px, py, pz = np.float64(x[k]), np.float64(y[k]), np.float64(z[k])
        qx = np.float32(m[0, 0] * px + m[0, 1] * py + m[0, 2] * pz + m[0, 3])
        qy = np.float32(m[1, 0] * px + m[1, 1] * py + m[1, 2] * pz + m[1, 3])
        qz = np.float32(m[2, 0] * px + m[2, 1] * py + m[2, 2] * pz + m[2, 3])
        qi = np.float32(intensity[k])
        if np.isfinite(qx) and np.isfinite(qy) and np.isfinite(qz) and np.isfinite(qi):
            out_x[kept] = qx
            out_y[kept] = qy
            out_z[kept] = qz
            out_i[kept] = qi
            out_r[kept] = np.uint16(ring[k])
            out_t[kept] = time[k]
            kept += 1
    return kept


# --------------------------------------------------------------------------------------- decoding
def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def quaternion_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """3x3 rotation matrix of a quaternion (normalised first)."""
    q = np.array([x, y, z, w], dtype=np.float64)
    norm = np.linalg.norm(q)
    if not norm > 0 or not np.isfinite(norm):
        raise ValueError(f"quaternion {q.tolist()} cannot be normalised")
    x, y, z, w = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _transform(translation: Any, rotation: Any) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quaternion_matrix(rotation.x, rotation.y, rotation.z, rotation.w)
    m[:3, 3] = (translation.x, translation.y, translation.z)
    return m


def _fields(data: bytes, n_rows: int, n_cols: int, row_step: int, point_step: int,
            fields: dict[str, tuple[int, str]], byteorder: str, where: str) -> dict[str, np.ndarray]:
    """Strided views of the named fields (offset, numpy type) of packed point records."""
    if point_step <= 0 and n_rows * n_cols > 0:
        raise ValueError(f"{where}: point step {point_step} must be > 0")
    for name, (offset, kind) in fields.items():
        if offset < 0 or offset + np.dtype(kind).itemsize > point_step:
            raise ValueError(f"{where}: field {name!r} at offset {offset} ({kind}) does not fit "
                             f"in the point step {point_step}")
    if n_rows * n_cols == 0:
        return {name: np.empty(0, dtype=byteorder + kind) for name, (_, kind) in fields.items()}
    if row_step < n_cols * point_step:
        raise ValueError(f"{where}: row step {row_step} < width {n_cols} x point step {point_step}")
    needed = (n_rows - 1) * row_step + n_cols * point_step
    if len(data) < needed:
        raise ValueError(f"{where}: data has {len(data)} bytes, the layout needs {needed} "
                         f"({n_rows} x {n_cols} points, point step {point_step}, row step "
                         f"{row_step})")
    buffer = np.frombuffer(data, dtype=np.uint8)
    out = {}
    for name, (offset, kind) in fields.items():
        view = np.ndarray(shape=(n_rows, n_cols), dtype=np.dtype(byteorder + kind), buffer=buffer,
                          offset=offset, strides=(row_step, point_step))
        out[name] = view.reshape(-1)
    return out


def _assemble(where: str, frame_id: str, stamp_ns: int, available: dict[str, tuple[int, str]],
              data: bytes, n_rows: int, n_cols: int, row_step: int, point_step: int,
              byteorder: str, pose: np.ndarray | None) -> Cloud:
    missing = [axis for axis in "xyz" if axis not in available]
    if missing:
        raise ValueError(f"{where}: point cloud has no field {missing} (fields: "
                         f"{sorted(available)})")
    wanted = {axis: available[axis] for axis in "xyz"}
    intensity_name = next((n for n in INTENSITY_NAMES if n in available), None)
    ring_name = next((n for n in RING_NAMES if n in available), None)
    if intensity_name:
        wanted["intensity"] = available[intensity_name]
    if ring_name:
        wanted["ring"] = available[ring_name]
    if TIME_NAME in available:
        wanted["time"] = available[TIME_NAME]
    views = _fields(data, n_rows, n_cols, row_step, point_step, wanted, byteorder, where)
    if byteorder != _NATIVE:
        views = {name: view.astype(view.dtype.newbyteorder("=")) for name, view in views.items()}
    n = n_rows * n_cols
    coordinate = np.float32 if all(views[a].dtype == np.float32 for a in "xyz") else np.float64
    xyz = [_readonly(views[a], coordinate) for a in "xyz"]
    intensity = _readonly(views["intensity"] if intensity_name else np.zeros(n), np.float32)
    ring = _readonly(views["ring"] if ring_name else np.zeros(n), np.uint16)
    time = _readonly(views["time"], np.float32) if "time" in views else None
    return Cloud(frame_id, stamp_ns, *xyz, intensity, ring, pose, time)


def _readonly(view: np.ndarray, dtype: Any) -> np.ndarray:
    """``view`` as ``dtype`` (no copy when it already is), read-only, for the numba kernel."""
    if view.dtype != dtype:
        view = view.astype(dtype)
    if view.flags.writeable:
        view = view.view()
        view.flags.writeable = False
    return view


def decode_point_cloud2(message: Any, where: str) -> Cloud:
    """A decoded ``sensor_msgs/msg/PointCloud2`` (any layout it declares) as a :class:`Cloud`.

    ``where`` names the file and topic in error messages."""
    available: dict[str, tuple[int, str]] = {}
    for field in message.fields:
        kind = POINT_FIELD_TYPES.get(int(field.datatype))
        if kind is None:
            raise ValueError(f"{where}: field {field.name!r} has unknown PointField datatype "
                             f"{field.datatype}")
        available.setdefault(field.name, (int(field.offset), kind))
    return _assemble(where, message.header.frame_id, _stamp_ns(message.header.stamp), available,
                     message.data, int(message.height), int(message.width), int(message.row_step),
                     int(message.point_step), ">" if message.is_bigendian else "<", None)


def decode_foxglove_point_cloud(message: Any, where: str) -> Cloud:
    """A decoded ``foxglove.PointCloud`` (protobuf) as a :class:`Cloud` (its pose kept)."""
    available: dict[str, tuple[int, str]] = {}
    for field in message.fields:
        kind = FOXGLOVE_TYPES.get(int(field.type))
        if kind is None:
            raise ValueError(f"{where}: field {field.name!r} has unknown numeric type {field.type}")
        available.setdefault(field.name, (int(field.offset), kind))
    stride = int(message.point_stride)
    data = message.data
    if stride <= 0:
        raise ValueError(f"{where}: point stride {stride} must be > 0")
    if len(data) % stride:
        raise ValueError(f"{where}: data length {len(data)} is not a multiple of the point stride "
                         f"{stride}")
    n = len(data) // stride
    pose = None
    if message.HasField("pose"):
        pose = _transform(message.pose.position, message.pose.orientation)
    stamp_ns = int(message.timestamp.seconds) * 1_000_000_000 + int(message.timestamp.nanos)
    return _assemble(where, message.frame_id, stamp_ns, available, data, 1, n, n * stride, stride,
                     "<", pose)


# --------------------------------------------------------------------------------------- frame tree
class FrameTree:
    """Static transforms from ``/tf_static``: ``transform(frame)`` is ``base_link <- frame``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._parent: dict[str, tuple[str, np.ndarray]] = {}
        self._cache: dict[str, np.ndarray] = {BASE_FRAME: np.eye(4)}

    def add(self, message: Any) -> None:
        for t in message.transforms:
            parent, child = t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/")
            self._parent[child] = (parent, _transform(t.transform.translation,
                                                      t.transform.rotation))

    def transform(self, frame: str, where: str) -> np.ndarray:
        frame = frame.lstrip("/")
        cached = self._cache.get(frame)
        if cached is not None:
            return cached
        chain, node = [], frame
        while node != BASE_FRAME:
            if node not in self._parent or len(chain) > len(self._parent):
                raise ValueError(f"{where}: no transform from frame {frame!r} to {BASE_FRAME!r} "
                                 f"in {TF_TOPIC} (it has children "
                                 f"{sorted(self._parent)})")
            parent, m = self._parent[node]
            chain.append(m)
            node = parent
        result = np.eye(4)
        for m in reversed(chain):
            result = result @ m
        self._cache[frame] = result
        return result


# --------------------------------------------------------------------------------------- ingest
def _heading_from_quaternion(q: Any) -> float:
    """Heading clockwise from north in [0, 2 pi) of an ENU orientation quaternion."""
    yaw_enu = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
    return (math.pi / 2 - yaw_enu) % (2 * math.pi)


# INS sample vectors: fix (lat, lon); imu (heading, yaw rate, accel lon, accel lat); odom (speed)
_INS_COLUMNS = {
    FIX_TOPIC: ("latitude_deg", "longitude_deg"),
    IMU_TOPIC: ("heading_rad", "yaw_rate_rps", "accel_lon_mps2", "accel_lat_mps2"),
    ODOM_TOPIC: ("speed_mps",),
}
_CIRCULAR = {"heading_rad"}
_EGO_INS_ORDER = ("latitude_deg", "longitude_deg", "heading_rad", "speed_mps", "accel_lon_mps2",
                  "accel_lat_mps2", "yaw_rate_rps")  # EGO_STATES column order


def _ins_values(topic: str, message: Any) -> tuple[float, ...]:
    if topic == FIX_TOPIC:
        return (float(message.latitude), float(message.longitude))
    if topic == IMU_TOPIC:
        return (_heading_from_quaternion(message.orientation), float(message.angular_velocity.z),
                float(message.linear_acceleration.x), float(message.linear_acceleration.y))
    return (float(message.twist.twist.linear.x),)


def _interpolate(samples: deque, t: int, max_gap_ns: int, circular: tuple[bool, ...]
                 ) -> tuple[tuple[float, ...], bool]:
    """Samples ``(stamp, values)`` at time ``t``: linear interpolation (angles on the circle)
    when bracketed by samples at most ``max_gap_ns`` apart, else the nearest sample held."""
    if not samples:
        return (math.nan,) * len(circular), False
    before = after = None
    for stamp, values in samples:
        if stamp <= t:
            before = (stamp, values)
        else:
            after = (stamp, values)
            break
    if before is not None and (before[0] == t):
        return before[1], True
    if before is None or after is None:
        nearest = before if after is None else after
        return nearest[1], False
    (t0, v0), (t1, v1) = before, after
    alpha = (t - t0) / (t1 - t0)
    out = []
    for a, b, is_angle in zip(v0, v1, circular):
        if is_angle:
            delta = (b - a + math.pi) % (2 * math.pi) - math.pi
            out.append((a + alpha * delta) % (2 * math.pi))
        else:
            out.append(a + alpha * (b - a))
    return tuple(out), (t1 - t0) <= max_gap_ns


def _latest(samples: deque, t: int) -> Any:
    value = None
    for stamp, item in samples:
        if stamp > t:
            break
        value = item
    return value


def _prune_keep_last_before(samples: deque, threshold: int) -> None:
    """Drop samples no future frame (time >= threshold) can need: keep the last one at or before
    the threshold and everything after it."""
    while len(samples) >= 2 and samples[1][0] <= threshold:
        samples.popleft()


def _ins_series(samples: deque, column: int) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (ns, int64) and one value column (float64) of buffered INS samples."""
    stamps = np.fromiter((stamp for stamp, _ in samples), np.int64, len(samples))
    values = np.fromiter((v[column] for _, v in samples), np.float64, len(samples))
    return stamps, values


def planar_motion(t_ns: np.ndarray, t_ref_ns: int, heading: tuple[np.ndarray, np.ndarray],
                  speed: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, ...]:
    """The planar pose of ``base_link`` at times ``t_ns`` in ``base_link`` at ``t_ref_ns``:
    ``(x, y, yaw)`` arrays (m, m, rad ccw), from INS ``heading`` (stamps ns, rad cw from north)
    and ``speed`` (stamps ns, m/s) samples, both interpolated linearly (the heading unwrapped;
    held beyond the samples) and integrated on a :data:`_GRID_NS` grid (module docs)."""
    lo, hi = min(int(t_ns.min()), t_ref_ns), max(int(t_ns.max()), t_ref_ns)
    grid = (np.linspace(lo, hi, (hi - lo) // _GRID_NS + 2) - t_ref_ns) / 1e9  # s from t_ref
    yaw = -np.interp(grid, (heading[0] - t_ref_ns) / 1e9, np.unwrap(heading[1]))
    v = np.interp(grid, (speed[0] - t_ref_ns) / 1e9, speed[1])
    yaw_mid, v_mid, dt = (yaw[1:] + yaw[:-1]) / 2, (v[1:] + v[:-1]) / 2, np.diff(grid)
    gx = np.concatenate([[0.0], np.cumsum(v_mid * np.cos(yaw_mid) * dt)])
    gy = np.concatenate([[0.0], np.cumsum(v_mid * np.sin(yaw_mid) * dt)])
    t = (t_ns - t_ref_ns) / 1e9
    ref = [np.interp(0.0, grid, g) for g in (gx, gy, yaw)]
    dx, dy = np.interp(t, grid, gx) - ref[0], np.interp(t, grid, gy) - ref[1]
    c, s = math.cos(ref[2]), math.sin(ref[2])
    return c * dx + s * dy, -s * dx + c * dy, np.interp(t, grid, yaw) - ref[2]


def compensate_sweep(sweep: Sweep, t_ref_ns: int, heading: tuple[np.ndarray, np.ndarray],
                     speed: tuple[np.ndarray, np.ndarray]) -> Sweep:
    """``sweep`` with every point moved from its capture time (stamp + ``time``, or the stamp
    without a time field; a non-finite time counts as 0) to ``base_link`` at ``t_ref_ns``."""
    if sweep.time is None:
        t_ns = np.array([sweep.stamp_ns], np.int64)
    else:
        offset = np.where(np.isfinite(sweep.time), sweep.time, 0.0).astype(np.float64)
        t_ns = sweep.stamp_ns + np.round(offset * 1e9).astype(np.int64)
    if len(t_ns) == 0:
        return sweep
    tx, ty, yaw = planar_motion(t_ns, t_ref_ns, heading, speed)
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = sweep.x.astype(np.float64), sweep.y.astype(np.float64)
    return sweep._replace(x=(tx + c * x - s * y).astype(np.float32),
                          y=(ty + s * x + c * y).astype(np.float32))


def on_grid(values: np.ndarray, per_m: float) -> np.ndarray:
    """Coordinates (m) rounded to the grid of ``1 / per_m`` m (``IngestConfig.position_quantum_m``),
    float32. In float32 throughout, with no float64 copy of the frame: for a power-of-two grid
    (the default) scaling and rounding are exact there below 2^24 grid steps (16 km); another grid
    may round a value lying within a float32 ulp of a half step to the other neighbour."""
    scaled = np.asarray(values, dtype=np.float32) * np.float32(per_m)
    return np.rint(scaled, out=scaled) / np.float32(per_m)


def capture_dt_us(sweep: Sweep, t_ref_ns: int) -> np.ndarray:
    """Each point's capture time in whole us after ``t_ref_ns`` (int32; a VLP-16 fires a laser
    every 2.3 us): the sweep's stamp plus the point's ``time`` (a non-finite time counts as 0, as
    in :func:`compensate_sweep`), or the stamp alone for a cloud without a time field.
    Compensation moves where a point is, never when it was seen: a moving object's returns stay
    where the object was at this time."""
    base_us = (sweep.stamp_ns - t_ref_ns) / 1e3
    if sweep.time is None:
        return np.full(len(sweep.x), round(base_us), np.int32)
    offset = np.where(np.isfinite(sweep.time), sweep.time, 0.0).astype(np.float64)
    return np.rint(base_us + offset * 1e6).astype(np.int32)


def _string_column(value: str, n: int) -> pa.Array:
    encoded = value.encode()
    offsets = np.arange(n + 1, dtype=np.int32) * len(encoded)
    return pa.StringArray.from_buffers(n, pa.py_buffer(offsets), pa.py_buffer(encoded * n))


def _objects(message: Any) -> dict[str, np.ndarray]:
    """The columns of one ``/ground_truth/objects`` message."""
    objects = message.objects
    columns: dict[str, np.ndarray] = {
        "id": np.array([o.id for o in objects], dtype=np.int64),
        "vehicle_class": np.array([o.vehicle_class for o in objects], dtype=object),
        "parked": np.array([o.parked for o in objects], dtype=bool),
    }
    for name in ("x", "y", "z", "theta", "v", "ax", "omega", "l", "w", "h"):
        columns[name] = np.array([getattr(o, name) for o in objects], dtype=np.float64)
    return columns


class FrameAssembler:
    """Frame assembly (module docs) over a stream of in-order, decoded samples.

    Feed it every sample with the ``add_*`` methods in log-time order; :meth:`due` yields the
    frames whose time the stream has left ``max_message_delay_s`` behind, :meth:`prune` drops
    what no later frame can use, :meth:`finish` yields the rest. Counts go into ``stats`` (the
    keys of :data:`STAT_KEYS`). Usable on its own, e.g. on hand-made samples in a test.
    """

    def __init__(self, scenario: str, config: IngestConfig, stats: dict[str, int]) -> None:
        self.scenario = scenario
        self.stats = stats
        self._offset_ns = round(config.max_sensor_offset_s * 1e9)
        self._delay_ns = round(config.max_message_delay_s * 1e9)
        self._gap_ns = round(config.max_ins_gap_s * 1e9)
        self._compensate = config.motion_compensation
        self._grid = 1.0 / config.position_quantum_m
        self._reference_topic = LIDAR_TOPICS[SENSORS[0]]
        self._other_topics = [LIDAR_TOPICS[s] for s in SENSORS[1:]]
        self._pending: deque[Sweep] = deque()
        self._others: dict[str, deque[Sweep]] = {t: deque() for t in self._other_topics}
        self._ins: dict[str, deque] = {t: deque() for t in INS_SCHEMAS}
        self._lanes: deque = deque()
        self._decisions: deque = deque()
        self._truth: deque = deque()
        self._used: set[tuple[str, int]] = set()
        self._ego_rows: list[tuple] = []
        self._truth_parts: list[dict[str, np.ndarray]] = []
        self._frame = 0
        self._first_ns: int | None = None
        self._last_reference_ns: int | None = None
        self._circular = {t: tuple(c in _CIRCULAR for c in cols) for t, cols in _INS_COLUMNS.items()}
        self._scenario_column = _string_column(scenario, 0)  # grown on demand, sliced per frame

    # ----------------------------------------------------------------------------- input
    def add_sweep(self, topic: str, sweep: Sweep) -> None:
        """A LiDAR sweep in ``base_link``; the reference LiDAR's sweeps start frames."""
        if topic == self._reference_topic:
            self._pending.append(sweep)
            self._last_reference_ns = sweep.stamp_ns
        else:
            self._others[topic].append(sweep)

    def add_ins(self, topic: str, stamp_ns: int, values: tuple[float, ...]) -> None:
        self._ins[topic].append((stamp_ns, values))

    def add_lanes(self, stamp_ns: int, coefficients: tuple[float, ...]) -> None:
        """Four lanes' c0..c3, lane by lane (16 values)."""
        self._lanes.append((stamp_ns, coefficients))

    def add_decision(self, stamp_ns: int, code: int) -> None:
        self._decisions.append((stamp_ns, code))

    def add_ground_truth(self, stamp_ns: int, objects: dict[str, np.ndarray]) -> None:
        self._truth.append((stamp_ns, objects))

    # ----------------------------------------------------------------------------- output
    def due(self, now_ns: int) -> Iterator[pa.Table]:
        """The frames whose time lies more than the message delay before ``now_ns``."""
        while self._pending and now_ns - self._pending[0].stamp_ns > self._delay_ns:
            yield self._assemble(self._pending.popleft())
            self.prune(now_ns)

    def finish(self, now_ns: int | None) -> Iterator[pa.Table]:
        """Every pending frame; then counts what no frame used. Ends the stream."""
        while self._pending:
            yield self._assemble(self._pending.popleft())
            self.prune(now_ns)
        for topic, buffer in self._others.items():
            self.stats["unused_sweeps"] += sum((topic, s.stamp_ns) not in self._used
                                               for s in buffer)
        self.stats["unmatched_ground_truth"] += sum((GROUND_TRUTH_TOPIC, s) not in self._used
                                                    for s, _ in self._truth)
        self.stats["frames"] = self._frame

    def ego_states(self) -> pa.Table:
        """The ``EGO_STATES`` rows of the frames assembled so far."""
        names = [f.name for f in EGO_STATES if f.name != "scenario"]
        rows = self._ego_rows
        columns = list(zip(*rows)) if rows else [[] for _ in names]
        arrays = [pa.array([self.scenario] * len(rows), pa.string())]
        for name, values in zip(names, columns):
            arrays.append(pa.array(list(values), type=EGO_STATES.field(name).type))
        return pa.Table.from_arrays(arrays, schema=EGO_STATES)

    def ground_truth(self) -> pa.Table:
        """The ``GROUND_TRUTH`` rows matched to the frames assembled so far."""
        parts = self._truth_parts
        if not parts:
            return GROUND_TRUTH.empty_table()
        n = sum(len(p["id"]) for p in parts)
        arrays = [pa.array([self.scenario] * n, pa.string())]
        for field in GROUND_TRUTH:
            if field.name == "scenario":
                continue
            values = np.concatenate([p[field.name] for p in parts])
            arrays.append(pa.array(values.tolist() if values.dtype == object else values,
                                   type=field.type))
        return pa.Table.from_arrays(arrays, schema=GROUND_TRUTH)

    # ----------------------------------------------------------------------------- assembly
    def _horizon(self, now_ns: int) -> int:
        """Earliest frame time any future or pending frame can have."""
        if self._pending:
            return self._pending[0].stamp_ns
        lower = now_ns - self._delay_ns
        if self._last_reference_ns is not None:
            lower = max(lower, self._last_reference_ns + 1)
        return lower

    def prune(self, now_ns: int) -> None:
        """Drop the samples no pending or future frame can use (counting unused ones)."""
        h = self._horizon(now_ns)
        for topic, buffer in self._others.items():
            while buffer and buffer[0].stamp_ns < h - self._offset_ns:
                if (topic, buffer[0].stamp_ns) not in self._used:
                    self.stats["unused_sweeps"] += 1
                self._used.discard((topic, buffer.popleft().stamp_ns))
        ins_horizon = h - self._offset_ns if self._compensate else h  # sweeps start before h
        for buffer in self._ins.values():
            _prune_keep_last_before(buffer, ins_horizon)
        for buffer in (self._lanes, self._decisions):
            _prune_keep_last_before(buffer, h)
        while self._truth and self._truth[0][0] < h - self._offset_ns:
            key = (GROUND_TRUTH_TOPIC, self._truth.popleft()[0])
            if key not in self._used:
                self.stats["unmatched_ground_truth"] += 1
            self._used.discard(key)

    def _nearest(self, items, t: int):
        """The item of ``(stamp_ns, ...)`` tuples nearest to ``t`` within the sensor offset."""
        best = None
        for item in items:
            dt = abs(item[0] - t)
            if dt <= self._offset_ns and (best is None or dt < abs(best[0] - t)):
                best = item
        return best

    def _assemble(self, sweep: Sweep) -> pa.Table:
        t = sweep.stamp_ns
        self._frame += 1
        if self._first_ns is None:
            self._first_ns = t
        parts = [(0, sweep)]
        for index, topic in enumerate(self._other_topics, start=1):
            best = self._nearest(self._others[topic], t)
            if best is not None:
                self._used.add((topic, best.stamp_ns))
                parts.append((index, best))
        has = [any(i == index for i, _ in parts) for index in range(1, len(SENSORS))]
        self._ego_rows.append(self._ego_row(t, has, all(len(s.intensity) for _, s in parts)))
        nearest_truth = self._nearest(self._truth, t)
        if nearest_truth is not None:
            self._used.add((GROUND_TRUTH_TOPIC, nearest_truth[0]))
            objects = nearest_truth[1]
            self._truth_parts.append({"frame": np.full(len(objects["id"]), self._frame, np.int32),
                                      **objects})
            self.stats["ground_truth_objects"] += len(objects["id"])
        if self._compensate:
            parts = self._compensated(parts, t)
        return self._points(parts, t)

    def _compensated(self, parts: list[tuple[int, Sweep]], t: int) -> list[tuple[int, Sweep]]:
        """The sweeps moved to ``base_link`` at the frame time ``t`` (module docs); unchanged
        without INS heading or speed samples (the frame is incomplete then anyway)."""
        self.stats["sweeps_without_point_time"] += sum(s.time is None for _, s in parts)
        imu, odom = self._ins[IMU_TOPIC], self._ins[ODOM_TOPIC]
        if not imu or not odom:
            return parts
        heading, speed = _ins_series(imu, 0), _ins_series(odom, 0)
        if not (np.isfinite(heading[1]).all() and np.isfinite(speed[1]).all()):
            return parts
        self.stats["compensated_points"] += sum(len(s.x) for _, s in parts)
        return [(i, compensate_sweep(s, t, heading, speed)) for i, s in parts]

    def _ego_row(self, t: int, has: list[bool], nonempty: bool) -> tuple:
        """The frame's ``EGO_STATES`` row (without the scenario), counting what it lacks."""
        stats = self.stats
        ins_values: dict[str, float] = {}
        ins_ok = True
        for topic, cols in _INS_COLUMNS.items():
            values, ok = _interpolate(self._ins[topic], t, self._gap_ns, self._circular[topic])
            ins_values.update(zip(cols, values))
            ins_ok &= ok
        finite = all(math.isfinite(v) for v in ins_values.values())
        lane = _latest(self._lanes, t)
        decision = _latest(self._decisions, t)
        complete = all(has) and lane is not None and ins_ok and finite and nonempty
        stats["frames_with_nonfinite_ins"] += ins_ok and not finite
        stats["frames_without_front_right"] += not has[0]
        stats["frames_without_rear"] += not has[1]
        stats["frames_without_lanes"] += lane is None
        stats["frames_without_ins"] += not ins_ok
        stats["incomplete_frames"] += not complete
        lane_values = lane if lane is not None else (None,) * len(LANE_COLUMNS)
        deviation = (lane[0] + lane[4]) / 2 if lane is not None else None
        return (self._frame, (t - self._first_ns) / 1e9,
                *(ins_values[c] for c in _EGO_INS_ORDER), *lane_values,
                deviation, decision, has[0], has[1], lane is not None, complete)

    def _points(self, parts: list[tuple[int, Sweep]], t: int) -> pa.Table:
        """The frame's ``POINT_CLOUDS`` table: the sweeps' points, sensor by sensor, each with its
        capture time relative to the frame time ``t`` (:func:`capture_dt_us`)."""
        n = sum(len(s.intensity) for _, s in parts)
        self.stats["points"] += n
        if n > len(self._scenario_column):
            self._scenario_column = _string_column(self.scenario, 2 * n)
        columns = [
            self._scenario_column.slice(0, n),
            pa.array(np.full(n, self._frame, dtype=np.int32)),
            pa.array(np.repeat(np.array([i for i, _ in parts], np.uint8),
                               [len(s.intensity) for _, s in parts])),
            *(pa.array(on_grid(np.concatenate([getattr(s, c) for _, s in parts]), self._grid))
              for c in ("x", "y", "z")),
            *(pa.array(np.concatenate([getattr(s, c) for _, s in parts]))
              for c in ("intensity", "ring")),
            pa.array(np.concatenate([capture_dt_us(s, t) for _, s in parts])),
        ]
        return pa.Table.from_arrays(columns, schema=POINT_CLOUDS)


class LogIngest:
    """One MCAP log being ingested; see the module docs for the frame assembly rules.

    ``summary``, ``scenario`` and the extrinsics are read on opening (cheap: metadata, summary and
    the ``/tf_static`` chunk); :meth:`frames` then streams the log once. ``ego_states``,
    ``ground_truth`` and ``stats`` are complete after :meth:`frames` is exhausted.
    """

    def __init__(self, path: str | os.PathLike, config: IngestConfig = IngestConfig()) -> None:
        self.path = Path(path)
        self.config = config
        self._file: IO[bytes] = open(self.path, "rb")
        try:
            self._open()
        except BaseException:
            self._file.close()
            raise
        self.ego_states: pa.Table = EGO_STATES.empty_table()
        self.ground_truth: pa.Table = GROUND_TRUTH.empty_table()
        self.stats: dict[str, int] = dict.fromkeys(STAT_KEYS, 0)
        self._consumed = False

    @property
    def extrinsics(self) -> dict[str, np.ndarray]:
        """LiDAR name -> 4x4 ``base_link <- sensor frame`` from the log's ``/tf_static`` (where
        its sensors are mounted; the rig the detector is configured for)."""
        return {name: self.tree.transform(SENSOR_FRAMES[name], f"{self.path}: LiDAR {name!r}")
                for name in SENSORS}

    def close(self) -> None:
        """Close the file (done automatically when :meth:`frames` ends)."""
        self._file.close()

    def __enter__(self) -> LogIngest:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ----------------------------------------------------------------------------- opening
    def _open(self) -> None:
        self._check_magic()
        self._reader = SeekingReader(
            self._file, validate_crcs=True,
            decoder_factories=[Ros2DecoderFactory(), ProtobufDecoderFactory()])
        try:
            summary = self._reader.get_summary()
        except (McapError, ValueError, EOFError) as error:
            raise ValueError(f"{self.path}: corrupt or truncated MCAP summary section: "
                             f"{error}") from error
        if summary is None or not summary.chunk_indexes:
            raise ValueError(f"{self.path}: MCAP file has no summary / chunk index (not written "
                             f"by a finished chunked writer)")
        self._summary = summary
        self.summary: dict[str, str] = self._read_metadata()
        if "data_name" not in self.summary:
            raise ValueError(f"{self.path}: metadata {METADATA_NAME!r} has no 'data_name'")
        try:
            self.scenario: str = check_scenario_name(self.summary["data_name"])
        except ValueError as error:
            raise ValueError(f"{self.path}: metadata {METADATA_NAME!r}: {error}") from error
        self._check_topics(summary)
        self._read_extrinsics()

    def _check_magic(self) -> None:
        """The leading and closing MCAP magic (a missing closing one: an unfinished log)."""
        size = self.path.stat().st_size
        self._file.seek(0)
        head = self._file.read(len(MAGIC))
        if head != MAGIC:
            raise ValueError(f"{self.path}: not an MCAP file (bad leading magic {head!r})")
        self._file.seek(max(0, size - len(MAGIC)))
        if size < 2 * len(MAGIC) or self._file.read(len(MAGIC)) != MAGIC:
            raise ValueError(f"{self.path}: truncated MCAP file ({size} bytes, no closing "
                             f"magic); the log was not finished")
        self._file.seek(0)

    def _check_topics(self, summary: Any) -> None:
        """Every required topic present with an accepted schema; sets the topics to stream."""
        path = self.path
        topics: dict[str, tuple[str, str]] = {}
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            topics[channel.topic] = (schema.name if schema else "", channel.message_encoding)
        self._cloud_kind: dict[str, str] = {}
        for topic in LIDAR_TOPICS.values():
            if topic not in topics:
                raise ValueError(f"{path}: LiDAR topic {topic!r} is missing (topics: "
                                 f"{sorted(topics)})")
            schema_name, encoding = topics[topic]
            if schema_name in POINT_CLOUD2_SCHEMAS and encoding == "cdr":
                self._cloud_kind[topic] = "ros2"
            elif schema_name == FOXGLOVE_SCHEMA and encoding == "protobuf":
                self._cloud_kind[topic] = "foxglove"
            else:
                raise ValueError(f"{path}: topic {topic!r} has schema {schema_name!r} "
                                 f"(encoding {encoding!r}); expected sensor_msgs/msg/PointCloud2 "
                                 f"(cdr) or foxglove.PointCloud (protobuf)")
        for topic in (*INS_SCHEMAS, TF_TOPIC):
            if topic not in topics:
                raise ValueError(f"{path}: required topic {topic!r} is missing (topics: "
                                 f"{sorted(topics)})")
        for topic, accepted in {**INS_SCHEMAS, TF_TOPIC: TF_SCHEMAS, **OPTIONAL_SCHEMAS}.items():
            if topic in topics and topics[topic][0] not in accepted:
                raise ValueError(f"{path}: topic {topic!r} has schema {topics[topic][0]!r}; "
                                 f"expected {' or '.join(sorted(accepted))}")
        self._topics = [t for t in (*LIDAR_TOPICS.values(), *INS_SCHEMAS, *OPTIONAL_SCHEMAS)
                        if t in topics]

    def _read_extrinsics(self) -> None:
        """The frame tree from ``/tf_static`` (at least one message)."""
        self.tree = FrameTree(self.path)
        n_tf = 0
        for _, channel, _, message in self._guarded(
                self._reader.iter_decoded_messages(topics=[TF_TOPIC], log_time_order=False)):
            self.tree.add(message)
            n_tf += 1
        if n_tf == 0:
            raise ValueError(f"{self.path}: topic {TF_TOPIC!r} has no message; the LiDAR "
                             f"extrinsics must come from the log")

    def _read_metadata(self) -> dict[str, str]:
        try:
            for record in self._reader.iter_metadata():
                if record.name == METADATA_NAME:
                    return dict(record.metadata)
        except (McapError, ValueError, EOFError) as error:
            raise ValueError(f"{self.path}: corrupt metadata section: {error}") from error
        raise ValueError(f"{self.path}: no MCAP metadata record {METADATA_NAME!r} (the scenario "
                         f"summary)")

    def _guarded(self, iterator: Iterator) -> Iterator:
        """``iterator`` with reader failures (CRC, decompression, truncation) as ValueErrors
        naming the file and the last good position."""
        last = "the start"
        while True:
            try:
                item = next(iterator)
            except StopIteration:
                return
            except (McapError, ValueError, EOFError, zstandard.ZstdError, struct.error, KeyError,
                    IndexError) as error:
                raise ValueError(f"{self.path}: corrupt MCAP data after {last}: "
                                 f"{type(error).__name__}: {error}") from error
            last = f"topic {item[1].topic!r} at log time {item[2].log_time} ns"
            yield item

    # ----------------------------------------------------------------------------- streaming
    def frames(self) -> Iterator[pa.Table]:
        """One ``POINT_CLOUDS`` table per frame (front-left, then front-right, then rear points,
        in ``base_link``), in frame order. Single use: the log is streamed once."""
        if self._consumed:
            raise ValueError(f"{self.path}: frames() already iterated; open the log again")
        self._consumed = True
        try:
            yield from self._stream()
        finally:
            self.close()

    def _stream(self) -> Iterator[pa.Table]:
        assembler = FrameAssembler(self.scenario, self.config, self.stats)
        messages = self._reader.iter_decoded_messages(topics=self._topics, log_time_order=True)
        last_stamp: dict[str, int] = {}
        now_ns = None
        for _, channel, record, message in self._guarded(messages):
            topic = channel.topic
            now_ns = record.log_time
            self.stats["messages"] += 1
            self.stats["bytes"] += len(record.data)
            yield from assembler.due(now_ns)
            where = f"{self.path}: topic {topic!r} at log time {now_ns} ns"
            if topic in self._cloud_kind:
                cloud = (decode_point_cloud2(message, where) if self._cloud_kind[topic] == "ros2"
                         else decode_foxglove_point_cloud(message, where))
                stamp_ns = cloud.stamp_ns
            else:
                stamp_ns = _stamp_ns(message.header.stamp)
            previous = last_stamp.get(topic)
            if previous is not None and stamp_ns <= previous:
                key = "duplicate_messages" if stamp_ns == previous else "out_of_order_messages"
                self.stats[key] += 1
                continue
            last_stamp[topic] = stamp_ns
            self._dispatch(assembler, topic, stamp_ns, cloud if topic in self._cloud_kind
                           else message, where)
            assembler.prune(now_ns)
        yield from assembler.finish(now_ns)
        if self.stats["frames"] == 0:
            raise ValueError(f"{self.path}: topic {LIDAR_TOPICS[SENSORS[0]]!r} has no sweep; "
                             f"the log has no frame")
        self.ego_states = assembler.ego_states()
        self.ground_truth = assembler.ground_truth()

    def _dispatch(self, assembler: FrameAssembler, topic: str, stamp_ns: int, message: Any,
                  where: str) -> None:
        """Hand one decoded, in-order message to the assembler."""
        if topic in self._cloud_kind:
            assembler.add_sweep(topic, self._to_base_link(message, where))
        elif topic in INS_SCHEMAS:
            assembler.add_ins(topic, stamp_ns, _ins_values(topic, message))
        elif topic == LANES_TOPIC:
            if len(message.lanes) != 4:
                raise ValueError(f"{where}: lane message has {len(message.lanes)} lanes, "
                                 f"expected 4")
            assembler.add_lanes(stamp_ns, tuple(float(getattr(lane, f"c{j}"))
                                                for lane in message.lanes for j in range(4)))
        elif topic == DECISION_TOPIC:
            assembler.add_decision(stamp_ns, int(message.code))
        elif topic == GROUND_TRUTH_TOPIC:
            assembler.add_ground_truth(stamp_ns, _objects(message))

    def _to_base_link(self, cloud: Cloud, where: str) -> Sweep:
        m = self.tree.transform(cloud.frame_id, f"{where} (frame_id {cloud.frame_id!r})")
        if cloud.pose is not None:
            m = m @ cloud.pose
        n = len(cloud.x)
        out = [np.empty(n, np.float32) for _ in range(4)] + [np.empty(n, np.uint16),
                                                             np.empty(n, np.float32)]
        m = np.ascontiguousarray(m, dtype=np.float64)
        m.flags.writeable = False
        time = cloud.time if cloud.time is not None else _readonly(np.zeros(n), np.float32)
        kept = _transform_finite(cloud.x, cloud.y, cloud.z, cloud.intensity, cloud.ring, time, m,
                                 *out)
        if kept < n:
            self.stats["dropped_nonfinite_points"] += n - kept
            out = [column[:kept] for column in out]
        if kept == 0:
            self.stats["empty_sweeps"] += 1
        if cloud.time is None:
            out[-1] = None
        return Sweep(cloud.stamp_ns, *out)


def open_log(path: str | os.PathLike, config: IngestConfig = IngestConfig()) -> LogIngest:
    """Open an MCAP raw log for ingest: checks the file, reads its summary and extrinsics."""
    return LogIngest(path, config)


def read_extrinsics(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A log's LiDAR extrinsics (:attr:`LogIngest.extrinsics`), reading only its summary and
    ``/tf_static``."""
    with LogIngest(path) as log:
        return log.extrinsics


def read_log(path: str | os.PathLike, config: IngestConfig = IngestConfig()
             ) -> tuple[pa.Table, pa.Table, pa.Table, dict[str, int]]:
    """Ingest a whole log: ``(point_clouds, ego_states, ground_truth, stats)`` (for tests and
    notebooks; the pipeline streams :meth:`LogIngest.frames` instead)."""
    log = open_log(path, config)
    tables = list(log.frames())
    points = pa.concat_tables(tables) if tables else POINT_CLOUDS.empty_table()
    return points, log.ego_states, log.ground_truth, dict(log.stats)
