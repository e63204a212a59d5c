"""A small partitioned table for the storage tests (and the writer processes they start)."""

from __future__ import annotations

import pyarrow as pa

KEY = "fmtc/straight/expert"
"""The partition the storage tests write."""

SCHEMA = pa.schema([("scenario", pa.string()), ("frame", pa.int32()), ("x", pa.float32())])


def small_table(scenario: str, rows: int, value: float = 0.0) -> pa.Table:
    """``rows`` frames of one scenario, ``x`` counting up from ``value``."""
    return pa.table({"scenario": [scenario] * rows, "frame": list(range(1, rows + 1)),
                     "x": [value + i for i in range(rows)]}, schema=SCHEMA)
