"""Raw-log writer (REFERENCE §3, issue 2): CRCs, zstd chunks, ROS 2 schemas, round trip, atomicity."""

from __future__ import annotations

import math
import struct
import zlib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd, Footer
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

from r3_ops.logformat import rosmsg
from r3_ops.sources.ingest import quaternion_matrix
from r3_ops.logformat.contract import GROUND_TRUTH_FIELDS, POINT_DTYPE, SENSOR_FRAMES, TOPICS
from r3_ops.logformat.writer import LogWriter, flatten_summary

STAMP = 1_650_000_000_123_456_789
SUMMARY = {"data_name": "expert_scenario_003", "data_type": "expert", "n_frames": 1,
           "date": "2021-05-01", "location": {"highway": True, "urban": False, "FMTC": True}}


def rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = (math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch),
                              math.cos(roll), math.sin(roll))
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def transform(yaw: float, pitch: float, roll: float, xyz: tuple[float, float, float]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation(yaw, pitch, roll)
    m[:3, 3] = xyz
    return m


EXTRINSICS = {"front_left": transform(0.75, 0.01, -0.02, (3.5, 0.8, 0.5)),
              "front_right": transform(-0.75, 0.0, 0.03, (3.5, -0.8, 0.5)),
              "rear": transform(math.pi - 1e-9, 0.02, 0.0, (-0.9, 0.0, 0.65))}


def random_points(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    points = np.zeros(n, POINT_DTYPE)
    for c in ("x", "y", "z"):
        points[c] = rng.normal(0, 20, n)
    points["intensity"] = rng.integers(0, 256, n)
    points["ring"] = rng.integers(0, 16, n)
    points["time"] = np.sort(rng.uniform(0, 0.1, n))
    return points


GROUND_TRUTH = {"id": np.array([4, 9]), "vehicle_class": np.array(["suv", "truck"]),
                "parked": np.array([True, False]),
                **{name: np.array([0.5 + i, -1.25 * i]) for i, name in
                   enumerate(GROUND_TRUTH_FIELDS[3:])}}


@pytest.fixture(scope="module")
def log_file(tmp_path_factory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("writer") / "scenario.mcap"
    clouds = {sensor: random_points(2000 + 100 * i, i) for i, sensor in enumerate(SENSOR_FRAMES)}
    lanes = np.arange(16, dtype=np.float64).reshape(4, 4) / 7 - 1
    with LogWriter(path, SUMMARY) as log:
        log.tf_static(STAMP, EXTRINSICS)
        for i, (sensor, points) in enumerate(clouds.items()):
            log.point_cloud(sensor, STAMP + i * 33_000_000, points)
        log.fix(STAMP + 1, 37.5665, 126.978, 38.5)
        log.imu(STAMP + 2, 0.25, -0.3, 1.2, -0.4)
        log.odom(STAMP + 3, 13.9, 0.2, -0.3)
        log.lanes(STAMP + 4, lanes)
        log.decision(STAMP + 5, 4)
        log.ground_truth(STAMP + 6, GROUND_TRUTH)
    return path, {"clouds": clouds, "lanes": lanes}


def decoded(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for schema, channel, message, ros in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((schema, channel, message, ros))
    return out


def test_file_passes_chunk_data_and_summary_crc_validation(log_file):
    path, _ = log_file
    records = list(StreamReader(str(path), emit_chunks=True, validate_crcs=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    assert chunks and all(c.uncompressed_crc != 0 for c in chunks)
    data_end = next(r for r in records if isinstance(r, DataEnd))
    assert data_end.data_section_crc != 0
    footer = next(r for r in records if isinstance(r, Footer))
    raw = path.read_bytes()
    footer_start = len(raw) - 8 - (1 + 8 + 8 + 8 + 4)
    summary_crc = zlib.crc32(raw[footer.summary_start:footer_start + 1 + 8 + 8 + 8])
    assert footer.summary_crc == summary_crc != 0
    assert sum(len(v) for v in decoded(path).values()) == 10  # chunk CRCs checked while decoding


def test_chunks_are_zstd_and_channels_are_ros2_cdr_with_full_schema_texts(log_file):
    path, _ = log_file
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert reader.get_header().profile == "ros2"
    assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"zstd"}
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == set(TOPICS)
    for topic, channel in channels.items():
        schema = summary.schemas[channel.schema_id]
        assert channel.message_encoding == "cdr" and schema.encoding == "ros2msg"
        assert schema.name == TOPICS[topic]
        assert schema.data.decode() == rosmsg.definition(schema.name)


def test_project_messages_are_shipped_as_msg_files_and_used_verbatim():
    for name in rosmsg.PROJECT_MESSAGES:
        text = resources.files("r3_ops.logformat").joinpath("msg", f"{name}.msg").read_text()
        assert rosmsg.definition(f"r3_msgs/msg/{name}").startswith(text.rstrip("\n"))
    blocks = rosmsg.definition("r3_msgs/msg/ObjectArray").split("=" * 80 + "\n")
    assert [b.splitlines()[0] for b in blocks[1:]] == [
        "MSG: std_msgs/Header", "MSG: builtin_interfaces/Time", "MSG: r3_msgs/Object"]
    odometry = rosmsg.definition("nav_msgs/msg/Odometry")
    for dependency in ("geometry_msgs/PoseWithCovariance", "geometry_msgs/TwistWithCovariance",
                       "geometry_msgs/Quaternion", "geometry_msgs/Vector3"):
        assert f"MSG: {dependency}\n" in odometry


def test_summary_is_stored_flattened_as_r3_scenario_metadata(log_file):
    path, _ = log_file
    with open(path, "rb") as f:
        metadata = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert metadata["r3.scenario"] == {
        "data_name": "expert_scenario_003", "data_type": "expert", "n_frames": "1",
        "date": "2021-05-01", "location.highway": "true", "location.urban": "false",
        "location.FMTC": "true"}
    assert flatten_summary({"a": {"b": {"c": False}}}) == {"a.b.c": "false"}


def test_point_clouds_round_trip_bit_exact_in_their_sensor_frames(log_file):
    path, written = log_file
    messages = decoded(path)
    for i, sensor in enumerate(SENSOR_FRAMES):
        (_, _, record, cloud), = messages[f"/lidar/{sensor}/points"]
        points = written["clouds"][sensor]
        assert cloud.header.frame_id == SENSOR_FRAMES[sensor]
        assert record.log_time == STAMP + i * 33_000_000
        assert cloud.header.stamp.sec * 10**9 + cloud.header.stamp.nanosec == record.log_time
        assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
            ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1),
            ("ring", 16, 4, 1), ("time", 18, 7, 1)]
        assert (cloud.height, cloud.width, cloud.point_step, cloud.row_step) == (
            1, len(points), 22, 22 * len(points))
        assert not cloud.is_bigendian
        assert np.array_equal(np.frombuffer(cloud.data, POINT_DTYPE), points)


def test_tf_static_round_trips_the_extrinsics(log_file):
    path, _ = log_file
    (_, _, _, tf), = decoded(path)["/tf_static"]
    assert {t.child_frame_id for t in tf.transforms} == set(SENSOR_FRAMES.values())
    for t in tf.transforms:
        sensor = next(s for s, f in SENSOR_FRAMES.items() if f == t.child_frame_id)
        assert t.header.frame_id == "base_link"
        r = t.transform.rotation
        np.testing.assert_allclose(quaternion_matrix(r.x, r.y, r.z, r.w),
                                   EXTRINSICS[sensor][:3, :3], atol=1e-12)
        tr = t.transform.translation
        np.testing.assert_allclose([tr.x, tr.y, tr.z], EXTRINSICS[sensor][:3, 3], atol=0)


def test_ins_lane_decision_and_ground_truth_round_trip(log_file):
    path, written = log_file
    messages = decoded(path)
    (_, _, _, fix), = messages["/ins/fix"]
    assert (fix.latitude, fix.longitude, fix.altitude) == (37.5665, 126.978, 38.5)
    (_, _, _, imu), = messages["/ins/imu"]
    q = imu.orientation
    yaw_enu = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y**2 + q.z**2))
    assert yaw_enu == pytest.approx(math.pi / 2 - 0.25, abs=1e-12)
    assert (imu.angular_velocity.z, imu.linear_acceleration.x, imu.linear_acceleration.y) == (
        -0.3, 1.2, -0.4)
    (_, _, _, odom), = messages["/ins/odom"]
    assert odom.child_frame_id == "base_link"
    assert (odom.twist.twist.linear.x, odom.twist.twist.linear.y,
            odom.twist.twist.angular.z) == (13.9, 0.2, -0.3)
    (_, _, _, lanes), = messages["/mobileye/lanes"]
    assert [[lane.c0, lane.c1, lane.c2, lane.c3] for lane in lanes.lanes] == \
        written["lanes"].tolist()
    (_, _, record, decision), = messages["/ego/decision"]
    assert decision.code == 4 and record.log_time == STAMP + 5
    (_, _, _, truth), = messages["/ground_truth/objects"]
    for name in GROUND_TRUTH_FIELDS:
        assert [getattr(o, name) for o in truth.objects] == GROUND_TRUTH[name].tolist(), name


def test_exception_inside_the_with_block_leaves_no_file_and_keeps_the_previous_one(tmp_path):
    path = tmp_path / "log.mcap"
    with pytest.raises(RuntimeError, match="simulator crashed"):
        with LogWriter(path, SUMMARY) as log:
            log.point_cloud("rear", STAMP, random_points(100, 1))
            raise RuntimeError("simulator crashed")
    assert list(tmp_path.iterdir()) == []
    with LogWriter(path, SUMMARY) as log:
        log.decision(STAMP, 1)
    good = path.read_bytes()
    with pytest.raises(ValueError, match="POINT_DTYPE"):
        with LogWriter(path, SUMMARY) as log:
            log.decision(STAMP, 2)
            log.point_cloud("rear", STAMP, np.zeros(3, np.float32))
    assert path.read_bytes() == good and list(tmp_path.iterdir()) == [path]


def test_file_appears_only_on_close(tmp_path):
    path = tmp_path / "log.mcap"
    log = LogWriter(path, SUMMARY)
    log.fix(STAMP, 1.0, 2.0, 3.0)
    assert not path.exists() and len(list(tmp_path.iterdir())) == 1
    log.close()
    assert path.exists() and list(tmp_path.iterdir()) == [path]
    with open(path, "rb") as f:
        assert struct.unpack("<8B", f.read(8))[1:5] == tuple(b"MCAP")
