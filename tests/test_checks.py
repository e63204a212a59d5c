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
