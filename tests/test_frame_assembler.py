"""Frame assembly on its own (r3_ops.sources.ingest.FrameAssembler), on hand-made samples: which
sweeps make a frame, INS interpolated at the frame time, lanes and decision held, ground truth
matched, what is missing flagged and counted. (The log-level tests in test_ingest.py run the
same assembler through MCAP files.)"""

from __future__ import annotations

import numpy as np
import pytest

from r3_ops.config.sources import IngestConfig
from r3_ops.logformat.contract import (DECISION_TOPIC, FIX_TOPIC, GROUND_TRUTH_FIELDS,
                                       GROUND_TRUTH_TOPIC, IMU_TOPIC, LANES_TOPIC, LIDAR_TOPICS,
                                       ODOM_TOPIC)
from r3_ops.sources.ingest import STAT_KEYS, FrameAssembler, Sweep

MS = 1_000_000
FRONT_LEFT, FRONT_RIGHT, REAR = (LIDAR_TOPICS[s] for s in ("front_left", "front_right", "rear"))


def _sweep(stamp_ms: int, n: int, x0: float) -> Sweep:
    x = np.arange(n, dtype=np.float32) + np.float32(x0)
    return Sweep(stamp_ms * MS, x, -x, np.ones(n, np.float32), np.full(n, 7.0, np.float32),
                 np.arange(n, dtype=np.uint16))


def _truth(object_id: int) -> dict[str, np.ndarray]:
    values = {"id": np.array([object_id]), "vehicle_class": np.array(["car"], dtype=object),
              "parked": np.array([False])}
    return {f: values.get(f, np.array([float(object_id)])) for f in GROUND_TRUTH_FIELDS}


def _ins(t_ms: int, turn_rps: float = 0.5) -> dict[str, tuple[float, ...]]:
    """INS values linear in time (s): what interpolation must reproduce between samples;
    speed 10 m/s + 2 m/s^2 t, heading turning at ``turn_rps``."""
    t = t_ms / 1000
    return {FIX_TOPIC: (37.0 + 1e-5 * t, 127.0 + 2e-5 * t),
            IMU_TOPIC: (0.1 + turn_rps * t, turn_rps, 1.0 + t, 0.0),
            ODOM_TOPIC: (10.0 + 2.0 * t,)}


def _samples(turn_rps: float):
    """(time ms, kind, topic, payload), as a log would deliver them."""
    samples = [(t, "ins", topic, values) for t in range(-30, 271, 30)
               for topic, values in _ins(t, turn_rps).items()]
    samples += [(0, "lanes", LANES_TOPIC, tuple(float(i) for i in range(16))),
                (0, "decision", DECISION_TOPIC, 2)]
    samples += [(t, "sweep", FRONT_LEFT, _sweep(t, 3, 0.0)) for t in (0, 100, 200)]
    samples += [(t + 20, "sweep", FRONT_RIGHT, _sweep(t + 20, 2, 10.0)) for t in (0, 100, 200)]
    samples += [(40, "sweep", REAR, _sweep(40, 1, 20.0)), (140, "sweep", REAR, _sweep(140, 1, 20.0)),
                (500, "sweep", REAR, _sweep(500, 1, 20.0))]  # the last one near no frame
    samples += [(0, "truth", GROUND_TRUTH_TOPIC, _truth(1)), (100, "truth", GROUND_TRUTH_TOPIC,
                                                            _truth(2)),
                (700, "truth", GROUND_TRUTH_TOPIC, _truth(3))]  # near no frame
    return sorted(samples, key=lambda s: (s[0], s[1]))


def _run(config: IngestConfig, turn_rps: float = 0.5):
    stats = dict.fromkeys(STAT_KEYS, 0)
    assembler = FrameAssembler("hand_made", config, stats)
    frames = []
    for t_ms, kind, topic, payload in _samples(turn_rps):
        if kind == "ins":
            assembler.add_ins(topic, t_ms * MS, payload)
        elif kind == "lanes":
            assembler.add_lanes(t_ms * MS, payload)
        elif kind == "decision":
            assembler.add_decision(t_ms * MS, payload)
        elif kind == "sweep":
            assembler.add_sweep(topic, payload)
        else:
            assembler.add_ground_truth(t_ms * MS, payload)
        frames += list(assembler.due(t_ms * MS))
    frames += list(assembler.finish(700 * MS))
    return frames, assembler.ego_states().to_pylist(), assembler.ground_truth().to_pylist(), stats


def test_frames_take_the_nearest_sweeps_interpolated_ins_and_flag_what_is_missing():
    frames, ego, truth, stats = _run(IngestConfig(motion_compensation=False))
    assert [f.num_rows for f in frames] == [3 + 2 + 1, 3 + 2 + 1, 3 + 2]
    assert [f["sensor"].to_pylist() for f in frames][2] == [0, 0, 0, 1, 1]
    assert frames[1]["x"].to_pylist() == [0, 1, 2, 10, 11, 20]  # sensor by sensor, unchanged
    assert set(frames[1]["frame"].to_pylist()) == {2}
    assert [row["frame"] for row in ego] == [1, 2, 3]
    assert [row["time_s"] for row in ego] == [0.0, 0.1, 0.2]
    for row, t_ms in zip(ego, (0, 100, 200)):  # 100 and 200 ms lie between samples 30 ms apart
        fix, imu, odom = _ins(t_ms).values()
        assert row["latitude_deg"] == pytest.approx(fix[0], abs=1e-12)
        assert row["heading_rad"] == pytest.approx(imu[0], abs=1e-12)
        assert row["accel_lon_mps2"] == pytest.approx(imu[2], abs=1e-12)
        assert row["speed_mps"] == pytest.approx(odom[0], abs=1e-12)
        assert row["lane1_c2"] == 6.0 and row["decision"] == 2  # held from t = 0
        assert row["lane_deviation_m"] == (0.0 + 4.0) / 2  # the middle of lanes 0 and 1
    assert [(r["has_front_right"], r["has_rear"], r["complete"]) for r in ego] == [
        (True, True, True), (True, True, True), (True, False, False)]
    assert [(r["frame"], r["id"]) for r in truth] == [(1, 1), (2, 2)]
    assert {k: stats[k] for k in ("frames", "points", "frames_without_rear", "incomplete_frames",
                                  "unused_sweeps", "ground_truth_objects",
                                  "unmatched_ground_truth")} == {
        "frames": 3, "points": 17, "frames_without_rear": 1, "incomplete_frames": 1,
        "unused_sweeps": 1, "ground_truth_objects": 2, "unmatched_ground_truth": 1}


def test_motion_compensation_moves_later_sweeps_by_the_distance_driven_since_the_frame():
    """Driving straight (constant heading) at 10 m/s + 2 m/s^2 t: a sweep stamped dt after the
    frame (no per-point time: the whole sweep at its stamp) is shifted forward by the distance
    driven, the integral of the speed from the frame time to its stamp; the reference sweep
    (stamped at the frame time) stays where it is, and nothing moves sideways."""
    frames, _, _, stats = _run(IngestConfig(motion_compensation=True), turn_rps=0.0)
    plain, _, _, _ = _run(IngestConfig(motion_compensation=False), turn_rps=0.0)
    frame, before = frames[1].to_pydict(), plain[1].to_pydict()  # the frame at t = 0.1 s
    sensor = np.asarray(frame["sensor"])
    shift_x = np.asarray(frame["x"]) - np.asarray(before["x"])
    shift_y = np.asarray(frame["y"]) - np.asarray(before["y"])

    def driven(t0: float, t1: float) -> float:  # m, the integral of 10 + 2 t over [t0, t1]
        return 10.0 * (t1 - t0) + (t1 ** 2 - t0 ** 2)

    grid = IngestConfig().position_quantum_m + 2e-5  # a difference of two values on the grid
    for index, stamp_s in ((0, 0.10), (1, 0.12), (2, 0.14)):
        np.testing.assert_allclose(shift_x[sensor == index], driven(0.10, stamp_s), atol=grid)
    np.testing.assert_allclose(shift_y, 0.0, atol=grid)
    assert stats["compensated_points"] == 17
