"""Materialization metadata every user looks for: counts, previews, parameters, pictures."""

from __future__ import annotations

import base64
from typing import Any

import dagster as dg
import polars as pl
import pyarrow as pa


def markdown_table(frame: pl.DataFrame, max_rows: int = 10, float_digits: int = 3) -> str:
    """A small Markdown table of the first rows of ``frame``."""
    frame = frame.head(max_rows)
    header = "| " + " | ".join(frame.columns) + " |"
    rule = "|" + "|".join("---" for _ in frame.columns) + "|"
    lines = [header, rule]
    for row in frame.iter_rows():
        cells = [f"{v:.{float_digits}f}" if isinstance(v, float) else str(v) for v in row]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def preview(table: pa.Table | pl.DataFrame, max_rows: int = 5) -> dg.MetadataValue:
    frame = table if isinstance(table, pl.DataFrame) else pl.from_arrow(table)
    return dg.MetadataValue.md(markdown_table(frame, max_rows))


def image(png: bytes, title: str = "") -> dg.MetadataValue:
    """A PNG embedded in Markdown (renders in the UI)."""
    encoded = base64.b64encode(png).decode()
    return dg.MetadataValue.md(f"{'### ' + title if title else ''}\n\n"
                               f"![{title}](data:image/png;base64,{encoded})")


def describe(table: pa.Table | pl.DataFrame, **extra: Any) -> dict[str, Any]:
    """Rows, scenarios, frames and a preview of a per-frame table."""
    frame = table if isinstance(table, pl.DataFrame) else pl.from_arrow(table)
    meta: dict[str, Any] = {"rows": dg.MetadataValue.int(frame.height)}
    if "scenario" in frame.columns:
        meta["scenarios"] = dg.MetadataValue.int(frame["scenario"].n_unique())
        if "frame" in frame.columns:
            meta["frames"] = dg.MetadataValue.int(
                frame.select(pl.struct("scenario", "frame").n_unique()).item())
    meta["preview"] = preview(frame)
    meta.update(extra)
    return meta
