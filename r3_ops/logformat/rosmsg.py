"""ROS 2 message definitions of every schema the raw logs use, as MCAP ``ros2msg`` schema texts.

An MCAP ``ros2msg`` schema is the message's own ``.msg`` text followed by the text of every message
it depends on, each after a ``====`` separator line and a ``MSG: package/Name`` line (the format
``rosbag2`` writes). This module holds the standard ROS 2 (Humble) definitions the logs need and
loads the project's own ``r3_msgs`` messages from the ``.msg`` files shipped in ``r3_ops/logformat/msg``;
:func:`definition` assembles the full text for any of them, so a log is readable without a ROS
install.

>>> definition("r3_msgs/msg/Decision").splitlines()[-2:]
['int32 sec', 'uint32 nanosec']
"""

from __future__ import annotations

import re
from functools import cache
from importlib import resources

SEPARATOR = "=" * 80

PRIMITIVES = frozenset({
    "bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64",
    "uint64", "float32", "float64", "string", "wstring",
})

PROJECT_MESSAGES: tuple[str, ...] = ("Lane", "LaneArray", "Decision", "Object", "ObjectArray")
"""The project's messages, package ``r3_msgs``, defined in ``r3_ops/logformat/msg/<Name>.msg``."""

_STANDARD: dict[str, str] = {
    "builtin_interfaces/Time": """\
int32 sec
uint32 nanosec
""",
    "std_msgs/Header": """\
# Standard metadata for higher-level stamped data types.
builtin_interfaces/Time stamp
string frame_id
""",
    "geometry_msgs/Vector3": """\
float64 x
float64 y
float64 z
""",
    "geometry_msgs/Point": """\
float64 x
float64 y
float64 z
""",
    "geometry_msgs/Quaternion": """\
float64 x 0
float64 y 0
float64 z 0
float64 w 1
""",
    "geometry_msgs/Pose": """\
Point position
Quaternion orientation
""",
    "geometry_msgs/PoseWithCovariance": """\
Pose pose
float64[36] covariance
""",
    "geometry_msgs/Twist": """\
Vector3  linear
Vector3  angular
""",
    "geometry_msgs/TwistWithCovariance": """\
Twist twist
float64[36] covariance
""",
    "geometry_msgs/Transform": """\
Vector3 translation
Quaternion rotation
""",
    "geometry_msgs/TransformStamped": """\
std_msgs/Header header
string child_frame_id
Transform transform
""",
    "sensor_msgs/PointField": """\
uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8  datatype
uint32 count
""",
    "sensor_msgs/PointCloud2": """\
# A collection of N-dimensional points (2D structure given by height x width).
std_msgs/Header header
uint32 height
uint32 width
PointField[] fields
bool    is_bigendian
uint32  point_step
uint32  row_step
uint8[] data
bool is_dense
""",
    "sensor_msgs/NavSatStatus": """\
int8 STATUS_NO_FIX =  -1
int8 STATUS_FIX =      0
int8 STATUS_SBAS_FIX = 1
int8 STATUS_GBAS_FIX = 2
int8 status
uint16 SERVICE_GPS =     1
uint16 SERVICE_GLONASS = 2
uint16 SERVICE_COMPASS = 4
uint16 SERVICE_GALILEO = 8
uint16 service
""",
    "sensor_msgs/NavSatFix": """\
std_msgs/Header header
NavSatStatus status
float64 latitude
float64 longitude
float64 altitude
float64[9] position_covariance
uint8 COVARIANCE_TYPE_UNKNOWN = 0
uint8 COVARIANCE_TYPE_APPROXIMATED = 1
uint8 COVARIANCE_TYPE_DIAGONAL_KNOWN = 2
uint8 COVARIANCE_TYPE_KNOWN = 3
uint8 position_covariance_type
""",
    "sensor_msgs/Imu": """\
std_msgs/Header header
geometry_msgs/Quaternion orientation
float64[9] orientation_covariance
geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance
geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance
""",
    "nav_msgs/Odometry": """\
std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
""",
    "tf2_msgs/TFMessage": """\
geometry_msgs/TransformStamped[] transforms
""",
}

_FIELD = re.compile(r"^\s*([A-Za-z_][\w/]*)(?:\[[^\]]*\])?\s+([A-Za-z_]\w*)\s*(.*)$")


def _short(type_name: str) -> str:
    """``sensor_msgs/msg/PointCloud2`` -> ``sensor_msgs/PointCloud2``."""
    parts = type_name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return f"{parts[0]}/{parts[2]}"
    if len(parts) != 2:
        raise ValueError(f"message type {type_name!r}: expected 'package/msg/Name' or 'package/Name'")
    return type_name


@cache
def own_text(type_name: str) -> str:
    """The message's own ``.msg`` text (without its dependencies)."""
    short = _short(type_name)
    if short in _STANDARD:
        return _STANDARD[short]
    package, name = short.split("/")
    if package == "r3_msgs" and name in PROJECT_MESSAGES:
        return resources.files("r3_ops.logformat").joinpath("msg", f"{name}.msg").read_text(encoding="utf-8")
    raise ValueError(f"message type {type_name!r} is not one of the log format's messages "
                     f"({', '.join(known_types())})")


def dependencies(type_name: str) -> list[str]:
    """Every non-primitive type ``type_name`` uses, transitively, in order of first use."""
    order: list[str] = []

    def visit(short: str) -> None:
        package = short.split("/")[0]
        for line in own_text(short).splitlines():
            code = line.split("#", 1)[0]
            match = _FIELD.match(code)
            if match is None or "=" in match.group(3):
                continue  # blank, comment or constant
            field_type = match.group(1)
            if field_type in PRIMITIVES:
                continue
            dep = _short(field_type) if "/" in field_type else f"{package}/{field_type}"
            if dep not in order:
                order.append(dep)
                visit(dep)

    visit(_short(type_name))
    return order


@cache
def definition(type_name: str) -> str:
    """The full concatenated ``ros2msg`` schema text of ``type_name`` (``package/msg/Name``).

    The message's own text, then one ``MSG:`` block per dependency, as ``rosbag2`` writes them and
    ``mcap_ros2`` parses them.
    """
    parts = [own_text(type_name).rstrip("\n")]
    for dep in dependencies(type_name):
        parts.append(f"{SEPARATOR}\nMSG: {dep}\n{own_text(dep).rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


def known_types() -> tuple[str, ...]:
    """Every message type this module defines, as ``package/msg/Name``."""
    standard = tuple(f"{k.split('/')[0]}/msg/{k.split('/')[1]}" for k in _STANDARD)
    return standard + tuple(f"r3_msgs/msg/{name}" for name in PROJECT_MESSAGES)
