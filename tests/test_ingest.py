"""MCAP ingest (issue 3, REFERENCE §3): frame assembly, decoding, bad input.

Every log here is written with :class:`r3_ops.logformat.writer.LogWriter` (random points, a few frames)
with known, piecewise-linear INS signals, so the expected frame values are computed exactly.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from r3_ops.sources.ingest import IngestConfig, open_log, read_log
from r3_ops.core.schemas import EGO_STATES, GROUND_TRUTH, LANE_COLUMNS, POINT_CLOUDS
from r3_ops.logformat.contract import POINT_DTYPE, SENSOR_FRAMES, SENSORS
from r3_ops.logformat.writer import LogWriter, point_cloud2

T0 = 1_700_000_000_000_000_000  # ns
SWEEP_NS = 100_000_000
PHASE_NS = {"front_left": 0, "front_right": 33_000_000, "rear": 66_000_000}
INS_NS = 20_000_000
ON_GRID_M = IngestConfig().position_quantum_m / 2 + 2e-5
"""m: how far a stored coordinate may lie from the exact one (half the storage grid, plus float32)."""
INS_PHASE_NS = 7_000_000  # INS samples fall between frame times, so frames are interpolated
LANE_NS = 66_666_667
RAW = IngestConfig(motion_compensation=False)
"""Tests of decoding and extrinsics compare points as written: without motion compensation."""


def extrinsic(yaw: float, roll: float, x: float, y: float, z: float) -> np.ndarray:
    """base_link <- sensor transform: yaw about z then roll about x, then translation."""
    cz, sz, cr, sr = math.cos(yaw), math.sin(yaw), math.cos(roll), math.sin(roll)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    m = np.eye(4)
    m[:3, :3] = rz @ rx
    m[:3, 3] = (x, y, z)
    return m


EXTRINSICS = {
    "front_left": extrinsic(0.7, 0.02, 3.6, 0.8, 0.55),
    "front_right": extrinsic(-0.7, -0.01, 3.6, -0.8, 0.6),
    "rear": extrinsic(math.pi, 0.015, -0.9, 0.0, 0.7),
}

SUMMARY = {"data_name": "abnormal_scenario_007", "data_type": "abnormal", "n_frames": 6,
           "road": {"straight": True, "cross": False},
           "hazard": {"unstable_driving": False, "failing_lane_keeping": False,
                      "dangerous_lane_changing": True, "dangerous_overtaking": False,
                      "near_collision": True}}


def heading(t_s: float) -> float:
    """Heading (cw from north) crossing north (2 pi -> 0) during the log."""
    return (2 * math.pi - 0.15 + 0.5 * t_s) % (2 * math.pi)


def ins_signals(t_s: float) -> dict[str, float]:
    return {"latitude_deg": 37.0 + 1e-5 * t_s, "longitude_deg": 126.5 - 2e-5 * t_s,
            "heading_rad": heading(t_s), "speed_mps": 8.0 + 1.5 * t_s,
            "accel_lon_mps2": 0.3 - 0.2 * t_s, "accel_lat_mps2": -0.1 + 0.05 * t_s,
            "yaw_rate_rps": 0.5}


def lane_coefficients(k: int) -> np.ndarray:
    c = np.arange(16, dtype=np.float64).reshape(4, 4) * 0.01 + k * 0.1
    c[0, 0], c[1, 0] = 1.8 + 0.01 * k, -1.7 + 0.02 * k
    return c


def sweep(rng: np.random.Generator, n: int) -> np.ndarray:
    points = np.zeros(n, POINT_DTYPE)
    points["x"] = rng.uniform(-40, 40, n)
    points["y"] = rng.uniform(-40, 40, n)
    points["z"] = rng.uniform(-1, 3, n)
    points["intensity"] = rng.integers(0, 256, n)
    points["ring"] = rng.integers(0, 16, n)
    points["time"] = np.sort(rng.uniform(0, 0.1, n))
    return points


def write_log(path: Path, frames: int = 6, points: int = 300, *, seed: int = 0,
              skip_topics: tuple[str, ...] = (), tf: bool = True,
              skip_sweeps: tuple[tuple[str, int], ...] = (), override: dict | None = None,
              edit=None, cloud=None, extra=None) -> dict:
    """A small log; returns what was written: sweeps[(sensor, k)] = (stamp, points).

    ``override[(sensor, k)]``: points to write for that sweep; ``edit(events)``: reorder or
    duplicate events; ``cloud(log, sensor, stamp, points)``: how a sweep is written (default
    PointCloud2 via ``log.point_cloud``); ``extra(log)``: more messages before closing.
    """
    override = override or {}
    rng = np.random.default_rng(seed)
    written: dict = {"sweeps": {}, "truth": {}}
    end = T0 + frames * SWEEP_NS
    with LogWriter(path, {**SUMMARY, "n_frames": frames}) as log:
        if tf:
            log.tf_static(T0 - 200_000_000, EXTRINSICS)
        events = []
        for sensor in SENSORS:
            for k in range(-1, frames + 1):
                stamp = T0 + k * SWEEP_NS + PHASE_NS[sensor]
                if (sensor == "front_left" and not 0 <= k < frames) or (sensor, k) in skip_sweeps:
                    continue
                events.append((stamp, "cloud", sensor, k))
        for stamp in range(T0 - 100_000_000 + INS_PHASE_NS, end + 100_000_000, INS_NS):
            events.append((stamp, "ins", None, None))
        for k, stamp in enumerate(range(T0 - 50_000_000, end, LANE_NS)):
            events.append((stamp, "lanes", None, k))
        events.append((T0 - 10_000_000, "decision", None, 1))
        events.append((T0 + 250_000_000, "decision", None, 3))
        for k in range(frames):
            events.append((T0 + k * SWEEP_NS, "truth", None, k))
        events.sort(key=lambda e: (e[0], e[1]))
        if edit is not None:
            events = edit(events)
        for stamp, kind, sensor, k in events:
            if kind == "cloud":
                if f"/lidar/{sensor}/points" in skip_topics:
                    continue
                pts = written["sweeps"].get((sensor, k))
                if pts is None:
                    pts = override.get((sensor, k), sweep(rng, points))
                    written["sweeps"][(sensor, k)] = (stamp, pts)
                else:
                    pts = pts[1]
                if cloud is None:
                    log.point_cloud(sensor, stamp, pts)
                else:
                    cloud(log, sensor, stamp, pts)
            elif kind == "ins":
                s = ins_signals((stamp - T0) / 1e9)
                log.fix(stamp, s["latitude_deg"], s["longitude_deg"], 40.0)
                log.imu(stamp, s["heading_rad"], s["yaw_rate_rps"], s["accel_lon_mps2"],
                        s["accel_lat_mps2"])
                log.odom(stamp, s["speed_mps"], 0.1, s["yaw_rate_rps"])
            elif kind == "lanes":
                log.lanes(stamp, lane_coefficients(k))
            elif kind == "decision":
                log.decision(stamp, k)
            elif kind == "truth":
                n = k + 1
                objects = {"id": np.arange(n) + 100, "vehicle_class": ["car", "suv", "truck"] * n,
                           "parked": np.arange(n) % 2 == 0}
                objects["vehicle_class"] = objects["vehicle_class"][:n]
                for j, name in enumerate(("x", "y", "z", "theta", "v", "ax", "omega", "l", "w",
                                          "h")):
                    objects[name] = np.arange(n) * 1.5 + j + 0.25 * k
                written["truth"][k] = objects
                log.ground_truth(stamp, objects)
        if extra is not None:
            extra(log)
    return written


def to_base_link(sensor: str, points: np.ndarray) -> np.ndarray:
    m = EXTRINSICS[sensor]
    xyz = np.stack([points[c].astype(np.float64) for c in "xyz"], axis=1)
    return xyz @ m[:3, :3].T + m[:3, 3]


@pytest.fixture(scope="module")
def good_log(tmp_path_factory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("logs") / "good.mcap"
    return path, write_log(path)


def frame_time(frame: int) -> int:
    return T0 + (frame - 1) * SWEEP_NS


def nearest_sweep(written: dict, sensor: str, t: int, max_offset_ns: int = 50_000_000):
    best = min(((abs(stamp - t), k) for (s, k), (stamp, _) in written["sweeps"].items()
                if s == sensor), default=None)
    if best is None or best[0] > max_offset_ns:
        return None
    return written["sweeps"][(sensor, best[1])][1]


def frame_points(points: pa.Table, frame: int, sensor: int) -> np.ndarray:
    table = points.filter(pa.compute.and_(pa.compute.equal(points["frame"], frame),
                                          pa.compute.equal(points["sensor"], sensor)))
    return np.stack([table[c].to_numpy() for c in "xyz"], axis=1), table


# ------------------------------------------------------------------------------- frame assembly
def test_points_are_nearest_sweeps_transformed_with_the_logs_tf_static(good_log):
    path, written = good_log
    points, ego, _, stats = read_log(path, RAW)
    assert points.schema == POINT_CLOUDS
    assert stats["frames"] == 6 and ego.num_rows == 6
    assert set(points["scenario"].to_pylist()) == {SUMMARY["data_name"]}
    for frame in range(1, 7):
        t = frame_time(frame)
        for index, sensor in enumerate(SENSORS):
            expected = nearest_sweep(written, sensor, t)
            xyz, table = frame_points(points, frame, index)
            assert xyz.dtype == np.float32
            steps = xyz.astype(np.float64) / IngestConfig().position_quantum_m
            np.testing.assert_array_equal(steps, np.rint(steps))  # on the storage grid, exactly
            np.testing.assert_allclose(xyz, to_base_link(sensor, expected), rtol=1e-6, atol=ON_GRID_M)
            np.testing.assert_array_equal(table["intensity"].to_numpy(), expected["intensity"])
            np.testing.assert_array_equal(table["ring"].to_numpy(), expected["ring"])
    assert stats["points"] == points.num_rows == 6 * 3 * 300


def test_frames_are_streamed_before_the_log_is_read_to_the_end(tmp_path):
    path = tmp_path / "long.mcap"
    write_log(path, frames=40, points=20)
    log = open_log(path)
    stream = log.frames()
    first = next(stream)
    messages_at_first_frame = log.stats["messages"]
    rest = list(stream)
    assert first["frame"].to_pylist()[0] == 1 and len(rest) == 39
    # frame 1 needs only the messages up to its time + max_message_delay_s (0.3 s of 4 s)
    assert messages_at_first_frame < 0.15 * log.stats["messages"]


def test_ins_is_interpolated_to_frame_time_with_heading_on_the_circle(good_log):
    path, _ = good_log
    _, ego, _, _ = read_log(path)
    assert ego.schema == EGO_STATES
    headings = ego["heading_rad"].to_numpy()
    for row in ego.to_pylist():
        t_s = (frame_time(row["frame"]) - T0) / 1e9
        expected = ins_signals(t_s)
        assert row["time_s"] == pytest.approx(t_s, abs=1e-9)
        for name in ("latitude_deg", "longitude_deg", "speed_mps", "accel_lon_mps2",
                     "accel_lat_mps2", "yaw_rate_rps"):
            assert row[name] == pytest.approx(expected[name], abs=1e-9), name
        circular_error = (row["heading_rad"] - expected["heading_rad"] + math.pi) % (2 * math.pi)
        assert abs(circular_error - math.pi) < 1e-9
    assert ((headings >= 0) & (headings < 2 * math.pi)).all()
    # the log's heading crosses north (2 pi -> 0) between frames 3 and 4
    assert headings[2] > 6.0 and headings[4] < 0.2


def test_lanes_and_decision_are_the_latest_message_at_or_before_the_frame(good_log):
    path, _ = good_log
    _, ego, _, _ = read_log(path)
    for row in ego.to_pylist():
        t = frame_time(row["frame"])
        k = (t - (T0 - 50_000_000)) // LANE_NS
        lanes = lane_coefficients(int(k))
        assert [row[c] for c in LANE_COLUMNS] == pytest.approx(lanes.reshape(-1).tolist())
        assert row["lane_deviation_m"] == pytest.approx((lanes[0, 0] + lanes[1, 0]) / 2)
        assert row["decision"] == (1 if t < T0 + 250_000_000 else 3)
        assert row["has_lanes"] and row["complete"]


def test_ground_truth_objects_land_on_their_frames(good_log):
    path, written = good_log
    _, _, gt, stats = read_log(path)
    assert gt.schema == GROUND_TRUTH
    assert gt.num_rows == stats["ground_truth_objects"] == sum(range(1, 7))
    for k, objects in written["truth"].items():
        rows = gt.filter(pa.compute.equal(gt["frame"], k + 1))
        for name in ("id", "x", "y", "z", "theta", "v", "ax", "omega", "l", "w", "h", "parked"):
            np.testing.assert_array_equal(rows[name].to_numpy(), np.asarray(objects[name]))
        assert rows["vehicle_class"].to_pylist() == list(objects["vehicle_class"])


def test_log_without_ground_truth_gives_an_empty_ground_truth_table(tmp_path):
    path = tmp_path / "no_gt.mcap"
    write_log(path, frames=3, points=10, edit=lambda ev: [e for e in ev if e[1] != "truth"])
    _, _, gt, stats = read_log(path)
    assert gt.num_rows == 0 and gt.schema == GROUND_TRUTH and stats["frames"] == 3


def test_missing_sweep_beyond_50_ms_flags_the_frame_incomplete_not_dropped(tmp_path):
    path = tmp_path / "gap.mcap"
    write_log(path, points=20, skip_sweeps=(("front_right", 2),))
    points, ego, _, stats = read_log(path)
    # front-right sweep k=2 (t = 233 ms) is missing: frame 3 (200 ms) has no front-right within
    # 50 ms (133 ms and 333 ms are 67 ms away)
    assert stats["frames"] == 6 and stats["incomplete_frames"] == 1
    assert stats["frames_without_front_right"] == 1
    assert ego["has_front_right"].to_pylist() == [True, True, False, True, True, True]
    assert ego["complete"].to_pylist() == [True, True, False, True, True, True]
    assert frame_points(points, 3, 1)[0].shape[0] == 0
    assert frame_points(points, 3, 0)[0].shape[0] == 20


def test_max_sensor_offset_is_configurable(good_log):
    path, _ = good_log
    _, ego, _, stats = read_log(path, IngestConfig(max_sensor_offset_s=0.02))
    # front-right sweeps are 33 ms after the front-left, rear ones 34 ms before
    assert not any(ego["has_front_right"].to_pylist()) and not any(ego["has_rear"].to_pylist())
    assert stats["incomplete_frames"] == 6


def test_summary_metadata_and_scenario_come_from_the_log(good_log):
    path, _ = good_log
    log = open_log(path)
    assert log.scenario == "abnormal_scenario_007"
    assert log.summary["hazard.near_collision"] == "true"
    assert log.summary["road.cross"] == "false"
    assert log.summary["n_frames"] == "6"


# ------------------------------------------------------------------------------- decoding
def test_point_cloud2_with_any_declared_layout_is_decoded(tmp_path):
    """Big-endian, float64 coordinates in shuffled order, uint8 intensity, padded points and
    rows, two rows."""
    layout = np.dtype({"names": ["y", "x", "z", "intensity", "ring"],
                       "formats": [">f8", ">f8", ">f8", "u1", ">u2"],
                       "offsets": [0, 8, 16, 24, 26], "itemsize": 32})
    codes = {"y": 8, "x": 8, "z": 8, "intensity": 2, "ring": 4}

    def cloud(log, sensor, stamp, pts):
        n = len(pts)
        width, height = n // 2, 2
        packed = np.zeros(n, layout)
        for c in ("x", "y", "z", "ring"):
            packed[c] = pts[c]
        packed["intensity"] = pts["intensity"]
        row_pad = b"\xab" * 8
        rows = [packed[r * width:(r + 1) * width].tobytes() + row_pad for r in range(height)]
        message = {
            "header": {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9},
                       "frame_id": SENSOR_FRAMES[sensor]},
            "height": height, "width": width,
            "fields": [{"name": name, "offset": layout.fields[name][1], "datatype": codes[name],
                        "count": 1} for name in layout.names],
            "is_bigendian": True, "point_step": 32, "row_step": width * 32 + 8,
            "data": b"".join(rows), "is_dense": True,
        }
        log.write_ros2(f"/lidar/{sensor}/points", "sensor_msgs/msg/PointCloud2", message, stamp)

    path = tmp_path / "layout.mcap"
    written = write_log(path, frames=3, points=40, cloud=cloud)
    points, _, _, stats = read_log(path, RAW)
    for frame in (1, 2, 3):
        for index, sensor in enumerate(SENSORS):
            expected = nearest_sweep(written, sensor, frame_time(frame))
            xyz, table = frame_points(points, frame, index)
            np.testing.assert_allclose(xyz, to_base_link(sensor, expected), rtol=1e-6, atol=ON_GRID_M)
            np.testing.assert_array_equal(table["intensity"].to_numpy(), expected["intensity"])
            np.testing.assert_array_equal(table["ring"].to_numpy(), expected["ring"])
    assert stats["points"] == 3 * 3 * 40


def test_foxglove_point_cloud_is_decoded_with_its_pose(tmp_path):
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.Pose_pb2 import Pose
    from google.protobuf.timestamp_pb2 import Timestamp

    pose = extrinsic(0.1, 0.0, 0.05, -0.02, 0.01)
    qz, qw = math.sin(0.05), math.cos(0.05)
    packed = np.dtype({"names": ["x", "y", "z", "intensity"], "formats": ["<f4"] * 4,
                       "offsets": [0, 4, 8, 12], "itemsize": 20})

    def cloud(log, sensor, stamp, pts):
        data = np.zeros(len(pts), packed)
        for c in packed.names:
            data[c] = pts[c]
        message = PointCloud(
            timestamp=Timestamp(seconds=stamp // 10**9, nanos=stamp % 10**9),
            frame_id=SENSOR_FRAMES[sensor],
            pose=Pose(position={"x": 0.05, "y": -0.02, "z": 0.01},
                      orientation={"x": 0.0, "y": 0.0, "z": qz, "w": qw}),
            point_stride=20,
            fields=[PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32)
                    for i, n in enumerate(packed.names)],
            data=data.tobytes())
        log.write_protobuf(f"/lidar/{sensor}/points", message, stamp)

    path = tmp_path / "foxglove.mcap"
    written = write_log(path, frames=3, points=30, cloud=cloud)
    points, ego, _, _ = read_log(path, RAW)
    assert ego["complete"].to_pylist() == [True] * 3
    for frame in (1, 2, 3):
        for index, sensor in enumerate(SENSORS):
            expected = nearest_sweep(written, sensor, frame_time(frame))
            xyz, table = frame_points(points, frame, index)
            local = np.stack([expected[c].astype(np.float64) for c in "xyz"], axis=1)
            m = EXTRINSICS[sensor] @ pose
            np.testing.assert_allclose(xyz, local @ m[:3, :3].T + m[:3, 3], rtol=1e-6, atol=ON_GRID_M)
            assert (table["ring"].to_numpy() == 0).all()  # no ring field: documented 0


def test_other_schema_on_a_lidar_topic_is_an_error_naming_topic_and_schema(tmp_path):
    scan = "std_msgs/Header header\nfloat32[] ranges\n" + \
        "=" * 80 + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n" + \
        "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"

    def cloud(log, sensor, stamp, pts):
        if sensor != "rear":
            return log.point_cloud(sensor, stamp, pts)
        log.write_ros2("/lidar/rear/points", "sensor_msgs/msg/LaserScan",
                       {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "lidar_rear"},
                        "ranges": [1.0, 2.0]}, stamp, definition=scan)

    path = tmp_path / "scan.mcap"
    write_log(path, frames=2, points=10, cloud=cloud)
    with pytest.raises(ValueError, match=r"scan\.mcap: topic '/lidar/rear/points' has schema "
                                         r"'sensor_msgs/msg/LaserScan'"):
        open_log(path)


# ------------------------------------------------------------------------------- bad input
def test_truncated_file_is_an_error_naming_the_file(good_log, tmp_path):
    path, _ = good_log
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    with pytest.raises(ValueError, match=r"truncated\.mcap: truncated MCAP file"):
        read_log(truncated)


def test_flipped_bytes_in_a_chunk_fail_its_crc_with_an_error_naming_the_file(good_log, tmp_path):
    from mcap.reader import make_reader

    path, _ = good_log
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    chunk = max(chunks, key=lambda c: c.compressed_size)
    data = bytearray(path.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle:middle + 4] = bytes(b ^ 0xFF for b in data[middle:middle + 4])
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"corrupt\.mcap: corrupt MCAP data after"):
        read_log(corrupt)


def test_missing_lidar_topic_is_an_error_naming_the_topic(tmp_path):
    path = tmp_path / "two_lidars.mcap"
    write_log(path, frames=2, points=10, skip_topics=("/lidar/rear/points",))
    with pytest.raises(ValueError, match=r"two_lidars\.mcap: LiDAR topic '/lidar/rear/points' "
                                         r"is missing"):
        open_log(path)


def test_log_without_tf_static_is_an_error_naming_the_topic(tmp_path):
    path = tmp_path / "no_tf.mcap"
    write_log(path, frames=2, points=10, tf=False)
    with pytest.raises(ValueError, match=r"no_tf\.mcap: required topic '/tf_static' is missing"):
        open_log(path)


def test_cloud_in_a_frame_without_a_transform_is_an_error_naming_topic_and_frame(tmp_path):
    def cloud(log, sensor, stamp, pts):
        log.write_ros2(f"/lidar/{sensor}/points", "sensor_msgs/msg/PointCloud2",
                       point_cloud2(pts, stamp, "velodyne" if sensor == "rear" else
                                    SENSOR_FRAMES[sensor]), stamp)

    path = tmp_path / "unknown_frame.mcap"
    write_log(path, frames=2, points=10, cloud=cloud)
    with pytest.raises(ValueError, match=r"topic '/lidar/rear/points' .*frame_id 'velodyne'.*"
                                         r"no transform"):
        read_log(path)


def test_sweep_with_zero_points_is_kept_counted_and_marks_the_frame_incomplete(tmp_path):
    path = tmp_path / "empty.mcap"
    write_log(path, points=25, override={("front_left", 1): np.zeros(0, POINT_DTYPE)})
    points, ego, _, stats = read_log(path)
    assert stats["frames"] == 6 and stats["empty_sweeps"] == 1
    assert frame_points(points, 2, 0)[0].shape[0] == 0
    assert frame_points(points, 2, 1)[0].shape[0] == 25
    assert ego["complete"].to_pylist() == [True, False, True, True, True, True]


def test_nonfinite_points_are_dropped_and_counted(tmp_path):
    rng = np.random.default_rng(5)
    bad = sweep(rng, 50)
    bad["x"][[3, 10]] = np.nan
    bad["y"][20] = np.inf
    bad["z"][30] = -np.inf
    bad["intensity"][40] = np.nan
    path = tmp_path / "nan.mcap"
    written = write_log(path, points=50, override={("front_left", 2): bad})
    points, _, _, stats = read_log(path, RAW)
    assert stats["dropped_nonfinite_points"] == 5
    finite = np.ones(50, bool)
    finite[[3, 10, 20, 30, 40]] = False
    xyz, table = frame_points(points, 3, 0)
    np.testing.assert_allclose(xyz, to_base_link("front_left", bad[finite]), rtol=1e-6, atol=ON_GRID_M)
    assert np.isfinite(np.stack([points[c].to_numpy() for c in ("x", "y", "z", "intensity")])).all()
    assert stats["points"] == 6 * 3 * 50 - 5 and written["sweeps"][("front_left", 2)][1] is bad


def test_messages_written_out_of_order_are_ingested_in_time_order(tmp_path):
    def swap(events):
        i = next(j for j, e in enumerate(events) if e[1:] == ("cloud", "front_left", 2))
        k = next(j for j, e in enumerate(events) if e[1:] == ("cloud", "front_left", 4))
        events[i], events[k] = events[k], events[i]
        return events

    path = tmp_path / "swapped.mcap"
    written = write_log(path, points=15, edit=swap)
    points, ego, _, stats = read_log(path, RAW)
    assert stats["frames"] == 6 and stats["out_of_order_messages"] == 0
    assert ego["time_s"].to_numpy() == pytest.approx(np.arange(6) * 0.1)
    for frame in range(1, 7):
        expected = written["sweeps"][("front_left", frame - 1)][1]
        np.testing.assert_allclose(frame_points(points, frame, 0)[0],
                                   to_base_link("front_left", expected), rtol=1e-6, atol=ON_GRID_M)


def test_duplicated_and_backward_stamps_are_dropped_and_counted(tmp_path):
    rng = np.random.default_rng(9)
    stale = sweep(rng, 15)

    def extra(log):
        # a duplicate of frame 2's sweep, and a sweep whose header stamp (frame 3's time minus
        # 50 ms) is older than the topic's previous one although it is logged 10 ms after frame 4
        duplicate_stamp = T0 + SWEEP_NS
        log.point_cloud("front_left", duplicate_stamp, stale)
        message = point_cloud2(stale, T0 + 2 * SWEEP_NS - 50_000_000, "lidar_front_left")
        log.write_ros2("/lidar/front_left/points", "sensor_msgs/msg/PointCloud2", message,
                       T0 + 3 * SWEEP_NS + 10_000_000)

    path = tmp_path / "dup.mcap"
    written = write_log(path, points=15, extra=extra)
    points, _, _, stats = read_log(path, RAW)
    assert stats["frames"] == 6
    assert stats["duplicate_messages"] == 1 and stats["out_of_order_messages"] == 1
    np.testing.assert_allclose(frame_points(points, 2, 0)[0],
                               to_base_link("front_left", written["sweeps"][("front_left", 1)][1]),
                               rtol=1e-6, atol=ON_GRID_M)


def test_nan_ins_values_mark_the_frame_incomplete_and_are_counted(tmp_path, monkeypatch):
    good = ins_signals

    def signals(t_s: float) -> dict[str, float]:
        # the INS samples at 187 ms and 207 ms (bracketing frame 3 at 200 ms) report NaN speed
        values = good(t_s)
        return {**values, "speed_mps": math.nan} if 0.18 < t_s < 0.21 else values

    monkeypatch.setattr(f"{__name__}.ins_signals", signals)
    path = tmp_path / "nan_ins.mcap"
    write_log(path, points=20)
    _, ego, _, stats = read_log(path)
    assert ego["complete"].to_pylist() == [True, True, False, True, True, True]
    assert math.isnan(ego["speed_mps"][2].as_py())
    assert stats["frames_with_nonfinite_ins"] == 1 and stats["incomplete_frames"] == 1
    assert stats["frames_without_ins"] == 0  # covered by samples, but the values are unusable


@pytest.mark.parametrize("name", ["../../../../../../outside/x", "a/b", "..", "abnormal\0x",
                                  "near_collision", "location=fmtc"])
def test_scenario_name_outside_the_character_set_is_an_error_naming_file_and_name(
        tmp_path, monkeypatch, name):
    monkeypatch.setitem(SUMMARY, "data_name", name)
    path = tmp_path / "bad_name.mcap"
    write_log(path, frames=2, points=10)
    with pytest.raises(ValueError) as error:
        open_log(path)
    assert str(path) in str(error.value) and repr(name) in str(error.value)
