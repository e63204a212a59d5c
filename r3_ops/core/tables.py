"""Helpers on polars tables shared by the stages."""

from __future__ import annotations

from collections.abc import Sequence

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
