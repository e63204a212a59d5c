"""The simulated categories' kinematics differ as their names say (issue 2), over the ``small``
preset (dynamics only: ground truth and the INS-equivalent ego states).

Per scenario: minimum time to collision with any moving or stopped ground-truth vehicle (both
boxes predicted with constant turn rate and velocity over 5 s, separating-axis overlap test), peak |longitudinal acceleration|, peak |yaw rate|, 95th percentile
and maximum |lane deviation|, whether the driver decision signalled a lane change. Per partition:
the median over its scenarios. The table goes to ``test-output/sim_kinematics.md``.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from r3_ops.core.categories import EXPERT_KEYS, PARTITION_KEYS
from r3_ops.sim.presets import preset_scenarios
from r3_ops.sim.simulate import simulate_dynamics
from r3_ops.sim.world import predicted_time_to_collision

SEED = 11
OUTPUT = Path(__file__).resolve().parents[1] / "test-output" / "sim_kinematics.md"
METRICS = ("min_ttc_s", "peak_abs_accel_mps2", "peak_abs_yaw_rate_rps", "p95_abs_lane_deviation_m",
           "max_abs_lane_deviation_m", "lane_change_signalled")


def scenario_kinematics(dynamics) -> dict[str, float]:
    """The kinematic figures of one simulated scenario."""
    ego, gt = dynamics.ego, dynamics.ground_truth
    moving = ~gt["parked"]  # parked cars are kerbside clutter; stopped vehicles in a lane count
    frame = gt["frame"][moving] - 1
    ttc = predicted_time_to_collision(gt["x"][moving], gt["y"][moving], gt["theta"][moving], gt["v"][moving],
                                      gt["omega"][moving], gt["l"][moving], gt["w"][moving],
                                      ego["speed_mps"][frame], ego["yaw_rate_rps"][frame])
    dev = np.abs(ego["lane_deviation_m"])
    return {
        "min_ttc_s": float(ttc.min()) if len(ttc) else float("inf"),
        "peak_abs_accel_mps2": float(np.max(np.abs(ego["accel_lon_mps2"]))),
        "peak_abs_yaw_rate_rps": float(np.max(np.abs(ego["yaw_rate_rps"]))),
        "p95_abs_lane_deviation_m": float(np.percentile(dev, 95)),
        "max_abs_lane_deviation_m": float(dev.max()),
        "lane_change_signalled": float(np.isin(ego["decision"], (2, 3)).any()),
    }


@pytest.fixture(scope="module")
def table() -> dict[str, dict[str, float]]:
    per_key: dict[str, list[dict[str, float]]] = defaultdict(list)
    for spec in preset_scenarios("small"):
        per_key[spec.partition_key].append(scenario_kinematics(simulate_dynamics(spec, SEED)))
    per_key["expert (all)"] = [m for k in EXPERT_KEYS for m in per_key[k]]
    medians = {k: {m: float(np.median([row[m] for row in rows])) for m in METRICS} for k, rows in per_key.items()}
    counts = {k: len(rows) for k, rows in per_key.items()}
    OUTPUT.parent.mkdir(exist_ok=True)
    lines = ["## Simulated kinematics per partition (`small` preset, seed 11, median over scenarios)", "",
             "| partition | scenarios | min TTC (s) | peak abs accel (m/s^2) | peak abs yaw rate (rad/s) | "
             "p95 abs lane dev (m) | max abs lane dev (m) | lane change signalled |",
             "|---|---|---|---|---|---|---|---|"]
    for key in ("expert (all)", *PARTITION_KEYS):
        m = medians[key]
        lines.append(f"| {key} | {counts[key]} | {m['min_ttc_s']:.2f} | {m['peak_abs_accel_mps2']:.2f} | "
                     f"{m['peak_abs_yaw_rate_rps']:.2f} | {m['p95_abs_lane_deviation_m']:.2f} | "
                     f"{m['max_abs_lane_deviation_m']:.2f} | {m['lane_change_signalled']:.2f} |")
    OUTPUT.write_text("\n".join(lines) + "\n")
    return medians


EXPERT = "expert (all)"


def test_kinematics_table_written_for_every_partition(table):
    text = OUTPUT.read_text()
    for key in PARTITION_KEYS:
        assert f"| {key} |" in text


@pytest.mark.parametrize("key", [k for k in PARTITION_KEYS if "near_collision" in k])
def test_near_collision_min_ttc_far_below_expert(table, key):
    assert table[key]["min_ttc_s"] < 1.5
    assert table[key]["min_ttc_s"] < 0.5 * table[EXPERT]["min_ttc_s"]


def test_expert_keeps_safe_time_to_collision(table):
    assert table[EXPERT]["min_ttc_s"] > 2.0


@pytest.mark.parametrize("key", ["fmtc/straight/unstable_driving", "fmtc/crossroad/unstable_driving"])
def test_unstable_driving_peak_acceleration_above_expert(table, key):
    assert table[key]["peak_abs_accel_mps2"] > 1.5 * table[EXPERT]["peak_abs_accel_mps2"]


@pytest.mark.parametrize("key", ["fmtc/straight/unstable_driving+failing_lane_keeping",
                                 "fmtc/crossroad/unstable_driving"])
def test_unstable_driving_peak_yaw_rate_above_expert(table, key):
    assert table[key]["peak_abs_yaw_rate_rps"] > 1.3 * table[EXPERT]["peak_abs_yaw_rate_rps"]


@pytest.mark.parametrize("key", [k for k in PARTITION_KEYS if "failing_lane_keeping" in k])
def test_failing_lane_keeping_lane_deviation_above_expert(table, key):
    assert table[key]["p95_abs_lane_deviation_m"] > 2.0 * table[EXPERT]["p95_abs_lane_deviation_m"]
    assert table[key]["p95_abs_lane_deviation_m"] > 1.0


@pytest.mark.parametrize("key", [k for k in PARTITION_KEYS if "dangerous_lane_changing" in k])
def test_dangerous_lane_changes_cross_a_lane_line(table, key):
    assert table[key]["max_abs_lane_deviation_m"] > 1.2
    assert table[key]["lane_change_signalled"] == 1.0  # the decision switches as it moves


def test_expert_lane_keeping_is_smooth(table):
    assert table[EXPERT]["p95_abs_lane_deviation_m"] < 0.5
    assert table[EXPERT]["peak_abs_accel_mps2"] < 4.0
