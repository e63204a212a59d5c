"""sum_by: per-group sums that are the same bits on every run (quality tables computed on a
Celery worker must equal the local ones), and equal to plain per-group sums; sorted_by_frame and
frame_starts: the frames of a point table without sorting what is already in order."""

from __future__ import annotations

import numpy as np
import polars as pl

from r3_ops.core.tables import frame_starts, sorted_by_frame, sum_by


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


def _points(scenarios: list[str], frames: list[int]) -> pl.DataFrame:
    return pl.DataFrame({"scenario": scenarios, "frame": pl.Series(frames, dtype=pl.Int32),
                         "x": np.arange(len(frames), dtype=np.float32)})


def test_a_table_in_frame_order_is_kept_and_its_runs_found():
    # two scenarios that share frame numbers: a new scenario starts a run even at equal frame
    table = _points(["a", "a", "a", "b", "b", "c"], [1, 1, 2, 2, 3, 3])
    assert sorted_by_frame(table) is table
    assert frame_starts(table).tolist() == [0, 2, 3, 4, 5, 6]
    one = _points(["a"] * 4, [5, 5, 5, 7])
    assert sorted_by_frame(one) is one
    assert frame_starts(one).tolist() == [0, 3, 4]
    assert frame_starts(one.head(0)).tolist() == [0]


def test_a_table_out_of_order_is_sorted_stably():
    # frame numbers fall back only where the scenario changes: in order; elsewhere: not
    shuffled = _points(["b", "a", "a", "b", "a"], [1, 2, 1, 1, 2])
    out = sorted_by_frame(shuffled)
    assert out.select("scenario", "frame").rows() == [("a", 1), ("a", 2), ("a", 2), ("b", 1), ("b", 1)]
    assert out["x"].to_list() == [2.0, 1.0, 4.0, 0.0, 3.0]
    assert frame_starts(out).tolist() == [0, 1, 3, 5]
    back = _points(["a", "a", "b"], [2, 1, 1])
    assert sorted_by_frame(back)["frame"].to_list() == [1, 2, 1]
