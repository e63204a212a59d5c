"""Helpers on polars tables shared by the stages."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import polars as pl


def sum_by(frame: pl.DataFrame, by: Sequence[str], columns: Sequence[str]) -> pl.DataFrame:
    """``columns`` summed per group of ``by`` (one row overall when ``by`` is empty), groups in
    order of first appearance, each sum taken over the group's rows in table order.

    Unlike ``group_by(...).agg(pl.col(c).sum())``, whose float sums depend on how polars
    splits the rows (they differ in the last bits from run to run on a few thousand rows), the
    same rows in the same order give the same bits every time, so quality tables computed on
    another machine or worker compare equal.
    """
    if not by:
        return frame.select([pl.col(c).implode().list.sum() for c in columns])
    return frame.group_by(list(by), maintain_order=True).agg([pl.col(c) for c in columns]) \
        .with_columns([pl.col(c).list.sum() for c in columns])


def sorted_by_frame(frame: pl.DataFrame) -> pl.DataFrame:
    """``frame`` ordered by ``scenario`` then ``frame`` (stable), without a sort when it already
    is (the point clouds are stored that way: checking costs one pass over two columns, a sort
    of a million points about 50 ms)."""
    scenario, number = frame["scenario"], frame["frame"].to_numpy()
    if scenario.is_sorted():
        drops = np.flatnonzero(np.diff(number) < 0)
        if drops.size == 0 or bool((scenario.gather(drops) != scenario.gather(drops + 1)).all()):
            return frame
    return frame.sort(["scenario", "frame"], maintain_order=True)


def frame_starts(frame: pl.DataFrame) -> np.ndarray:
    """First row of every run of equal (``scenario``, ``frame``) in a table ordered by them
    (:func:`sorted_by_frame`), plus the row count at the end: run ``i`` is rows
    ``starts[i]:starts[i + 1]``. (runs + 1,) int64."""
    if frame.height == 0:
        return np.zeros(1, np.int64)
    change = np.diff(frame["frame"].to_numpy()) != 0
    scenario = frame["scenario"]
    if scenario[0] != scenario[-1]:  # ordered by scenario: else every row is of one scenario
        change |= np.diff(scenario.rle_id().to_numpy()) != 0
    return np.concatenate([[0], np.flatnonzero(change) + 1, [frame.height]]).astype(np.int64)
