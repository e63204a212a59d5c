"""Table schemas, declared once (pyarrow). Every stage writes exactly these columns.

Conventions for every table:

- ``scenario``: the scenario name (``data_name`` of its summary, e.g. ``expert_scenario_001``).
- ``frame``: 1-based frame number at 10 Hz (frame 1 is the release's ``000001.json`` or the log's
  first front-left sweep).
- Frames: ``base_link`` (x forward, y left, z up, origin on the ground under the rear axle
  centre). Angles in radians; object headings counter-clockwise from the ego's x axis; the ego
  heading clockwise from north in [0, 2 pi), as in the release.
- A stored table's directory path names its partition (``location=../road_type=../hazards=..``)
  and scenario; its files hold exactly the columns declared here (``scenario`` included).
"""

from __future__ import annotations

import pyarrow as pa

POINT_CLOUDS = pa.schema([
    ("scenario", pa.string()),
    ("frame", pa.int32()),
    ("sensor", pa.uint8()),        # index into r3_ops.logformat.contract.SENSORS
    ("x", pa.float32()),           # m, base_link
    ("y", pa.float32()),
    ("z", pa.float32()),
    ("intensity", pa.float32()),   # 0..255 as VLP-16 reports it
    ("ring", pa.uint16()),         # laser index 0..15 in firing order
    # us after the frame time at which the point was captured (delta-encoded: a sweep's times
    # rise in firing order, so a point costs about 1.5 bytes instead of float32's 4 + zstd)
    pa.field("capture_dt_us", pa.int32(), metadata={"parquet_encoding": "DELTA_BINARY_PACKED"}),
])

LANE_COLUMNS: tuple[str, ...] = tuple(f"lane{i}_c{j}" for i in range(4) for j in range(4))
"""Four cubic lane models, Z = c3 X^3 + c2 X^2 + c1 X + c0 (m, X metres ahead, Z lateral)."""

EGO_STATES = pa.schema([
    ("scenario", pa.string()),
    ("frame", pa.int32()),
    ("time_s", pa.float64()),            # s since the scenario's first frame
    ("latitude_deg", pa.float64()),
    ("longitude_deg", pa.float64()),
    ("heading_rad", pa.float64()),       # clockwise from north, [0, 2 pi)
    ("speed_mps", pa.float64()),
    ("accel_lon_mps2", pa.float64()),
    ("accel_lat_mps2", pa.float64()),
    ("yaw_rate_rps", pa.float64()),      # counter-clockwise positive, as the release's omega
    *[(c, pa.float64()) for c in LANE_COLUMNS],
    ("lane_deviation_m", pa.float64()),
    ("decision", pa.int8()),             # opaque categorical driver decision code
    ("has_front_right", pa.bool_()),     # nearest front-right sweep within 50 ms
    ("has_rear", pa.bool_()),            # nearest rear sweep within 50 ms
    ("has_lanes", pa.bool_()),           # a lane message at or before the frame time
    ("complete", pa.bool_()),            # all of the above (and INS covering the frame time)
])

OBJECT_FIELDS: tuple[str, ...] = ("x", "y", "theta", "v", "ax", "omega", "l", "w")

TRACKS = pa.schema([
    ("scenario", pa.string()),
    ("frame", pa.int32()),
    ("id", pa.int64()),
    ("x", pa.float64()),       # m, ego frame, forward
    ("y", pa.float64()),       # m, ego frame, left
    ("theta", pa.float64()),   # rad, heading relative to the ego
    ("v", pa.float64()),       # m/s over ground (can be negative in the release)
    ("ax", pa.float64()),      # m/s^2
    ("omega", pa.float64()),   # rad/s
    ("l", pa.float64()),       # m
    ("w", pa.float64()),       # m
    ("age", pa.int32()),       # frames since the track's birth
])
"""Tracked objects, the release's object fields (release and logs chains alike)."""

GROUND_TRUTH = pa.schema([
    ("scenario", pa.string()),
    ("frame", pa.int32()),
    ("id", pa.int64()),
    ("vehicle_class", pa.string()),  # car, suv, truck
    ("parked", pa.bool_()),          # static parked car (clutter, not moving traffic)
    ("x", pa.float64()),             # m, box centre in base_link
    ("y", pa.float64()),
    ("z", pa.float64()),             # m, box centre height
    ("theta", pa.float64()),         # rad, relative to the ego
    ("v", pa.float64()),             # m/s over ground
    ("ax", pa.float64()),            # m/s^2
    ("omega", pa.float64()),         # rad/s
    ("l", pa.float64()),
    ("w", pa.float64()),
    ("h", pa.float64()),
])
"""Simulator ground truth from ``/ground_truth/objects`` (never read by perception)."""

OBJECT_LISTS = pa.schema([
    ("scenario", pa.string()),
    ("frame", pa.int32()),
    ("object_index", pa.int32()),
    ("cx", pa.float64()),          # m, box centre, base_link
    ("cy", pa.float64()),
    ("yaw", pa.float64()),         # rad, box heading (180-degree ambiguous)
    ("length", pa.float64()),      # m
    ("width", pa.float64()),       # m
    ("z_min", pa.float64()),       # m
    ("z_max", pa.float64()),       # m
    ("capture_dt_s", pa.float64()), # s after the frame time: mean capture time of its points
    ("point_count", pa.int32()),
    ("final_loss", pa.float64()),
    ("iterations", pa.int32()),
])
"""Detected vehicles per frame."""

TABLE_SCHEMAS: dict[str, pa.Schema] = {
    "point_clouds": POINT_CLOUDS,
    "ego_states": EGO_STATES,
    "tracks": TRACKS,
    "ground_truth": GROUND_TRUTH,
    "object_lists": OBJECT_LISTS,
}
"""Declared schemas by table name (tables not listed keep the schema their stage produces)."""
