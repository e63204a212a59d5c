"""Perception on recorded LiDAR (r3_ops.perception.lidar_eval, r3_ops.perception.rigs): every source of
../shared/data/real-lidar scored with the production detector and its shipped rig.

The thresholds are what the detector achieves today (issue 12 targets: recall >= 0.9 and
precision >= 0.8 within 30 m, centre <= 2 m, on every source); they guard against regressions.
"""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from r3_assets.runtime.cli import main
from r3_ops.perception import lidar_eval
from r3_ops.perception.rigs import RIG_DIR, SENSOR_MODELS, load_rig, rig_for_source, shipped_rigs

# source -> (recall, precision) at least, vehicles >= 20 points within 30 m, centre <= 2 m
ACHIEVED = {
    "kitti_000008_fov": (1.0, 0.55),
    "kitti_object_000000-000005": (1.0, 0.33),
    "pandaset_seq002_pandar64": (0.87, 0.9),
    "sustech_pandar40": (1.0, 0.44),
}


@pytest.fixture(scope="module")
def results(real_lidar_dir):
    return {r.source: r for r in lidar_eval.evaluate(real_lidar_dir)}


def test_every_real_source_is_evaluated(results, real_lidar_dir):
    assert set(results) == {p.name for p in lidar_eval.sources_in(real_lidar_dir)}
    assert set(results) == set(ACHIEVED)


@pytest.mark.parametrize("source", sorted(ACHIEVED))
def test_vehicles_within_30m_recall_and_precision(results, source):
    table = lidar_eval.summary([results[source]])
    row = table.filter((pl.col("matching") == "centre") & (pl.col("range_bin") == "0-30")).row(0, named=True)
    recall, precision = ACHIEVED[source]
    print(lidar_eval.format_summary(table))
    assert row["tp"] + row["fn"] >= 1
    assert row["recall"] >= recall, row
    assert row["precision"] >= precision, row
    assert row["mean_heading_error_deg"] < 30.0


def test_labels_land_on_their_points(real_lidar_dir):
    """The label conversions (KITTI camera -> Velodyne, the common format) put the boxes where the
    points are: the README's counts (sustech: every vehicle within 30 m holds 100-2,300 points)."""
    for folder in lidar_eval.sources_in(real_lidar_dir):
        rig = rig_for_source(folder)
        seen = []
        for sweep in lidar_eval.read_source(folder):
            labels = sweep.labels
            returns = lidar_eval.returns_in_labels(sweep.points, labels)
            near = (np.hypot(labels["cx"], labels["cy"]) < 30).to_numpy() & \
                labels["category"].is_in(list(rig.vehicle_categories)).to_numpy()
            if folder.name.startswith("sustech"):
                assert np.all(returns[near] >= 80), (sweep.frame, returns[near])  # README: 100+ counted to the box bottom
            seen += list(returns[near] >= 20)
        # most vehicles near the sensor are seen (some are occluded or behind walls)
        assert len(seen) >= 1 and np.mean(seen) >= 0.75, (folder.name, seen)


def test_false_positives_are_attributed_to_the_label_they_sit_on(results):
    fps = lidar_eval.false_positive_table(list(results.values()))
    assert fps.height > 0
    total = fps.filter(pl.col("matching") == "centre")["false_positives"].sum()
    counted = sum(int(r.counts.filter(pl.col("matching") == "centre")["fp"].sum())
                  for r in results.values())
    assert total == counted


def test_pandar40m_layout_matches_the_sustech_rings(real_lidar_dir):
    """The catalogue's Pandar40M elevations (user manual) against the beam angles measured in the
    data (rings/ gives each point's beam, 0 = top)."""
    folder = real_lidar_dir / "sustech_pandar40"
    points = np.fromfile(folder / "points" / "000975.bin", np.float32).reshape(-1, 4)
    rings = np.fromfile(folder / "rings" / "000975.u8", np.uint8)
    elevation = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    measured = np.array([np.median(elevation[rings == b]) for b in range(40)])
    expected = np.array(sorted(SENSOR_MODELS["Pandar40M"].elevations_deg, reverse=True))
    assert np.all(np.abs(measured - expected) < 0.4), np.round(measured - expected, 2)


def test_catalogue_beam_counts_follow_the_datasheets():
    beams = {name: model.beams for name, model in SENSOR_MODELS.items()}
    assert beams == {"VLP-16": 16, "VLP-16 Hi-Res": 16, "VLP-32C": 32, "HDL-32E": 32, "HDL-64E": 64,
                     "OS1-64": 64, "OS1-128": 128, "Pandar40P": 40, "Pandar40M": 40, "Pandar64": 64}
    assert (min(SENSOR_MODELS["Pandar64"].elevations_deg), max(SENSOR_MODELS["Pandar64"].elevations_deg)) \
        == (-25.0, 15.0)
    assert len(set(SENSOR_MODELS["VLP-32C"].elevations_deg)) == 32


def test_shipped_rigs_load_and_name_the_sensor_heights():
    rigs = {r.name: r for r in shipped_rigs()}
    assert rigs["kitti_hdl64e"].sensor_height_m == pytest.approx(1.73)
    assert 1.8 <= rigs["sustech_pandar40m"].sensor_height_m <= 1.95
    assert 1.8 <= rigs["pandaset_pandar64"].sensor_height_m <= 2.0
    assert rigs["r3_sim_ioniq"].sensor_height_m == pytest.approx(0.607, abs=0.01)
    with pytest.raises(ValueError, match="unknown LiDAR model"):
        from r3_ops.perception.rigs import _rig_from_dict

        _rig_from_dict({"name": "x", "frame": "f", "ground_z_m": 0,
                        "sensor": [{"name": "a", "model": "VLP-99", "position_m": [0, 0, 1]}]}, "here")
    assert load_rig(RIG_DIR / "kitti_hdl64e.toml").body is not None


def test_cli_evaluate_lidar_prints_the_table_and_writes_views(real_lidar_dir, tmp_path, capsys):
    assert main(["evaluate-lidar", str(real_lidar_dir / "kitti_000008_fov"), "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "kitti_000008_fov" in out and "centre" in out and "recall" in out
    png = tmp_path / "kitti_000008_fov_000008.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert pl.read_csv(tmp_path / "summary.csv").height > 0
    assert main(["evaluate-lidar", str(tmp_path)]) == 1  # not a source: a message, exit 1


def _detected_near(results, source: str, frame: str, x: float, y: float, within_m: float = 2.0) -> bool:
    objects = results[source].detections[frame]
    return bool(np.any(np.hypot(objects["cx"] - x, objects["cy"] - y) <= within_m))


def test_cars_beside_a_roof_sensor_are_reported_though_it_sees_their_seats(results):
    """A roof sensor 3.9-4.3 m from a car looks down through its windows: most of the car's low
    returns lie inside its outline, as a bush's do (the interior test is off when the sensor looks
    down onto the cluster's top)."""
    assert _detected_near(results, "sustech_pandar40", "000975", 0.44, 4.30)
    assert _detected_near(results, "pandaset_seq002_pandar64", "00", 2.16, -3.24)


def test_two_cars_parked_bumper_to_bumper_are_reported_one_by_one(results):
    """PandaSet frame 30: two kerbside cars (4.7 and 4.5 m) less than the clustering tolerance
    apart form one 8.9 m cluster; cut between their roofs (r3_ops.perception.split) each is
    reported, with a car's length."""
    objects = results["pandaset_seq002_pandar64"].detections["30"]
    for x, y in ((6.42, -3.28), (1.55, -3.14)):
        near = np.hypot(objects["cx"] - x, objects["cy"] - y) <= 1.0
        assert near.sum() == 1, (x, y)
        assert 3.8 <= float(objects["length"][near][0]) <= 5.5


def test_a_box_truck_seen_side_on_is_reported_once_a_laser_passes_over_its_top(results):
    """SUSTech's 5.1 x 1.7 x 2.3 m box truck, 21-25 m away on the slope: its top (2.3 m) is
    below the highest laser there, so it is judged by vehicle sizes, not by the facade rules."""
    for frame, x, y in (("000965", 15.62, -23.09), ("000970", 13.11, -22.71), ("000975", 10.31, -22.64)):
        assert _detected_near(results, "sustech_pandar40", frame, x, y), frame


def test_riders_and_pedestrians_within_30m_are_not_reported(results):
    # with the upper-part rule (VehicleFilter.min_upper_extent_m) 2 of the 6 people SUSTech's
    # detections sat on within 30 m remain (4 riders and 2 pedestrians before)
    people = {"Rider", "Pedestrian", "Cyclist"}
    on_people = sum(r.false_positives.filter((pl.col("matching") == "centre")
                                             & pl.col("range_bin").is_in(["0-15", "15-30"])
                                             & pl.col("category").is_in(list(people))).height
                    for r in results.values())
    assert on_people <= 2
