"""A table's checks run as one step and each reports its own result by name: a table with a
non-finite value and an out-of-range speed fails exactly ``finite`` and ``value_ranges``; the
schema check names missing and retyped columns; an empty table where rows are optional only
warns."""

from __future__ import annotations

import math

import dagster as dg
import pyarrow as pa
import pytest

from r3_assets.checks import table_checks
from r3_assets.partitions import categories
from r3_ops.core.categories import PARTITION_KEYS
from r3_ops.core.schemas import TRACKS
from r3_assets.resources import TableIOManager

KEY = PARTITION_KEYS[0]


def _tracks(rows: int, **columns) -> pa.Table:
    zeros = {f.name: [0] * rows for f in TRACKS}
    zeros["scenario"] = ["s1"] * rows
    zeros["frame"] = list(range(rows))
    zeros["l"] = [4.5] * rows
    zeros["w"] = [1.8] * rows
    zeros.update(columns)
    return pa.table(zeros, schema=TRACKS)


def _evaluate(table: pa.Table, tmp_path, **check_options) -> tuple[dict, int]:
    @dg.asset(key=["logs", "tracks"], partitions_def=categories)
    def tracks() -> pa.Table:
        return table

    checks = table_checks(["logs", "tracks"], TRACKS, {"v": (-60.0, 60.0)}, **check_options)
    with dg.DagsterInstance.ephemeral() as instance:
        result = dg.materialize([tracks, checks], partition_key=KEY, instance=instance,
                                resources={"io_manager": TableIOManager(
                                    root=str(tmp_path / "data"))}, raise_on_error=False)
        steps = {e.step_key for e in result.all_events if e.is_step_start}
        evaluations = {e.check_name: (e.passed, e.severity)
                       for e in result.get_asset_check_evaluations()}
    return evaluations, len(steps)


def test_each_check_reports_by_name_from_one_step(tmp_path):
    bad = _tracks(3, x=[1.0, math.nan, 2.0], v=[5.0, 70.0, -1.0])
    evaluations, steps = _evaluate(bad, tmp_path)
    assert {name: passed for name, (passed, _) in evaluations.items()} == {
        "schema": True, "non_empty": True, "finite": False, "value_ranges": False}
    assert steps == 2  # the asset, and all four checks together


def test_good_table_passes_every_check(tmp_path):
    evaluations, _ = _evaluate(_tracks(4, v=[1.0, 2.0, 3.0, -4.0]), tmp_path)
    assert evaluations and all(passed for passed, _ in evaluations.values())


def test_schema_check_names_missing_and_retyped_columns():
    import polars as pl

    from r3_assets.checks import _schema

    table = pl.from_arrow(_tracks(2)).drop("omega").with_columns(pl.col("age").cast(pl.Float64))
    result = _schema(table.lazy(), TRACKS)
    assert not result["passed"]
    assert result["metadata"]["problems"] == "omega: missing\nage: Float64 instead of Int32"


@pytest.mark.parametrize("must_have_rows, severity", [
    (True, dg.AssetCheckSeverity.ERROR), (False, dg.AssetCheckSeverity.WARN)])
def test_empty_table_fails_non_empty_with_the_chosen_severity(tmp_path, must_have_rows, severity):
    evaluations, _ = _evaluate(_tracks(0), tmp_path, must_have_rows=must_have_rows)
    assert evaluations["non_empty"] == (False, severity)


def _ego(rows: int, **columns) -> pa.Table:
    from r3_ops.core.schemas import EGO_STATES

    values = {f.name: [0.0 if pa.types.is_floating(f.type) else 0] * rows for f in EGO_STATES}
    values.update(scenario=["s1"] * rows, frame=list(range(rows)), complete=[True] * rows,
                  has_front_right=[True] * rows, has_rear=[True] * rows, has_lanes=[True] * rows)
    values.update(columns)
    return pa.table(values, schema=EGO_STATES)


def _ego_evaluations(table: pa.Table, tmp_path, summary_frames: int) -> tuple[dict, bool]:
    """The ego-state checks (with a frame count against ``summary_frames`` of scenario s1) on
    ``table``: ``{check: (passed, severity)}`` and whether the run succeeded."""
    from r3_assets.checks import FrameCount
    from r3_ops.core.schemas import EGO_STATES

    @dg.asset(key=["logs", "ego_states"], partitions_def=categories)
    def ego_states() -> pa.Table:
        return table

    checks = table_checks(["logs", "ego_states"], EGO_STATES, {"speed_mps": (-60.0, 60.0)},
                          frame_count=FrameCount("summaries", lambda _: {"s1": summary_frames}))
    with dg.DagsterInstance.ephemeral() as instance:
        result = dg.materialize([ego_states, checks], partition_key=KEY, instance=instance,
                                resources={"io_manager": TableIOManager(
                                    root=str(tmp_path / "data")),
                                    "summaries": dg.ResourceDefinition.none_resource()},
                                raise_on_error=False)
        evaluations = {e.check_name: (e.passed, e.severity)
                       for e in result.get_asset_check_evaluations()}
    return evaluations, result.success


def test_nan_ins_values_in_a_complete_frame_fail_the_run(tmp_path):
    evaluations, success = _ego_evaluations(_ego(3, latitude_deg=[1.0, math.nan, 1.0]),
                                            tmp_path, 3)
    assert evaluations["finite"] == (False, dg.AssetCheckSeverity.ERROR)
    assert evaluations["frame_count"][0]
    assert not success


def test_nan_ins_values_in_a_frame_flagged_incomplete_pass(tmp_path):
    table = _ego(3, latitude_deg=[1.0, math.nan, 1.0], complete=[True, False, True])
    evaluations, success = _ego_evaluations(table, tmp_path, 3)
    assert all(passed for passed, _ in evaluations.values()), evaluations
    assert success


def test_frames_dropped_by_a_clock_step_fail_frame_count_and_the_run(tmp_path):
    evaluations, success = _ego_evaluations(_ego(20), tmp_path, 30)  # 10 of 30 frames lost
    assert evaluations["frame_count"] == (False, dg.AssetCheckSeverity.ERROR)
    assert {name for name, (passed, _) in evaluations.items() if not passed} == {"frame_count"}
    assert not success


def test_frame_count_names_the_scenario_and_its_counts():
    import polars as pl

    from r3_assets.checks import _frame_count

    table = pl.DataFrame({"scenario": ["s1"] * 20 + ["s2"] * 5, "frame": [*range(20), *range(5)]})
    result = _frame_count(table.lazy(), {"s1": 30, "s2": 5, "s3": 4})
    assert not result["passed"]
    assert result["metadata"]["wrong_scenarios"].data == {
        "s1": {"frames": 20, "summary_frames": 30}, "s3": {"frames": 0, "summary_frames": 4}}
    assert (result["metadata"]["frames"], result["metadata"]["summary_frames"]) == (25, 39)


def test_frames_match_counts_upstream_frames_less_the_warmup_of_every_scenario():
    """Features that leave out the tracker's warm-up match their ego states less those frames per
    scenario (a scenario shorter than the warm-up contributes none); one frame more or less fails."""
    import polars as pl

    from r3_assets.checks import _frames

    upstream = pl.LazyFrame({"scenario": ["a"] * 10 + ["b"] * 6 + ["c"] * 2,
                             "frame": [*range(10), *range(6), *range(2)]})
    assert _frames(upstream) == 18
    assert _frames(upstream, 3) == 7 + 3 + 0
    kept = upstream.filter(pl.int_range(pl.len()).over("scenario") >= 3)
    assert _frames(kept) == _frames(upstream, 3)
    assert _frames(kept.filter(pl.col("frame") != 5)) != _frames(upstream, 3)


def test_value_ranges_of_warn_severity_report_without_failing_the_run(tmp_path):
    """The release's ranges are reported as a warning (real data as published: a 112 m/s GNSS
    glitch must not stop the chain); the logs' stay errors."""
    results, _ = _evaluate(_tracks(3, v=[0.0, 99.0, 0.0]), tmp_path,
                           range_severity=dg.AssetCheckSeverity.WARN)
    assert results["value_ranges"] == (False, dg.AssetCheckSeverity.WARN)
    errors, _ = _evaluate(_tracks(3, v=[0.0, 99.0, 0.0]), tmp_path / "error")
    assert errors["value_ranges"] == (False, dg.AssetCheckSeverity.ERROR)
