"""Detection quality's parts against hand-worked cases (r3_ops.perception.detection_quality):
box corners, bird's-eye IoU, returns inside a box, and one frame's counts and errors."""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest
import shapely

from r3_ops.config.perception import QualityConfig
from r3_ops.perception.detection_quality import (COUNT_COLUMNS, MATCHINGS, bev_iou, box_polygons,
                                                 count_frame, range_bin, returns_in_boxes)


def test_box_corners_of_a_rotated_box():
    [poly] = box_polygons([1.0], [2.0], [math.pi / 2], [4.0], [2.0])  # 4 m long, pointing +y
    corners = sorted((round(x, 9), round(y, 9)) for x, y in poly.exterior.coords[:-1])
    assert corners == [(0.0, 0.0), (0.0, 4.0), (2.0, 0.0), (2.0, 4.0)]


def test_bev_iou_of_hand_worked_pairs():
    a = box_polygons([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, math.pi / 4],
                     [2.0, 2.0, 2.0], [2.0, 2.0, 2.0])
    b = box_polygons([1.0, 5.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0],
                     [2.0, 2.0, 2.0], [2.0, 2.0, 2.0])
    iou = bev_iou(a, b)
    assert iou[0, 0] == pytest.approx(2.0 / 6.0)   # half overlap: 2 m^2 of 4 + 4 - 2
    assert iou[1, 1] == 0.0                          # 5 m apart
    # a square turned 45 degrees on an equal square: the octagon of side 2 (sqrt 2 - 1)
    octagon = 8 * (math.sqrt(2) - 1)
    assert iou[2, 2] == pytest.approx(octagon / (8 - octagon))
    assert bev_iou(a[:0], b).shape == (0, 3)


def test_returns_in_a_box_count_points_inside_grown_by_the_margin_above_the_clearance():
    truth = pl.DataFrame({"scenario": ["s"], "frame": [1], "x": [10.0], "y": [0.0], "z": [0.75],
                          "theta": [math.pi / 2], "l": [4.0], "w": [2.0], "h": [1.5]})
    points = pl.DataFrame({  # box along y: |x - 10| <= 1.1, |y| <= 2.1 (margin 0.1)
        "scenario": ["s"] * 7 + ["t"], "frame": [1] * 7 + [1],
        "x": [10.0, 11.05, 11.2, 10.0, 10.0, 10.0, 10.0, 10.0],
        "y": [0.0, 0.0, 0.0, 2.05, 2.2, 0.0, 0.0, 0.0],
        "z": [0.75, 0.75, 0.75, 0.75, 0.75, 0.1, 1.55, 0.75],  # road (0.1) below the clearance
    })
    assert returns_in_boxes(truth, points, margin_m=0.1, clearance_m=0.2).tolist() == [4]


def test_one_frame_counts_a_match_a_false_positive_and_a_miss_with_their_errors():
    config = QualityConfig(min_returns=1)
    edges = np.asarray(config.range_bins_m)
    tables = {m: np.zeros((edges.size - 1, len(COUNT_COLUMNS))) for m in MATCHINGS}
    # detections: one 0.3 m beside the truth at 10 m (heading off by 0.1 rad, 0.5 m longer),
    # one at 40 m on nothing; truths: the one at 10 m and one at 20 m nobody found
    det = [np.array([10.0, 40.0]), np.array([0.3, 0.0]), np.array([0.1, 0.0]),
           np.array([5.0, 4.0]), np.array([1.8, 1.8])]
    gt = [np.array([10.0, 20.0]), np.array([0.0, 0.0]), np.array([0.0, 0.0]),
          np.array([4.5, 4.5]), np.array([1.8, 1.8])]
    unmatched = count_frame(tables, det, gt, np.array([True, True]), edges, config)
    for matching in MATCHINGS:
        table = tables[matching]
        assert table[:, :3].tolist() == [[1, 0, 0], [0, 0, 1], [0, 1, 0]]  # tp fp fn per bin
        assert table[0, 3:].tolist() == pytest.approx([0.1, 0.5, 0.0, 0.3])
        assert unmatched[matching].tolist() == [1]
    # the same truth not evaluated (too few returns): its match counts neither way
    tables = {m: np.zeros((edges.size - 1, len(COUNT_COLUMNS))) for m in MATCHINGS}
    count_frame(tables, det, gt, np.array([False, True]), edges, config)
    assert tables["centre"][:, :3].tolist() == [[0, 0, 0], [0, 0, 1], [0, 1, 0]]
    assert range_bin(np.array([0.0, 14.99, 15.0, 49.9, 50.0, -1.0]), edges).tolist() == [
        0, 0, 1, 2, -1, -1]


def test_iou_matches_shapely_on_random_boxes():
    rng = np.random.default_rng(4)
    a = box_polygons(rng.uniform(-3, 3, 20), rng.uniform(-3, 3, 20), rng.uniform(-3, 3, 20),
                     rng.uniform(2, 6, 20), rng.uniform(1, 2.5, 20))
    b = box_polygons(rng.uniform(-3, 3, 15), rng.uniform(-3, 3, 15), rng.uniform(-3, 3, 15),
                     rng.uniform(2, 6, 15), rng.uniform(1, 2.5, 15))
    expected = [[p.intersection(q).area / p.union(q).area for q in b] for p in a]
    np.testing.assert_allclose(bev_iou(a, b), expected, atol=1e-12)
    assert all(isinstance(p, shapely.Polygon) for p in a)


def _truth_rows(rows: list[tuple]) -> pl.DataFrame:
    """GROUND_TRUTH rows of one frame from (class, parked, x, y, l, w, h)."""
    from r3_ops.core.schemas import GROUND_TRUTH

    n = len(rows)
    cls, parked, x, y, l, w, h = (list(c) for c in zip(*rows))
    return pl.DataFrame({"scenario": ["s"] * n, "frame": [1] * n, "id": list(range(n)), "vehicle_class": cls,
                         "parked": parked, "x": x, "y": y, "z": [hh / 2 for hh in h], "theta": [0.0] * n,
                         "v": [0.0] * n, "ax": [0.0] * n, "omega": [0.0] * n, "l": l, "w": w, "h": h},
                        schema=pl.Schema(GROUND_TRUTH))


def _cloud_inside(truth: pl.DataFrame, per_box: int = 40) -> pl.DataFrame:
    """``per_box`` points at the middle height of every truth box."""
    from r3_ops.core.schemas import POINT_CLOUDS

    rng = np.random.default_rng(0)
    xs, ys, zs = [], [], []
    for row in truth.iter_rows(named=True):
        xs += list(row["x"] + rng.uniform(-0.3, 0.3, per_box) * row["l"])
        ys += list(row["y"] + rng.uniform(-0.3, 0.3, per_box) * row["w"])
        zs += [row["z"]] * per_box
    n = len(xs)
    return pl.DataFrame({"scenario": ["s"] * n, "frame": np.ones(n, np.int32), "sensor": np.zeros(n, np.uint8),
                         "x": np.float32(xs), "y": np.float32(ys), "z": np.float32(zs),
                         "intensity": np.zeros(n, np.float32), "ring": np.zeros(n, np.uint16),
                         "capture_dt_us": np.zeros(n, np.int32)},
                        schema=pl.Schema(POINT_CLOUDS))


def test_box_containing_agrees_with_shapely_and_takes_the_first_box_in_order():
    from r3_ops.perception.detection_quality import box_containing

    rng = np.random.default_rng(3)
    boxes = [rng.uniform(-10, 10, 12), rng.uniform(-10, 10, 12), rng.uniform(-np.pi, np.pi, 12),
             rng.uniform(0.5, 8.0, 12), rng.uniform(0.5, 3.0, 12)]
    x, y = rng.uniform(-14, 14, 2000), rng.uniform(-14, 14, 2000)
    got = box_containing(x, y, *boxes)
    polygons = box_polygons(*boxes)
    points = shapely.points(x, y)
    contains = np.stack([shapely.contains(p, points) for p in polygons], axis=1)
    first = np.where(contains.any(axis=1), np.argmax(contains, axis=1), -1)
    assert np.array_equal(got, first) and (got >= 0).sum() > 200
    # grown by a margin: a point 0.3 m beyond the end of an axis-aligned 4 m box
    assert box_containing([2.3], [0.0], [0.0], [0.0], [0.0], [4.0], [2.0]).tolist() == [-1]
    assert box_containing([2.3], [0.0], [0.0], [0.0], [0.0], [4.0], [2.0], margin_m=0.5).tolist() == [0]
    assert box_containing([], [], *boxes).size == 0


def test_counts_per_object_class_find_vehicles_by_class_and_name_what_false_positives_sit_on():
    from r3_ops.core.schemas import OBJECT_LISTS
    from r3_ops.perception.detection_quality import class_table, detection_counts, quality_by

    truth = _truth_rows([("car", False, 10.0, 0.0, 4.6, 1.8, 1.45), ("bus", False, 20.0, 4.0, 12.1, 2.55, 3.1),
                         ("van", True, 8.0, -5.0, 5.2, 2.0, 2.0), ("bollard", True, 6.0, 7.0, 0.2, 0.2, 0.95),
                         ("pedestrian", False, 25.0, -6.0, 0.5, 0.5, 1.7)])
    # found: the car and the bus; missed: the van; reported as vehicles: the bollard, the pedestrian,
    # and one detection on bare ground
    detections = [(10.1, 0.0, 4.5, 1.8), (20.0, 4.1, 12.0, 2.5), (6.0, 7.0, 4.0, 1.7), (25.0, -6.0, 4.0, 1.7),
                  (40.0, 20.0, 4.0, 1.7)]
    n = len(detections)
    objects = pl.DataFrame({"scenario": ["s"] * n, "frame": [1] * n, "cx": [d[0] for d in detections],
                            "cy": [d[1] for d in detections], "yaw": [0.0] * n,
                            "length": [d[2] for d in detections], "width": [d[3] for d in detections]})
    objects = pl.DataFrame({name: objects[name] if name in objects.columns else [None] * n
                            for name in OBJECT_LISTS.names}).cast(
        {name: pl.from_arrow(OBJECT_LISTS.empty_table()).schema[name] for name in OBJECT_LISTS.names})
    counts = detection_counts(objects, truth, _cloud_inside(truth), QualityConfig())
    table = {row["object_class"]: row for row in class_table(counts).iter_rows(named=True)}
    assert (table["car"]["found"], table["bus"]["found"], table["van"]["found"]) == (1, 1, 0)
    assert (table["car"]["recall"], table["van"]["recall"]) == (1.0, 0.0)
    assert table["bollard"]["evaluated"] == 0 and table["bollard"]["reported_as_vehicle"] == 1
    assert table["pedestrian"]["reported_as_vehicle"] == 1
    assert table["unlabelled"]["reported_as_vehicle"] == 1
    assert sum(row["reported_as_vehicle"] for row in table.values()) == 3
    total = quality_by(counts, ["matching"]).filter(pl.col("matching") == "iou").row(0, named=True)
    assert (total["tp"], total["fp"], total["fn"]) == (2, 3, 1)  # non-vehicles are never matched
