"""Tracking (issue 5): EKF motion model, convergence, track life cycle, identities, ego turning.

Every scene is synthetic with a known truth: world-frame paths integrated numerically
(``integrate_motion``), converted to EGO_STATES + GROUND_TRUTH (``scene_from_world``) and turned
into detections with known noise (``noisy_detections``).
"""

from __future__ import annotations

import numpy as np
import polars as pl
import pyarrow as pa
import pytest

from r3_ops.tracking import track
from r3_ops.core.schemas import OBJECT_LISTS, TRACKS
from r3_ops.sim.synthetic import integrate_motion, scene_from_world
from r3_ops.tracking.tracking_quality import NoiseConfig, noisy_detections

CLEAN = NoiseConfig(position_std_m=0.0, heading_std_rad=0.0, flip_probability=0.0,
                    size_std_m=0.0, dropout_probability=0.0)
NOISY = NoiseConfig(position_std_m=0.2, heading_std_rad=0.05, flip_probability=0.5,
                    size_std_m=0.15, dropout_probability=0.0)


def _random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    states = np.column_stack([
        rng.uniform(-50, 50, n), rng.uniform(-20, 20, n), rng.uniform(-np.pi, np.pi, n),
        rng.uniform(-5, 35, n), rng.uniform(-4, 4, n), rng.uniform(-1.5, 1.5, n),
        rng.uniform(0, 35, n), rng.uniform(-4, 4, n), rng.uniform(-1.5, 1.5, n)])
    quarter = n // 4
    states[:quarter, 5] = rng.uniform(-1e-7, 1e-7, quarter)            # object yaw rate ~ 0
    states[quarter:2 * quarter, 8] = rng.uniform(-1e-7, 1e-7, quarter)  # ego yaw rate ~ 0
    states[2 * quarter:2 * quarter + 10, 5] = 0.0
    states[2 * quarter + 10:2 * quarter + 20, [5, 8]] = 0.0
    states[2 * quarter + 20:3 * quarter, 5] = rng.choice([-1, 1], quarter - 20) * 5.0  # series edge
    return states


def test_motion_jacobian_equals_finite_differences_including_zero_yaw_rate():
    rng = np.random.default_rng(5)
    states = _random_states(rng, 400)
    analytic = track.motion_jacobian(states, 0.1)
    h = 1e-6
    numeric = np.empty_like(analytic)
    for k in range(track.STATE_SIZE):
        step = np.zeros(track.STATE_SIZE)
        step[k] = h
        numeric[:, :, k] = (track.motion_model(states + step, 0.1)
                            - track.motion_model(states - step, 0.1)) / (2 * h)
    relative = np.abs(analytic - numeric) / np.maximum(np.abs(numeric), 1.0)
    assert relative.max() < 1e-6


def test_motion_model_is_continuous_across_the_series_limit_of_the_turn_integrals():
    state = np.array([[10.0, 2.0, 0.3, 12.0, 1.0, 0.0, 8.0, -0.5, 0.0]])
    below, above = state.copy(), state.copy()
    below[0, 5] = below[0, 8] = 5.0 - 1e-9          # phi = omega T just below 0.5
    above[0, 5] = above[0, 8] = 5.0 + 1e-9
    jump = track.motion_model(below, 0.1) - track.motion_model(above, 0.1)
    assert np.abs(jump).max() < 1e-7


def test_motion_model_matches_numerically_integrated_world_paths():
    """One step of the closed-form CTRA with ego-motion compensation equals the numerically
    integrated object and ego paths expressed in the new ego frame."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        ego_v, ego_a, ego_w = rng.uniform(0, 30), rng.uniform(-3, 3), rng.uniform(-0.8, 0.8)
        obj = dict(x0=rng.uniform(-30, 30), y0=rng.uniform(-15, 15),
                   heading0=rng.uniform(-np.pi, np.pi), speed0=rng.uniform(0, 30))
        obj_a, obj_w = rng.uniform(-3, 3), rng.uniform(-0.8, 0.8)
        ego_path = integrate_motion(2, 0.0, 0.0, 0.0, ego_v, ego_a, ego_w, substeps=2000)
        obj_path = integrate_motion(2, **obj, acceleration=obj_a, yaw_rate=obj_w,
                                    substeps=2000)
        ego_states, truth = scene_from_world("s", ego_path, [{**obj_path, "id": 0}])
        state = np.array([[obj["x0"], obj["y0"], obj["heading0"], obj["speed0"], obj_a, obj_w,
                           ego_v, ego_a, ego_w]])
        predicted = track.motion_model(state, 0.1)[0]
        after = pl.from_arrow(truth).filter(pl.col("frame") == 2).row(0, named=True)
        assert predicted[0] == pytest.approx(after["x"], abs=1e-6)
        assert predicted[1] == pytest.approx(after["y"], abs=1e-6)
        heading_error = (predicted[2] - after["theta"] + np.pi) % (2 * np.pi) - np.pi
        assert abs(heading_error) < 1e-9
        assert predicted[3] == pytest.approx(after["v"], abs=1e-9)


def _matched_ids(tracks: pa.Table, truth: pa.Table, radius_m: float = 1.5) -> dict[int, list]:
    """Per truth id, the id of the nearest track within ``radius_m`` in each frame (None if none;
    frames where another truth box is within ``2 radius_m``, so that "nearest" is ambiguous, are
    left out)."""
    tracks_df, truth_df = pl.from_arrow(tracks), pl.from_arrow(truth)
    result: dict[int, list] = {}
    for frame, gt in truth_df.partition_by("frame", as_dict=True).items():
        hyp = tracks_df.filter(pl.col("frame") == frame[0])
        xy = gt.select("x", "y").to_numpy()
        crowded = (np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
                   < 2 * radius_m).sum(axis=1) > 1
        for row, skip in zip(gt.iter_rows(named=True), crowded):
            if skip:
                continue
            if hyp.height == 0:
                result.setdefault(row["id"], []).append(None)
                continue
            d = np.hypot(hyp["x"].to_numpy() - row["x"], hyp["y"].to_numpy() - row["y"])
            k = int(d.argmin())
            result.setdefault(row["id"], []).append(int(hyp["id"][k]) if d[k] <= radius_m
                                                    else None)
    return result


def _curved_scene() -> tuple[pa.Table, pa.Table]:
    n = 150
    t = np.arange(n) * 0.1
    ego = integrate_motion(n, 0.0, 0.0, 0.0, 8.0, 0.3 * np.sin(t / 3), 0.15)
    obj = integrate_motion(n, 15.0, -3.5, 0.1, 8.0, 0.8 * np.cos(t / 4), 0.15)
    return scene_from_world("curve", ego, [{**obj, "id": 7}])


def test_curved_path_speed_acceleration_and_yaw_rate_converge_to_the_truth():
    """Noisy boxes (0.2 m, 0.05 rad, random 180-degree flips) of a vehicle on a curve with varying
    acceleration, seen from a turning and accelerating ego: after a 3 s settling time the RMS
    errors stay below 0.3 m/s, 0.4 m/s^2 and 0.05 rad/s, and the position below 0.25 m."""
    ego_states, truth = _curved_scene()
    detections = noisy_detections(truth, NOISY, seed=3)
    tracks = pl.from_arrow(track.run(detections, ego_states, track.DEFAULT))
    assert tracks["id"].n_unique() == 1
    joined = tracks.join(pl.from_arrow(truth), on="frame", suffix="_true").filter(
        pl.col("frame") > 30)
    assert joined.height == 120

    def rms(name: str) -> float:
        return float(np.sqrt(np.mean((joined[name] - joined[f"{name}_true"]).to_numpy() ** 2)))
    assert rms("v") < 0.3
    assert rms("ax") < 0.4
    assert rms("omega") < 0.05
    assert np.sqrt(rms("x") ** 2 + rms("y") ** 2) < 0.25
    heading_error = (joined["theta"] - joined["theta_true"] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(heading_error.to_numpy()).max() < 0.1   # forward, despite the flipped boxes
    assert joined["l"].to_numpy() == pytest.approx(4.5, abs=0.15)
    assert joined["w"].to_numpy() == pytest.approx(1.8, abs=0.15)


def _gap_scene(gap_frames: int) -> tuple[pa.Table, pa.Table]:
    """A vehicle ahead of the ego, undetected for ``gap_frames`` frames after frame 20."""
    n = 45
    ego = integrate_motion(n, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0)
    obj = integrate_motion(n, 20.0, 0.0, 0.0, 12.0, 0.0, 0.0)
    frames = np.ones(n, bool)
    frames[20:20 + gap_frames] = False            # frames 21 .. 20 + gap_frames
    return scene_from_world("gap", ego, [{**obj, "id": 1, "frames": frames}])


@pytest.mark.parametrize("gap_frames, same_id", [(4, True), (5, False)])
def test_track_deleted_after_five_missed_frames_and_reappearance_gets_new_id(gap_frames,
                                                                               same_id):
    ego_states, truth = _gap_scene(gap_frames)
    detections = noisy_detections(truth, CLEAN, seed=0)
    tracks = pl.from_arrow(track.run(detections, ego_states, track.DEFAULT))
    before = set(tracks.filter(pl.col("frame") <= 20)["id"])
    after = set(tracks.filter(pl.col("frame") > 20 + gap_frames)["id"])
    assert len(before) == 1 and len(after) == 1
    assert (before == after) is same_id
    if not same_id:
        # the old track is gone from the frame of its fifth miss on, and the new one starts at age 1
        assert tracks.filter((pl.col("frame") >= 25) & pl.col("id").is_in(list(before))).height == 0
        first = tracks.filter(pl.col("id").is_in(list(after))).sort("frame").row(0, named=True)
        assert first["age"] == first["frame"] - (20 + gap_frames + 1) + 1
    else:
        ages = tracks.sort("frame")["age"].to_numpy()
        assert np.array_equal(ages, tracks.sort("frame")["frame"].to_numpy())


def test_coasting_track_is_reported_on_its_prediction_then_hidden():
    ego_states, truth = _gap_scene(4)
    tracks = pl.from_arrow(track.run(noisy_detections(truth, CLEAN, seed=0), ego_states,
                                     track.DEFAULT))
    truth_df = pl.from_arrow(truth)
    # frames 21 and 22 coast (reported, predicted near the true position), 23 and 24 are hidden
    coasting = tracks.filter(pl.col("frame").is_in([21, 22]))
    assert coasting.height == 2
    ahead = 20.0 + 2.0 * np.arange(45) * 0.1      # the truth's gap from the ego: 2 m/s relative
    assert coasting["x"].to_numpy() == pytest.approx(ahead[[20, 21]], abs=0.05)
    assert tracks.filter(pl.col("frame").is_in([23, 24])).height == 0
    assert truth_df.filter(pl.col("frame").is_in([23, 24])).height == 0


def _crossing_scene() -> tuple[pa.Table, pa.Table]:
    """Two vehicles on paths crossing at 40 degrees, at the same point at the same time."""
    n = 80
    ego = integrate_motion(n, 0.0, 0.0, 0.0, 8.0, 0.0, 0.0)
    meet_x, meet_t = 40.0 + 8.0 * 4.0, 4.0
    paths = []
    for i, angle in enumerate((np.radians(20), -np.radians(20))):
        start = (meet_x - 11.0 * meet_t * np.cos(angle), -11.0 * meet_t * np.sin(angle))
        paths.append({**integrate_motion(n, *start, angle, 11.0, 0.0, 0.0), "id": i})
    return scene_from_world("cross", ego, paths)


def test_crossing_targets_keep_their_ids():
    ego_states, truth = _crossing_scene()
    truth_df = pl.from_arrow(truth)
    at_meeting = truth_df.filter(pl.col("frame") == 41)
    assert np.hypot(*np.diff(at_meeting.select("x", "y").to_numpy(), axis=0)[0]) < 0.5
    for seed in range(3):
        detections = noisy_detections(truth, NOISY, seed=seed)
        tracks = track.run(detections, ego_states, track.DEFAULT)
        ids = _matched_ids(tracks, truth)
        chains = {gt: {i for i in seen[2:] if i is not None} for gt, seen in ids.items()}
        assert all(len(chain) == 1 for chain in chains.values()), chains
        assert chains[0] != chains[1]


def _crossroad_turn_scene() -> tuple[pa.Table, pa.Table]:
    """The ego turns left at a crossroad (90 degrees in 2.6 s at 7 m/s) past stopped, parked and
    moving vehicles."""
    n = 70
    rate = np.where((np.arange(n) >= 20) & (np.arange(n) < 46), np.pi / 2 / 2.6, 0.0)
    ego = integrate_motion(n, 0.0, 0.0, 0.0, 7.0, 0.0, rate)
    objects = [
        {**integrate_motion(n, 24.0, 8.0, -np.pi / 2, 0.0, 0.0, 0.0), "id": 0},   # waiting
        {**integrate_motion(n, 30.0, -6.0, 0.0, 0.0, 0.0, 0.0), "id": 1, "parked": True},
        {**integrate_motion(n, 12.0, 30.0, -np.pi / 2, 0.0, 0.0, 0.0), "id": 2},  # stopped
        {**integrate_motion(n, 28.0, -3.0, np.pi / 2, 5.0, 0.0, 0.0), "id": 3},   # crossing
        {**integrate_motion(n, -12.0, 0.0, 0.0, 7.0, 0.0, rate), "id": 4},        # follower
    ]
    return scene_from_world("turn", ego, objects)


def _id_chains(tracks: pa.Table, truth: pa.Table) -> dict[int, set]:
    return {gt: {i for i in seen[2:] if i is not None}
            for gt, seen in _matched_ids(tracks, truth).items()}


def test_ego_turning_at_crossroad_does_not_break_tracks():
    ego_states, truth = _crossroad_turn_scene()
    detections = noisy_detections(truth, NOISY, seed=11)
    tracks = track.run(detections, ego_states, track.DEFAULT)
    assert all(len(chain) == 1 for chain in _id_chains(tracks, truth).values())
    # the tracks know the motion over ground (RMS over the turn and after it): stopped cars near
    # 0 m/s, the crossing car 5 m/s, the follower 7 m/s
    tracks_df = pl.from_arrow(tracks).filter(pl.col("frame") > 25)
    ids = {gt: next(iter(chain)) for gt, chain in _id_chains(tracks, truth).items()}
    for gt, speed in ((0, 0.0), (2, 0.0), (3, 5.0), (4, 7.0)):
        v = tracks_df.filter(pl.col("id") == ids[gt])["v"].to_numpy()
        assert np.sqrt(np.mean((v - speed) ** 2)) < 0.35, (gt, v)
        assert np.abs(v - speed).max() < 1.0, (gt, v)


def test_ego_turn_breaks_tracks_when_the_ego_yaw_rate_is_withheld():
    """The same scene with the ego yaw rate zeroed in ego_states: without ego-motion
    compensation of the turn, tracks of distant vehicles break (so the test above can fail)."""
    ego_states, truth = _crossroad_turn_scene()
    detections = noisy_detections(truth, NOISY, seed=11)
    blind = ego_states.set_column(ego_states.schema.get_field_index("yaw_rate_rps"),
                                  "yaw_rate_rps", pa.array(np.zeros(ego_states.num_rows)))
    tracks = track.run(detections, blind, track.DEFAULT)
    assert any(len(chain) > 1 for chain in _id_chains(tracks, truth).values())


def test_oncoming_and_parked_vehicles_report_speed_over_ground_facing_forward():
    n = 60
    ego = integrate_motion(n, 0.0, 0.0, 0.0, 15.0, 0.0, 0.0)
    objects = [{**integrate_motion(n, 80.0, 3.5, np.pi, 10.0, 0.0, 0.0), "id": 0},
               {**integrate_motion(n, 30.0, -4.0, 0.0, 0.0, 0.0, 0.0), "id": 1}]
    ego_states, truth = scene_from_world("oncoming", ego, objects)
    detections = noisy_detections(truth, NOISY, seed=2)
    tracks = pl.from_arrow(track.run(detections, ego_states, track.DEFAULT))
    settled = tracks.filter(pl.col("age") > 15)
    oncoming = settled.filter(pl.col("y") > 2.0)
    parked = settled.filter(pl.col("y") < -2.0)
    assert oncoming.height > 10 and parked.height > 10
    for vehicle, speed in ((oncoming, 10.0), (parked, 0.0)):
        error = vehicle["v"].to_numpy() - speed
        assert np.sqrt(np.mean(error ** 2)) < 0.35 and np.abs(error).max() < 1.0
    assert np.abs(np.abs(oncoming["theta"].to_numpy()) - np.pi).max() < 0.15


def test_run_tracks_scenarios_independently_sorted_in_the_tracks_schema():
    ego_a, truth_a = _crossing_scene()
    ego_b, truth_b = _curved_scene()
    det_a = noisy_detections(truth_a, NOISY, seed=1)
    det_b = noisy_detections(truth_b, NOISY, seed=1)
    both = track.run(pa.concat_tables([det_b, det_a]), pl.concat([pl.from_arrow(ego_b),
                                                                   pl.from_arrow(ego_a)]))
    assert both.schema == TRACKS
    alone = pa.concat_tables([track.run(det_a, ego_a), track.run(det_b, ego_b)])
    assert both.equals(alone)
    keys = pl.from_arrow(both).select("scenario", "frame", "id")
    assert keys.equals(keys.sort("scenario", "frame", "id"))
    assert pl.from_arrow(both).group_by("scenario").agg(pl.col("id").min())["id"].to_list() \
        == [0, 0]


def test_run_rejects_detections_without_ego_state_naming_scenario_and_frame():
    ego_states, truth = _curved_scene()
    detections = noisy_detections(truth, CLEAN, seed=0)
    short = ego_states.slice(0, 100)
    with pytest.raises(ValueError, match=r"'curve'.*frame 101"):
        track.run(detections, short)
    broken = detections.set_column(3, "cx", pa.array(
        np.where(np.arange(detections.num_rows) == 5, np.nan, detections["cx"].to_numpy())))
    with pytest.raises(ValueError, match=r"'curve'.*frame 6 has a non-finite box"):
        track.run(broken, ego_states)
    assert detections.schema == OBJECT_LISTS


def test_missing_ego_values_take_the_nearest_valid_frame_and_all_missing_is_an_error():
    ego_states, truth = _curved_scene()
    detections = noisy_detections(truth, NOISY, seed=3)
    ego = pl.from_arrow(ego_states)
    speed = ego["speed_mps"].to_numpy().copy()
    gappy, filled = speed.copy(), speed.copy()
    gappy[[0, 1, 50]] = np.nan                  # before the first INS sample, and one dropout
    filled[[0, 1]] = speed[2]
    filled[50] = speed[49]
    tracks = track.run(detections, ego.with_columns(pl.Series("speed_mps", gappy)))
    expected = track.run(detections, ego.with_columns(pl.Series("speed_mps", filled)))
    assert tracks.equals(expected)
    with pytest.raises(ValueError, match=r"'curve': ego_states yaw_rate_rps is not finite"):
        track.run(detections, ego.with_columns(pl.lit(np.nan).alias("yaw_rate_rps")))


def test_run_with_no_detections_returns_an_empty_tracks_table():
    ego_states, truth = _curved_scene()
    empty = OBJECT_LISTS.empty_table()
    result = track.run(empty, ego_states)
    assert result.schema == TRACKS and result.num_rows == 0


def test_kernel_parameter_indices_follow_the_config_field_names():
    """Every index the numba kernels read picks the field of its name, for a config whose fields
    all hold different values (a reordered or inserted field would pick another one)."""
    from dataclasses import fields, replace

    names = [f.name for f in fields(track.TrackingConfig) if f.name != "version"]
    config = replace(track.TrackingConfig(), **{n: float(i + 100) if isinstance(
        getattr(track.TrackingConfig(), n), float) else i + 100 for i, n in enumerate(names)})
    vector = config._parameters()
    read = {"_MAX_COST": "max_cost", "_MAX_DIST": "max_distance_m", "_HEAD_CAP": "heading_cost_cap",
            "_HEAD_GATE": "heading_gate_rad", "_SIZE_W": "size_weight", "_SIZE_STD": "size_std_m",
            "_SIZE_GAIN": "size_gain", "_POS_STD": "position_std_m", "_HEAD_STD": "heading_std_rad",
            "_JERK": "jerk_std_mps3", "_YAW_ACC": "yaw_acceleration_std_rps2",
            "_POS_PROC": "position_process_std_m", "_HEAD_PROC": "heading_process_std_rad",
            "_EGO_JERK": "ego_jerk_std_mps3", "_EGO_YAW_ACC": "ego_yaw_acceleration_std_rps2",
            "_EGO_V_STD": "ego_speed_std_mps", "_EGO_A_STD": "ego_acceleration_std_mps2",
            "_EGO_W_STD": "ego_yaw_rate_std_rps", "_FLIP_V": "reverse_flip_speed_mps",
            "_FLIP_HITS": "reverse_flip_max_hits"}
    for constant, name in read.items():
        assert vector[getattr(track, constant)] == getattr(config, name), constant
