"""Tracking quality (issue 5): CLEAR-MOT / identity counts, motion errors, noisy detections,
synthetic scenes, and the tracker's quality on noisy ground truth of a multi-lane road."""

from __future__ import annotations

import numpy as np
import polars as pl
import pyarrow as pa
import pytest

from r3_ops.tracking import track
from r3_ops.core.schemas import EGO_STATES, GROUND_TRUTH, OBJECT_LISTS, TRACKS
from r3_ops.sim.synthetic import integrate_motion, scene_from_world, synthetic_traffic
from r3_ops.tracking.tracking_quality import (COUNT_COLUMNS, NoiseConfig, QualityConfig,
                                              detector_and_reference_quality, noisy_detections,
                                              summarize_quality, tracking_quality)


def _two_car_truth() -> pa.Table:
    n = 40
    ego = integrate_motion(n, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0)
    cars = [{**integrate_motion(n, 15.0, 0.0, 0.0, 10.0, 0.5, 0.0), "id": 0},
            {**integrate_motion(n, 10.0, 3.5, 0.0, 12.0, 0.0, 0.05), "id": 1}]
    return scene_from_world("q", ego, cars)[1]


def _as_tracks(truth: pa.Table) -> pl.DataFrame:
    """Perfect tracks: the truth itself in the TRACKS schema."""
    df = pl.from_arrow(truth)
    return df.select("scenario", "frame", "id", "x", "y", "theta", "v", "ax", "omega", "l", "w",
                     pl.lit(1, pl.Int32).alias("age"))


def test_perfect_tracks_score_mota_idf1_one_and_zero_errors():
    truth = _two_car_truth()
    row = tracking_quality(_as_tracks(truth), truth).row(0, named=True)
    assert row["num_objects"] == 80 and row["num_matches"] == 80
    assert row["mota"] == 1.0 and row["idf1"] == 1.0 and row["motp_m"] == 0.0
    assert row["speed_rmse_mps"] == 0.0 and row["yaw_rate_rmse_rps"] == 0.0


def test_id_swap_counts_switches_and_lowers_mota_and_idf1():
    truth = _two_car_truth()
    tracks = _as_tracks(truth).with_columns(
        pl.when(pl.col("frame") > 20).then(1 - pl.col("id")).otherwise(pl.col("id"))
        .alias("id"))
    row = tracking_quality(tracks, truth).row(0, named=True)
    assert row["num_switches"] == 2
    assert row["mota"] == pytest.approx(1 - 2 / 80)
    assert row["idf1"] == pytest.approx(0.5)          # each id right for half of its frames


def test_motion_errors_and_offsets_are_measured_and_flipped_headings_compared_reversed():
    truth = _two_car_truth()
    tracks = _as_tracks(truth).with_columns(pl.col("x") + 0.3, pl.col("v") + 0.5)
    row = tracking_quality(tracks, truth).row(0, named=True)
    assert row["motp_m"] == pytest.approx(0.3)
    assert row["speed_rmse_mps"] == pytest.approx(0.5)
    # the same motion described facing the other way (theta + pi, v and ax negated): no error
    turned = _as_tracks(truth).with_columns((pl.col("theta") + np.pi), -pl.col("v"), -pl.col("ax"))
    row = tracking_quality(turned, truth).row(0, named=True)
    assert row["speed_rmse_mps"] == pytest.approx(0.0, abs=1e-12)
    assert row["accel_rmse_mps2"] == pytest.approx(0.0, abs=1e-12)


def test_far_and_parked_vehicles_are_distractors_not_false_positives():
    truth = pl.from_arrow(_two_car_truth())
    far = truth.filter(pl.col("id") == 0).with_columns(pl.col("x") + 40.0, pl.lit(5, pl.Int64).alias("id"))
    parked = truth.filter(pl.col("id") == 1).with_columns(pl.col("y") - 10.0, pl.lit(True)
                                                          .alias("parked"), pl.lit(6, pl.Int64).alias("id"))
    everything = pl.concat([truth, far, parked])
    tracks = _as_tracks(everything.to_arrow())        # tracks on the distractors too
    row = tracking_quality(tracks, everything).row(0, named=True)
    assert row["num_objects"] == 80 and row["num_false_positives"] == 0 and row["mota"] == 1.0
    ghost = _as_tracks(truth.to_arrow()).filter(pl.col("id") == 0).with_columns(
        pl.col("y") + 8.0, pl.lit(9, pl.Int64).alias("id"))     # a track on nothing at all
    row = tracking_quality(pl.concat([_as_tracks(truth.to_arrow()), ghost]), truth).row(
        0, named=True)
    assert row["num_false_positives"] == 40
    with_parked = tracking_quality(tracks, everything, QualityConfig(include_parked=True))
    assert with_parked["num_objects"][0] == 120


def test_scenario_without_evaluated_truth_counts_false_positives_and_leaves_mota_undefined():
    truth = pl.from_arrow(_two_car_truth()).with_columns(pl.col("x") + 100.0)   # all beyond 30 m
    ghost = _as_tracks(_two_car_truth()).filter(pl.col("id") == 0)             # 40 track rows
    row = tracking_quality(ghost, truth).row(0, named=True)
    assert row["num_objects"] == 0 and row["num_false_positives"] == 40
    assert row["mota"] is None and row["motp_m"] is None and row["idf1"] == 0.0


def test_summarize_quality_equals_scoring_all_scenarios_at_once():
    ego_a, truth_a = synthetic_traffic("a", 150, seed=1)
    ego_b, truth_b = synthetic_traffic("b", 150, seed=2)
    det = noisy_detections(pa.concat_tables([truth_a, truth_b]), NoiseConfig(), seed=4)
    tracks = track.run(det, pa.concat_tables([ego_a, ego_b]))
    rows = tracking_quality(tracks, pa.concat_tables([truth_a, truth_b]))
    assert rows["scenario"].to_list() == ["a", "b"]
    overall = summarize_quality(rows).row(0, named=True)
    for column in COUNT_COLUMNS:
        assert overall[column] == pytest.approx(rows[column].sum())
    idtp, idfp, idfn = (rows[c].sum() for c in ("idtp", "idfp", "idfn"))
    assert overall["idf1"] == pytest.approx(2 * idtp / (2 * idtp + idfp + idfn))
    by_scenario = summarize_quality(rows, by=["scenario"])
    assert by_scenario["mota"].to_list() == pytest.approx(rows["mota"].to_list())


def test_noisy_detections_have_the_configured_noise_and_are_deterministic():
    _, truth = synthetic_traffic("n", 300, seed=3)
    noise = NoiseConfig(position_std_m=0.25, heading_std_rad=0.04, flip_probability=0.3,
                        size_std_m=0.1, dropout_probability=0.1, max_range_m=50.0)
    det = noisy_detections(truth, noise, seed=9)
    assert det.schema == OBJECT_LISTS
    assert np.isnan(det["final_loss"].to_numpy()).all()       # no box fit behind these boxes
    same = noisy_detections(truth, noise, seed=9).drop_columns(["final_loss"])
    other = noisy_detections(truth, noise, seed=10).drop_columns(["final_loss"])
    assert det.drop_columns(["final_loss"]).equals(same)
    assert not det.drop_columns(["final_loss"]).equals(other)
    truth_df = pl.from_arrow(truth)
    in_range = truth_df.filter(pl.col("x") ** 2 + pl.col("y") ** 2 <= 50.0 ** 2)
    assert det.num_rows / in_range.height == pytest.approx(0.9, abs=0.02)
    # pair each detection with its truth box (nearest in the same frame)
    det_df = pl.from_arrow(det)
    pairs = det_df.join(in_range, on=["scenario", "frame"]).with_columns(
        ((pl.col("cx") - pl.col("x")) ** 2 + (pl.col("cy") - pl.col("y")) ** 2).alias("d2"))
    pairs = pairs.sort("d2").group_by("scenario", "frame", "object_index").first()
    assert pairs.height == det.num_rows
    offsets = np.concatenate([(pairs["cx"] - pairs["x"]).to_numpy(),
                              (pairs["cy"] - pairs["y"]).to_numpy()])
    assert offsets.std() == pytest.approx(0.25, rel=0.05)
    turn = (pairs["yaw"] - pairs["theta"]).to_numpy()
    flipped = np.abs((turn + np.pi) % (2 * np.pi) - np.pi) > np.pi / 2
    assert flipped.mean() == pytest.approx(0.3, abs=0.02)
    heading_noise = (turn + np.pi / 2) % np.pi - np.pi / 2
    assert heading_noise.std() == pytest.approx(0.04, rel=0.05)
    assert (pairs["length"] - pairs["l"]).std() == pytest.approx(0.1, rel=0.1)


def test_synthetic_traffic_truth_motion_agrees_with_its_positions():
    ego, truth = synthetic_traffic("m", 200, seed=5)
    assert ego.schema == EGO_STATES and truth.schema == GROUND_TRUTH
    ego_df = pl.from_arrow(ego)
    # world positions from the ego-frame truth and the ego's integrated pose
    heading = np.pi / 2 - ego_df["heading_rad"].to_numpy()
    speed = ego_df["speed_mps"].to_numpy()
    ex = np.concatenate([[0.0], np.cumsum(0.1 * 0.5 * (speed[1:] * np.cos(heading[1:])
                                                       + speed[:-1] * np.cos(heading[:-1])))])
    ey = np.concatenate([[0.0], np.cumsum(0.1 * 0.5 * (speed[1:] * np.sin(heading[1:])
                                                       + speed[:-1] * np.sin(heading[:-1])))])
    car = pl.from_arrow(truth).filter((pl.col("id") == 3)).sort("frame")
    f = car["frame"].to_numpy() - 1
    wx = ex[f] + np.cos(heading[f]) * car["x"].to_numpy() - np.sin(heading[f]) * car["y"]
    wy = ey[f] + np.sin(heading[f]) * car["x"].to_numpy() + np.cos(heading[f]) * car["y"]
    speed_from_positions = np.hypot(np.diff(wx), np.diff(wy)) / 0.1
    mid_speed = 0.5 * (car["v"].to_numpy()[1:] + car["v"].to_numpy()[:-1])
    assert np.abs(speed_from_positions - np.abs(mid_speed)).max() < 0.05
    yaw_rate = np.diff(np.unwrap(heading[f] + car["theta"].to_numpy())) / 0.1
    mid_rate = 0.5 * (car["omega"].to_numpy()[1:] + car["omega"].to_numpy()[:-1])
    assert np.abs(yaw_rate - mid_rate).max() < 1e-3


def test_tracker_on_noisy_ground_truth_of_a_multilane_road_meets_the_targets():
    """Issue 5 targets on noisy ground truth (default NoiseConfig: 0.2 m, 0.05 rad, half the
    headings flipped, 5 % dropouts), vehicles within 30 m: MOTA and IDF1 >= 0.85, speed RMSE
    <= 0.5 m/s."""
    ego, truth = synthetic_traffic("road", 400, seed=7)
    tracks = track.run(noisy_detections(truth, NoiseConfig(), seed=7), ego)
    assert tracks.schema == TRACKS
    row = tracking_quality(tracks, truth).row(0, named=True)
    assert row["num_objects"] > 2000
    assert row["mota"] >= 0.85 and row["idf1"] >= 0.85
    assert row["speed_rmse_mps"] <= 0.5
    assert row["yaw_rate_rmse_rps"] <= 0.05


def test_tracking_quality_rejects_tracks_of_a_scenario_not_scored():
    truth = _two_car_truth()
    tracks = _as_tracks(truth).with_columns(pl.lit("other").alias("scenario"))
    with pytest.raises(ValueError, match="'other' is not one of the scenarios scored"):
        tracking_quality(tracks, truth, scenarios=["q"])


def test_empty_road_counts_every_track_row_as_a_false_positive():
    """A hand-built empty road: no truth row at all, 40 ghost track rows within range."""
    ghost = _as_tracks(_two_car_truth()).filter(pl.col("id") == 0)
    no_truth = pl.from_arrow(GROUND_TRUTH.empty_table())
    rows = tracking_quality(ghost, no_truth)
    assert rows["scenario"].to_list() == ["q"]
    row = rows.row(0, named=True)
    assert row["num_objects"] == 0 and row["num_false_positives"] == 40
    assert row["num_predictions"] == 40 and row["num_matches"] == 0
    assert row["mota"] is None and row["idf1"] == 0.0
    quiet = tracking_quality(ghost.clear(), no_truth, scenarios=["q"]).row(0, named=True)
    assert quiet["num_false_positives"] == 0 and quiet["idf1"] is None  # nothing at all


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_simulated_partition_scores_every_scenario_empty_roads_included(tmp_path, seed):
    """The tiny preset's ``abnormal_scenario_001`` for three seeds (seed 0 draws an empty road
    with false detections today; seed 2 did when the failure was reported) through ingest,
    detection and tracking; every scenario gets both quality rows, and on a road without
    vehicles every detection and track row within range is a false positive."""
    from r3_ops.perception import detect, detection_quality
    from r3_ops.sim.simulate import simulate
    from r3_ops.sources.ingest import read_log

    [path] = simulate("tiny", seed, tmp_path, partition_keys=["fmtc/straight/unstable_driving"])
    points, ego, truth, _ = read_log(path)
    objects = detect.detect(points)
    tracks = track.run(objects, ego)
    rows = detector_and_reference_quality(pl.from_arrow(tracks), pl.from_arrow(truth),
                                          pl.from_arrow(ego), track.DEFAULT)
    assert rows.select("scenario", "input").rows() == [
        ("abnormal_scenario_001", "detections"), ("abnormal_scenario_001", "noisy_ground_truth")]
    detected = rows.row(0, named=True)
    config = QualityConfig()
    reach = config.max_range_m + config.match_distance_m
    in_reach = pl.from_arrow(tracks).filter(pl.col("x").pow(2) + pl.col("y").pow(2)
                                            <= reach ** 2).height
    assert detected["num_predictions"] <= in_reach
    counts = detection_quality.scenario_counts(pl.from_arrow(objects), pl.from_arrow(truth),
                                               [pl.from_arrow(points)])
    if truth.num_rows == 0:  # the empty road
        assert detected["num_objects"] == 0 and detected["num_matches"] == 0
        assert detected["num_false_positives"] == in_reach and detected["mota"] is None
        assert counts["tp"].sum() == 0 and counts["fn"].sum() == 0
        assert counts["fp"].sum() > 0
    else:  # vehicles (perhaps none within 30 m): every evaluated truth object matched or missed
        assert detected["num_matches"] + detected["num_misses"] == detected["num_objects"]
    # (the hand-built empty road above covers that case whatever the simulator draws)


def test_tracking_quality_evaluates_every_vehicle_class_and_no_other():
    from r3_ops.config.tracking import QualityConfig as TrackingQuality
    from r3_ops.core.categories import VEHICLE_CLASSES

    assert TrackingQuality().vehicle_classes == VEHICLE_CLASSES
