"""Leave-one-expert-drive-out evaluation: every expert drive is tested by models that never saw
any of it.

The blocked protocol holds out 30 s blocks, but the other blocks of the same drive are in
training: the same road, traffic pattern and driver on the same day. Here each expert scenario
(one drive) ``d`` is a fold: the models train on every frame of every other expert drive and
score ``d``'s frames (the negatives) and every abnormal frame (the positives). A fold's metric
table is :func:`r3_ops.learning.metrics.metric_table` of its scores; folds are summarised per
score and category by the mean, minimum and maximum AUROC over the folds, and by the mean over
the folds recorded at the positives' location (the release's abnormal drives are all on the
FMTC track, so a highway fold also measures the distance between locations).

A fold's features are the features table with its splits rewritten (:func:`fold_features`):
``split_blocked`` is ``test`` for ``d`` and ``train`` for the other expert drives, and every
expert frame is block 0, so the blocked protocol's windows and guard then mean exactly this
(windows run across the old block boundaries; no guard frame falls outside ``d``). Training and
scoring are the project's own (:func:`r3_ops.learning.models.train_models`,
:func:`r3_ops.learning.scores.score_frames`, protocol ``blocked``).
"""

from __future__ import annotations

import numpy as np
import polars as pl

from r3_ops.core.categories import CATEGORY_NAMES

__all__ = ["expert_drives", "fold_features", "fold_cells", "summarise", "summary_markdown"]


def expert_drives(features: pl.DataFrame) -> list[str]:
    """The expert scenarios (drives) of a features table, sorted by name."""
    return sorted(features.filter(pl.col("is_expert"))["scenario"].unique().to_list())


def fold_features(features: pl.DataFrame, drive: str) -> pl.DataFrame:
    """The features table of the fold that leaves out expert drive ``drive`` (module
    docstring); abnormal rows unchanged."""
    if drive not in expert_drives(features):
        raise ValueError(f"fold_features: {drive!r} is not an expert scenario of the table")
    if len(expert_drives(features)) < 2:
        raise ValueError("fold_features: a fold needs at least one other expert drive to train on")
    expert = pl.col("is_expert")
    return features.with_columns(
        split_blocked=pl.when(~expert | (pl.col("scenario") == drive)).then(pl.lit("test"))
        .otherwise(pl.lit("train")),
        block=pl.when(expert).then(pl.lit(0, dtype=pl.Int32)).otherwise(pl.col("block")))


def fold_cells(drive: str, location: str, table: pl.DataFrame) -> pl.DataFrame:
    """One fold's metric table (:func:`r3_ops.learning.metrics.metric_table`) as long rows:
    ``drive``, ``location``, ``score``, ``frames``, ``category``, ``auroc``, ``aupr``."""
    rows = []
    for row in table.iter_rows(named=True):
        for category in CATEGORY_NAMES:
            rows.append({"drive": drive, "location": location, "score": row["score"],
                         "frames": row["frames"], "category": category,
                         "auroc": row[f"{category}_auroc"], "aupr": row[f"{category}_aupr"]})
    return pl.DataFrame(rows, schema={"drive": pl.String, "location": pl.String,
                                      "score": pl.String, "frames": pl.Int32,
                                      "category": pl.String, "auroc": pl.Float64,
                                      "aupr": pl.Float64})


def summarise(cells: pl.DataFrame, positives_location: str = "fmtc") -> pl.DataFrame:
    """Per score, frames and category: folds, mean / min / max AUROC over the folds, the mean
    over the folds recorded at ``positives_location`` and the mean AUPR."""
    same = pl.col("location") == positives_location
    return (cells.group_by("score", "frames", "category", maintain_order=True)
            .agg(folds=pl.len(), auroc_mean=pl.col("auroc").mean(),
                 auroc_min=pl.col("auroc").min(), auroc_max=pl.col("auroc").max(),
                 auroc_same_location=pl.col("auroc").filter(same).mean(),
                 aupr_mean=pl.col("aupr").mean()))


def summary_markdown(summary: pl.DataFrame, blocked: pl.DataFrame | None = None,
                     positives_location: str = "fmtc") -> str:
    """Mean AUROC over the folds per score and category, ``[min, max]`` beneath, the
    same-location mean in parentheses; with ``blocked`` (the blocked protocol's metric table),
    its AUROC beside, so the difference is what a drive seen in training adds."""
    from r3_ops.learning.metrics import category_label

    lines = ["| score | frames | " + " | ".join(": ".join(category_label(c))
                                                for c in CATEGORY_NAMES) + " |",
             "|---|---:|" + "---:|" * len(CATEGORY_NAMES)]
    keys = summary.select("score", "frames").unique(maintain_order=True).rows()
    for score, frames in keys:
        part = {r["category"]: r for r in summary.filter(
            (pl.col("score") == score) & (pl.col("frames") == frames)).iter_rows(named=True)}
        reference = None
        if blocked is not None:
            match = blocked.filter((pl.col("score") == score) & (pl.col("frames") == frames))
            reference = match.row(0, named=True) if len(match) else None
        cells = []
        for category in CATEGORY_NAMES:
            r = part.get(category)
            if r is None or r["auroc_mean"] is None:
                cells.append("-")
                continue
            text = (f"{r['auroc_mean']:.3f} [{r['auroc_min']:.3f}, {r['auroc_max']:.3f}] "
                    f"({_number(r['auroc_same_location'])})")
            if reference is not None and reference.get(f"{category}_auroc") is not None:
                text += f"; blocked {reference[f'{category}_auroc']:.3f}"
            cells.append(text)
        lines.append(f"| {score} | {frames} | " + " | ".join(cells) + " |")
    lines += ["", f"Cells: mean AUROC over the left-out drives [min, max] (mean over the "
              f"{positives_location} drives); blocked: the blocked protocol's AUROC of the same "
              f"score (drives partly in training)."]
    return "\n".join(lines) + "\n"


def _number(value: float | None) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{value:.3f}"
