"""The metric table of REFERENCE §8: AUROC and AUPR of every score for every abnormal category.

Rows: one per score column of the scores table (``mdn_epistemic_5f`` -> score ``mdn_epistemic``,
frames 5). Columns: ``score``, ``frames``, ``n_expert`` (negatives), then for each category of
:data:`r3_ops.core.categories.CATEGORY_NAMES` and for ``all_abnormal`` the pair ``<column>_auroc``,
``<column>_aupr``. Abnormal frames of the category are the positives, held-out expert frames the
negatives (scikit-learn ``roc_auc_score`` / ``average_precision_score``); frames of other abnormal
categories are left out of that column. A category with no positive frames gets nulls.
"""

from __future__ import annotations

import math
import re
from typing import Literal

import numpy as np
import polars as pl

from r3_ops.core.categories import CATEGORY_NAMES

ALL_ABNORMAL = "all_abnormal"
METRIC_COLUMNS: tuple[str, ...] = (*CATEGORY_NAMES, ALL_ABNORMAL)
"""The table's category columns, in order."""

_SCORE_COLUMN = re.compile(r"^(?P<score>.+)_(?P<frames>\d+)f$")

_HAZARD_LABELS = {
    "unstable_driving": "unstable driving",
    "failing_lane_keeping": "failing lane keeping",
    "dangerous_lane_changing": "dangerous lane changing",
    "dangerous_overtaking": "dangerous overtaking",
    "near_collision": "near collision",
}


def score_column_names(scores: pl.DataFrame) -> list[str]:
    """The score columns of a scores table: float columns named ``<score>_<n>f``."""
    return [c for c, dtype in scores.schema.items()
            if _SCORE_COLUMN.match(c) and dtype in (pl.Float32, pl.Float64)]


def metric_table(scores: pl.DataFrame) -> pl.DataFrame:
    """AUROC / AUPR of every score column against every category (module docstring)."""
    from sklearn.metrics import average_precision_score, roc_auc_score  # seconds to import

    required = ["is_expert", *CATEGORY_NAMES]
    missing = [c for c in required if c not in scores.columns]
    if missing:
        raise ValueError(f"metric_table: scores table lacks columns {missing}")
    columns = score_column_names(scores)
    if not columns:
        raise ValueError("metric_table: scores table has no score columns named '<score>_<n>f'")
    expert = scores["is_expert"].to_numpy()
    if not expert.any():
        raise ValueError("metric_table: scores table has no expert (negative) frames")
    positives = {name: scores[name].to_numpy() & ~expert for name in CATEGORY_NAMES}
    positives[ALL_ABNORMAL] = ~expert
    rows = []
    for column in columns:
        match = _SCORE_COLUMN.match(column)
        values = scores[column].to_numpy().astype(np.float64)
        if not np.isfinite(values).all():
            raise ValueError(f"metric_table: score column {column!r} has non-finite values")
        row: dict[str, object] = {"score": match["score"], "frames": int(match["frames"]),
                                  "n_expert": int(expert.sum())}
        for name in METRIC_COLUMNS:
            positive = positives[name]
            auroc = aupr = None
            if positive.any():
                keep = positive | expert
                labels, ranked = positive[keep], values[keep]
                auroc = float(roc_auc_score(labels, ranked))
                aupr = float(average_precision_score(labels, ranked))
            row[f"{name}_auroc"], row[f"{name}_aupr"] = auroc, aupr
        rows.append(row)
    schema = {"score": pl.String, "frames": pl.Int32, "n_expert": pl.Int64}
    schema.update({f"{name}_{metric}": pl.Float64 for name in METRIC_COLUMNS for metric in ("auroc", "aupr")})
    return pl.DataFrame(rows, schema=schema)


def category_label(name: str) -> tuple[str, str]:
    """(road, hazard) display labels of a category column, e.g. ('straight', 'near collision')."""
    if name == ALL_ABNORMAL:
        return "all", "abnormal"
    road, hazard = name.split("_", 1)
    return road, _HAZARD_LABELS.get(hazard, hazard.replace("_", " "))


def best_marks(table: pl.DataFrame) -> dict[str, np.ndarray]:
    """Per metric column, a boolean mask of the rows holding the column's best (maximum) value."""
    marks = {}
    for name in METRIC_COLUMNS:
        for metric in ("auroc", "aupr"):
            column = f"{name}_{metric}"
            values = table[column].to_numpy().astype(np.float64)
            finite = np.isfinite(values)
            best = values[finite].max() if finite.any() else math.nan
            marks[column] = finite & (values >= best - 5e-4)
    return marks


def format_table(table: pl.DataFrame, style: Literal["terminal", "markdown"]) -> str:
    """The metric table as aligned text: cells ``AUROC / AUPR``, the best per column marked.

    ``terminal``: fixed-width columns, best values followed by ``*``; ``markdown``: a pipe table,
    best values in bold. Values within 0.0005 of a column's maximum count as best (ties are all
    marked).
    """
    if style not in ("terminal", "markdown"):
        raise ValueError(f"format_table: style {style!r}; expected 'terminal' or 'markdown'")
    marks = best_marks(table)

    def number(column: str, row: int) -> str:
        value = table[column][row]
        if value is None or not math.isfinite(value):
            return "-" if style == "markdown" else "  -   "
        text = f"{value:.3f}"
        if marks[column][row]:
            return f"**{text}**" if style == "markdown" else f"{text}*"
        return text if style == "markdown" else f"{text} "

    body = []
    for row in range(len(table)):
        cells = [table["score"][row], str(table["frames"][row])]
        cells += [f"{number(f'{name}_auroc', row)} / {number(f'{name}_aupr', row)}"
                  for name in METRIC_COLUMNS]
        body.append(cells)
    labels = [category_label(name) for name in METRIC_COLUMNS]
    if style == "markdown":
        header = ["score", "frames"] + [f"{road}: {hazard}" for road, hazard in labels]
        lines = ["| " + " | ".join(header) + " |",
                 "|" + "|".join(["---", "---:"] + [":---:"] * len(labels)) + "|"]
        lines += ["| " + " | ".join(cells) + " |" for cells in body]
        lines.append("")
        lines.append("Cells: AUROC / AUPR, abnormal frames positive, held-out expert frames negative; "
                     "**bold**: best in the column.")
        return "\n".join(lines) + "\n"
    headers = [["", ""], ["", ""], ["score", "frames"]]
    for road, hazard in labels:
        first, _, second = hazard.rpartition(" ") if " " in hazard else ("", "", hazard)
        if first.count(" ") and len(first) > len(second):     # "dangerous lane changing"
            first, second = first.split(" ", 1)[0], hazard.split(" ", 1)[1]
        headers[0].append(road)
        headers[1].append(first)
        headers[2].append(second)
    widths = [max(len(r[i]) for r in [*headers, *body]) for i in range(len(headers[0]))]

    def line(cells: list[str]) -> str:
        first = cells[0].ljust(widths[0])
        rest = [cells[i].rjust(widths[i]) if i == 1 else cells[i].center(widths[i])
                for i in range(1, len(cells))]
        return "  ".join([first, *rest]).rstrip()

    lines = [line(header) for header in headers] + ["  ".join("-" * w for w in widths)]
    lines += [line(cells) for cells in body]
    lines.append("")
    lines.append("cells: AUROC / AUPR (abnormal positive, held-out expert negative); * best in column")
    return "\n".join(lines) + "\n"
