"""Detection end to end (r3_ops.perception.detect) and its scoring (r3_ops.perception.detection_quality).

Simulated: the crowned, sloped road of test_ground with cars, a parked car, a truck and clutter.
Real sweeps (KITTI, PandaSet, SUSTech, with their rig files and one detector configuration) are
scored in test_lidar_eval.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pytest
from support.road import VEHICLES, road_frame, road_height

from r3_ops.perception.detect import DEFAULT, OBJECT_COLUMNS, detect, detect_frame
from r3_ops.perception.detection_quality import (QualityConfig, bev_iou, bev_png, box_polygons, detection_counts,
                                      quality_by, returns_in_boxes, summarize_quality)
from r3_ops.core.schemas import GROUND_TRUTH, OBJECT_LISTS, POINT_CLOUDS

CLASSES = ["car", "car", "car", "car", "truck", "car"]
PARKED = [False, False, False, True, False, False]


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    return road_frame(seed=2)


def _ground_truth(scenario: str = "s", frame_number: int = 1) -> pl.DataFrame:
    z = road_height(VEHICLES[:, 0], VEHICLES[:, 1]) + VEHICLES[:, 4] / 2
    n = len(VEHICLES)
    return pl.DataFrame({
        "scenario": [scenario] * n, "frame": [frame_number] * n, "id": list(range(n)),
        "vehicle_class": CLASSES, "parked": PARKED,
        "x": VEHICLES[:, 0], "y": VEHICLES[:, 1], "z": z, "theta": VEHICLES[:, 5],
        "v": [0.0] * n, "ax": [0.0] * n, "omega": [0.0] * n,
        "l": VEHICLES[:, 2], "w": VEHICLES[:, 3], "h": VEHICLES[:, 4],
    }, schema=pl.Schema(GROUND_TRUTH))


def _point_table(xyz: np.ndarray, scenario: str = "s", frame_number: int = 1) -> pl.DataFrame:
    n = len(xyz)
    return pl.DataFrame({
        "scenario": [scenario] * n, "frame": np.full(n, frame_number, np.int32),
        "sensor": np.zeros(n, np.uint8), "x": xyz[:, 0].astype(np.float32),
        "y": xyz[:, 1].astype(np.float32), "z": xyz[:, 2].astype(np.float32),
        "intensity": np.zeros(n, np.float32), "ring": np.zeros(n, np.uint16),
        "capture_dt_us": np.zeros(n, np.int32),
    }, schema=pl.Schema(POINT_CLOUDS))


def test_every_visible_vehicle_is_found_and_clutter_is_not(frame):
    objects = detect_frame(frame, DEFAULT)
    assert set(objects) == set(OBJECT_COLUMNS)
    gt = _ground_truth()
    returns = returns_in_boxes(gt, _point_table(frame))
    # the truck 35 m ahead hides behind the car at 14 m but for a corner: a partial box on it
    visible = (returns >= 100) & (np.array(CLASSES) == "car")
    assert visible.sum() == 5
    iou = bev_iou(box_polygons(objects["cx"], objects["cy"], objects["yaw"], objects["length"],
                               objects["width"]),
                  box_polygons(gt["x"], gt["y"], gt["theta"], gt["l"], gt["w"]))
    assert np.all(iou[:, visible].max(axis=0) >= 0.5)
    # guard rail, wall, poles and trees give no detection: every detection lies on a vehicle
    assert np.all(iou.max(axis=1) > 0.1)
    assert np.all(np.diff(np.hypot(objects["cx"], objects["cy"])) >= 0)
    assert objects["object_index"].tolist() == list(range(len(objects["cx"])))
    assert np.all(objects["length"] >= objects["width"])
    assert np.all(objects["z_max"] > objects["z_min"])


def test_detect_table_has_object_lists_schema_sorted_by_frame(frame):
    other = road_frame(seed=3)
    points = pl.concat([_point_table(other, "b", 2), _point_table(frame, "a", 7),
                        _point_table(frame, "b", 1)])
    table = detect(points.to_arrow(), DEFAULT)
    assert table.schema == OBJECT_LISTS
    out = pl.from_arrow(table)
    keys = out.select("scenario", "frame", "object_index").rows()
    assert keys == sorted(keys)
    single = detect_frame(frame, DEFAULT)
    a7 = out.filter((pl.col("scenario") == "a") & (pl.col("frame") == 7))
    assert np.allclose(a7["cx"].to_numpy(), single["cx"])  # same frame, same objects
    assert set(out["frame"].unique().to_list()) == {1, 2, 7}
    # a table already in frame order (as the point clouds are stored) is not sorted again
    assert detect(points.sort(["scenario", "frame"], maintain_order=True), DEFAULT).equals(table)
    assert detect(points.head(0), DEFAULT).num_rows == 0


def test_detect_rejects_tables_without_coordinates():
    with pytest.raises(ValueError, match="lacks columns"):
        detect(pa.table({"scenario": ["a"], "frame": [1], "x": [0.0]}), DEFAULT)


def test_quality_counts_on_the_simulated_frame(frame):
    points = _point_table(frame)
    objects = pl.from_arrow(detect(points, DEFAULT))
    gt = _ground_truth()
    counts = detection_counts(objects, gt, points, QualityConfig())
    summary = quality_by(counts, ["matching", "range_bin"]).filter(pl.col("range_bin") == "all")
    counted = int((returns_in_boxes(gt, points) >= 20).sum())
    for row in summary.iter_rows(named=True):
        # every counted vehicle, the truck behind a car (a partial view) perhaps excepted
        assert row["tp"] + row["fn"] == counted and row["fn"] <= 1 and row["fp"] <= 1
        assert row["mean_heading_error_deg"] < 3.0 and row["mean_centre_error_m"] < 0.5


def test_quality_counts_known_cases():
    """One exact, one shifted 2 m (FP + FN), one 0.7 m off (centre match only), one too few returns."""
    gt = _ground_truth().head(4).with_columns(
        pl.Series("x", [10.0, 20.0, -12.0, 40.0]), pl.Series("y", [0.0, 0.0, 0.0, 0.0]),
        pl.Series("theta", [0.0, 0.0, 0.0, 0.0]), pl.Series("l", [4.0] * 4),
        pl.Series("w", [2.0] * 4), pl.Series("z", [0.75] * 4), pl.Series("h", [1.5] * 4))
    # 30 points inside each box except the last (5 points)
    rng = np.random.default_rng(0)
    pts = np.concatenate([np.column_stack([rng.uniform(x - 1.9, x + 1.9, n), rng.uniform(-0.9, 0.9, n),
                                           rng.uniform(0.1, 1.4, n)])
                          for x, n in ((10.0, 30), (20.0, 30), (-12.0, 30), (40.0, 5))])
    det = pl.DataFrame({"scenario": ["s"] * 3, "frame": [1] * 3, "object_index": [0, 1, 2],
                        "cx": [10.0, 22.0, -12.0], "cy": [0.0, 0.0, 0.7], "yaw": [0.02, 0.0, 0.0],
                        "length": [4.2, 4.0, 4.0], "width": [2.0, 2.0, 2.0], "z_min": [0.0] * 3,
                        "z_max": [1.5] * 3, "capture_dt_s": [0.0] * 3, "point_count": [30] * 3,
                        "final_loss": [0.0] * 3, "iterations": [1] * 3},
                       schema=pl.Schema(OBJECT_LISTS))
    counts = detection_counts(det, gt, _point_table(pts), QualityConfig())
    total = counts.group_by("matching").agg(pl.col("tp", "fp", "fn").sum()).sort("matching")
    assert total.rows() == [("centre", 2, 1, 1), ("iou", 1, 2, 2)]
    first = counts.filter((pl.col("matching") == "iou") & (pl.col("range_bin") == "0-15")).row(0, named=True)
    assert first["tp"] == 1 and abs(first["length_error_sum_m"] - 0.2) < 1e-9
    assert abs(first["heading_error_sum_rad"] - 0.02) < 1e-9
    # partitions add up: scoring twice the same data doubles the counts
    doubled = summarize_quality(pl.concat([counts, counts]))
    single = summarize_quality(counts)
    assert doubled["tp"].to_list() == [2 * v for v in single["tp"].to_list()]
    assert doubled["precision"].to_list() == single["precision"].to_list()


def test_bev_png_is_a_png_image(frame):
    points = _point_table(frame)
    png = bev_png(frame, detect_frame(frame, DEFAULT), _ground_truth())
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    image = matplotlib.image.imread(io.BytesIO(png), format="png")
    assert image.shape[0] >= 400 and image.shape[1] >= 400
    assert len(bev_png(points, pl.from_arrow(detect(points, DEFAULT)), _ground_truth())) > 1000




def _surface(rng, x, y, z, n):
    return np.column_stack([rng.uniform(*x, n), rng.uniform(*y, n), rng.uniform(*z, n)])


def test_upper_extent_tells_a_car_from_a_cyclist_whatever_stray_returns_sit_on_top():
    from r3_ops.perception.detect import _upper_extent

    rng = np.random.default_rng(4)
    car = np.vstack([_surface(rng, (0, 4.2), (-0.9, -0.85), (0.2, 1.45), 600),  # side panel
                     _surface(rng, (0.6, 3.4), (-0.65, 0.65), (1.4, 1.48), 200),  # roof
                     [[2.0, 0.0, 2.3], [2.1, 0.1, 2.4]]])  # two returns off a branch above it
    cyclist = np.vstack([_surface(rng, (10.0, 11.7), (-0.05, 0.05), (0.2, 1.0), 150),  # bicycle
                         _surface(rng, (10.6, 11.1), (-0.22, 0.22), (1.0, 1.75), 150)])  # rider
    points = np.vstack([car, cyclist])
    labels = np.repeat([0, 1], [len(car), len(cyclist)]).astype(np.int64)
    vf = DEFAULT.vehicle
    extent = _upper_extent(points, points[:, 2], labels, 2, np.array([0, 1]), np.array([2.1, 10.85]),
                           np.zeros(2), np.zeros(2), vf.upper_top_rank, vf.upper_band_m)
    assert extent[0] > 2.5  # the roof and window line, not the two branch returns
    assert extent[1] < vf.min_upper_extent_m < 1.0  # one person's shoulders and head


def test_behind_an_obstacle_the_lowest_visible_height_is_the_first_ray_over_its_shadow():
    from r3_ops.config.perception import VLP16_ELEVATIONS_DEG
    from r3_ops.perception.detect import lowest_visible_height

    # a low sensor (0.6 m), a car 21 m away behind a 0.9 m median barrier 17.5 m away
    sensor, car, barrier = 0.6, 21.0, (17.5, 0.9)
    shadow = sensor + car * (barrier[1] - sensor) / barrier[0]  # 0.96 m
    rays = sensor + car * np.tan(np.radians(np.asarray(VLP16_ELEVATIONS_DEG)))
    first_over = rays[rays >= shadow].min()  # 1.33 m: the rings are 0.49 m apart there
    assert first_over > shadow + 0.3  # the shadow alone would drop the car as floating
    got = lowest_visible_height(np.array([car, car]), np.array([sensor, sensor]),
                                VLP16_ELEVATIONS_DEG, np.array([0.15, shadow]))
    assert got[1] == pytest.approx(first_over)
    assert got[0] == pytest.approx(rays[rays >= 0.15].min())
    assert np.isinf(lowest_visible_height(np.array([car]), np.array([sensor]), VLP16_ELEVATIONS_DEG,
                                          np.array([20.0]))[0])  # no ray reaches 20 m up there


def test_a_barrier_just_in_front_of_a_vehicle_shadows_its_far_end_too():
    from r3_ops.perception.detect import _occluder_shadow

    # seen from a 0.6 m sensor at the origin: a 0.9 m median barrier along y = 10 m, and 2 m
    # behind it a car's side (x -9 to -4.4 m) whose lower part the barrier hides; the barrier
    # crosses the rays to the car's far end at 12.5 m, beyond the car's nearest range (12.8 m
    # less the 0.5 m gap: what the shadow was once measured from), but before the points there
    # (15 m away); and a car on the open right
    x = np.arange(-20.0, 20.0, 0.05)
    barrier = np.column_stack([x, np.full_like(x, 10.0), np.full_like(x, 0.9)])
    side = np.arange(-9.0, -4.4, 0.05)
    car = np.vstack([np.column_stack([side, np.full_like(side, 12.0), np.full_like(side, z)])
                     for z in (1.0, 1.3, 1.6)])
    open_car = car * np.array([1.0, -1.0, 1.0]) - np.array([0.0, 0.0, 0.6])
    points = np.vstack([barrier, car, open_car])
    labels = np.repeat([0, 1, 2], [len(barrier), len(car), len(open_car)]).astype(np.int64)
    ranges = np.hypot(points[:, 0], points[:, 1])
    shadow = _occluder_shadow(points, points[:, 2], ranges, labels, np.array([1, 2]), DEFAULT)
    # along every ray the line over the barrier's top reaches 0.6 + 0.3 * 12 / 10 m at the car
    assert shadow[0] == pytest.approx(0.96, abs=0.02)
    assert shadow[1] == 0.0  # nothing in front of the other car
