"""sum_by: per-group sums that are the same bits on every run (quality tables computed on a
Celery worker must equal the local ones), and equal to plain per-group sums."""

from __future__ import annotations

import numpy as np
import polars as pl

from r3_ops.core.tables import sum_by


def _frame(rows: int) -> pl.DataFrame:
    rng = np.random.default_rng(7)
    return pl.DataFrame({"matching": rng.choice(["iou", "centre"], rows),
                         "range_bin": rng.choice(["0-15", "15-30", "30-50"], rows),
                         "tp": rng.integers(0, 9, rows),
                         "error_sum_m": rng.normal(size=rows) * 1e3})


def test_sums_are_bit_identical_from_run_to_run():
    frame = _frame(20_000)
    runs = {sum_by(frame, ["matching", "range_bin"], ["tp", "error_sum_m"])
            ["error_sum_m"].to_numpy().tobytes() for _ in range(20)}
    assert len(runs) == 1


def test_sums_equal_per_group_sums_in_first_appearance_order():
    frame = _frame(3_000)
    out = sum_by(frame, ["matching", "range_bin"], ["tp", "error_sum_m"])
    first_seen = frame.select("matching", "range_bin").unique(maintain_order=True)
    assert out.select("matching", "range_bin").equals(first_seen)
    for row in out.iter_rows(named=True):
        group = frame.filter((pl.col("matching") == row["matching"])
                             & (pl.col("range_bin") == row["range_bin"]))
        assert row["tp"] == group["tp"].sum()
        assert abs(row["error_sum_m"] - float(np.sum(group["error_sum_m"].to_numpy()))) < 1e-6
    assert out.schema == pl.Schema({"matching": pl.String, "range_bin": pl.String,
                                    "tp": pl.Int64, "error_sum_m": pl.Float64})


def test_no_keys_gives_one_row_and_an_empty_table_sums_to_zero():
    frame = _frame(100)
    total = sum_by(frame, [], ["tp", "error_sum_m"])
    assert total.height == 1 and total["tp"][0] == frame["tp"].sum()
    empty = sum_by(frame.clear(), [], ["tp", "error_sum_m"])
    assert empty.height == 1 and empty["tp"][0] == 0 and empty["error_sum_m"][0] == 0.0
