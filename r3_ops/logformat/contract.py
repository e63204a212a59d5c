"""The raw log contract: topic names, message types, frames and the point layout, declared once.

One MCAP file per scenario (ROS 2 profile, ``ros2msg`` schemas, CDR messages, zstd chunks):

| topic | type | rate | content |
|---|---|---|---|
| ``/lidar/<sensor>/points`` (front_left, front_right, rear) | ``sensor_msgs/msg/PointCloud2`` | 10 Hz each, phases offset | x, y, z, intensity (float32), ring (uint16), time (float32 s since sweep start), in the sensor's frame |
| ``/tf_static`` | ``tf2_msgs/msg/TFMessage`` | once | ``base_link`` -> each LiDAR frame |
| ``/ins/fix`` | ``sensor_msgs/msg/NavSatFix`` | 50 Hz | latitude, longitude |
| ``/ins/imu`` | ``sensor_msgs/msg/Imu`` | 50 Hz | heading, angular velocity, linear acceleration |
| ``/ins/odom`` | ``nav_msgs/msg/Odometry`` | 50 Hz | velocity in ``base_link`` |
| ``/mobileye/lanes`` | ``r3_msgs/msg/LaneArray`` | 15 Hz | four cubic lane models |
| ``/ego/decision`` | ``r3_msgs/msg/Decision`` | on change + 1 Hz | the driver's intended manoeuvre |
| ``/ground_truth/objects`` | ``r3_msgs/msg/ObjectArray`` | 10 Hz | simulator only: true boxes in ``base_link`` |

A metadata record :data:`METADATA_NAME` carries the scenario's summary keys flattened to strings.
``base_link``: x forward, y left, z up, origin on the ground under the rear axle centre. The
writer (:mod:`r3_ops.logformat.writer`) and the reader (:mod:`r3_ops.sources.ingest`) both take
their names from here.
"""

from __future__ import annotations

import numpy as np

SENSORS: tuple[str, ...] = ("front_left", "front_right", "rear")
"""LiDAR names, in this order everywhere (the ``sensor`` column of point clouds is the index)."""

LIDAR_TOPICS: dict[str, str] = {name: f"/lidar/{name}/points" for name in SENSORS}
"""LiDAR name -> its PointCloud2 topic."""

SENSOR_FRAMES: dict[str, str] = {name: f"lidar_{name}" for name in SENSORS}
"""LiDAR name -> its ``frame_id`` (the child frame of its ``/tf_static`` transform)."""

BASE_FRAME = "base_link"
INS_FRAME = "ins"
METADATA_NAME = "r3.scenario"
"""The MCAP metadata record holding the scenario's summary."""

TF_TOPIC = "/tf_static"
FIX_TOPIC = "/ins/fix"
IMU_TOPIC = "/ins/imu"
ODOM_TOPIC = "/ins/odom"
LANES_TOPIC = "/mobileye/lanes"
DECISION_TOPIC = "/ego/decision"
GROUND_TRUTH_TOPIC = "/ground_truth/objects"

INS_TOPICS: tuple[str, ...] = (FIX_TOPIC, IMU_TOPIC, ODOM_TOPIC)

TOPICS: dict[str, str] = {
    **{topic: "sensor_msgs/msg/PointCloud2" for topic in LIDAR_TOPICS.values()},
    TF_TOPIC: "tf2_msgs/msg/TFMessage",
    FIX_TOPIC: "sensor_msgs/msg/NavSatFix",
    IMU_TOPIC: "sensor_msgs/msg/Imu",
    ODOM_TOPIC: "nav_msgs/msg/Odometry",
    LANES_TOPIC: "r3_msgs/msg/LaneArray",
    DECISION_TOPIC: "r3_msgs/msg/Decision",
    GROUND_TRUTH_TOPIC: "r3_msgs/msg/ObjectArray",
}
"""Every topic -> the ROS 2 message type the writer uses."""

POINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                        ("ring", "<u2"), ("time", "<f4")])
"""One LiDAR return in its sensor's frame: m, m, m, 0..255, laser index, s since sweep start."""

GROUND_TRUTH_FIELDS: tuple[str, ...] = ("id", "vehicle_class", "parked", "x", "y", "z", "theta",
                                        "v", "ax", "omega", "l", "w", "h")
"""Columns of one ``/ground_truth/objects`` message (``GROUND_TRUTH`` without scenario/frame)."""

POINT_FIELD_TYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4",
                                     7: "f4", 8: "f8"}
"""``sensor_msgs/msg/PointField`` datatype codes -> numpy type codes."""
