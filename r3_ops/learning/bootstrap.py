"""Scenario-level bootstrap confidence intervals of the metric table's cells (issue 14, section 2).

Frames of one scenario are strongly correlated (10 Hz, nearly identical neighbours), so frames
are not independent draws: the resampling unit is the **scenario**. For every category column,
the cell's frames are the expert test frames (negatives) and the category's abnormal frames
(positives); a replicate draws, with replacement, as many expert scenarios as the cell has and,
independently, as many of the category's abnormal scenarios, and weights every frame by how often
its scenario was drawn. AUROC and AUPR of the weighted frames equal scikit-learn's
``roc_auc_score`` / ``average_precision_score`` with ``sample_weight`` (ties handled the same
way). The interval is the percentile interval of the replicates. All score rows of one column see
the same replicates (paired), drawn from ``numpy.random.default_rng([seed, column index])``.

Alongside: the AUPR base rate (positive share, the AUPR of a random score), the frame and scenario
counts, and whether the AUROC is below 0.5 (the score ranks expert frames as more anomalous:
"inverted").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from r3_ops.core.categories import CATEGORY_NAMES

__all__ = ["BootstrapConfig", "weighted_auroc_aupr", "bootstrap_cells", "format_cells"]


@dataclass(frozen=True)
class BootstrapConfig:
    """How the intervals are drawn."""

    version: str = "1"
    resamples: int = 1000
    """Bootstrap replicates per cell (1000: the percentile interval's 2.5 % tails hold 25
    replicates each)."""
    confidence: float = 0.95
    """Coverage of the percentile interval."""
    seed: int = 0
    chunk: int = 100
    """Replicates evaluated together (memory: chunk x frames float64)."""


def weighted_auroc_aupr(scores: np.ndarray, positive: np.ndarray, weights: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """AUROC and AUPR (average precision) for each row of ``weights`` (B, n): frame weights of
    ``scores`` (n,) with labels ``positive`` (n,). Equal to scikit-learn with ``sample_weight``."""
    weights = np.atleast_2d(np.asarray(weights, dtype=np.float64))
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="mergesort")
    ranked = np.asarray(scores, dtype=np.float64)[order]
    label = np.asarray(positive, dtype=bool)[order]
    w = weights[:, order]
    # the last index of every group of tied scores (thresholds)
    ends = np.r_[np.flatnonzero(np.diff(ranked) != 0), len(ranked) - 1]
    true_positive = np.cumsum(np.where(label, w, 0.0), axis=1)[:, ends]
    false_positive = np.cumsum(np.where(label, 0.0, w), axis=1)[:, ends]
    total_positive, total_negative = true_positive[:, -1:], false_positive[:, -1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        tpr = np.concatenate([np.zeros_like(total_positive), true_positive / total_positive], 1)
        fpr = np.concatenate([np.zeros_like(total_negative), false_positive / total_negative], 1)
        auroc = np.sum(np.diff(fpr, axis=1) * (tpr[:, 1:] + tpr[:, :-1]) / 2, axis=1)
        precision = true_positive / (true_positive + false_positive)
        precision = np.where(true_positive + false_positive > 0, precision, 1.0)
        recall_step = np.diff(tpr, axis=1)
        aupr = np.sum(recall_step * precision, axis=1)
    bad = (total_positive[:, 0] <= 0) | (total_negative[:, 0] <= 0)
    auroc[bad] = np.nan
    aupr[bad] = np.nan
    return auroc, aupr


def bootstrap_cells(scores: pl.DataFrame, score_columns: list[str],
                    config: BootstrapConfig = BootstrapConfig()) -> pl.DataFrame:
    """One row per (score column, category): point AUROC / AUPR, their intervals, base rate,
    counts and ``inverted``. ``scores``: a scores table (``scenario``, ``is_expert``, the category
    columns, the score columns; rows with a null score are left out of that column)."""
    expert_all = scores["is_expert"].to_numpy()
    scenario_all = scores["scenario"].to_numpy()
    alpha = (1.0 - config.confidence) / 2
    rows = []
    for column_index, category in enumerate(CATEGORY_NAMES):
        member = scores[category].to_numpy() & ~expert_all
        for column in score_columns:
            values_all = scores[column].to_numpy().astype(np.float64)
            keep = (member | expert_all) & np.isfinite(values_all)
            positive, values = member[keep], values_all[keep]
            row = {"score_column": column, "category": category,
                   "n_positive": int(positive.sum()), "n_negative": int((~positive).sum())}
            if not positive.any() or positive.all():
                rows.append(row)
                continue
            names = scenario_all[keep]
            codes_pos = np.unique(names[positive], return_inverse=True)
            codes_neg = np.unique(names[~positive], return_inverse=True)
            n_pos, n_neg = len(codes_pos[0]), len(codes_neg[0])
            frame_pos = np.zeros(len(values), dtype=np.int64)
            frame_neg = np.zeros(len(values), dtype=np.int64)
            frame_pos[positive] = codes_pos[1]
            frame_neg[~positive] = codes_neg[1]
            rng = np.random.default_rng([config.seed, column_index])
            aurocs, auprs = [], []
            for start in range(0, config.resamples, config.chunk):
                b = min(config.chunk, config.resamples - start)
                counts_pos = np.stack([np.bincount(rng.integers(0, n_pos, n_pos), minlength=n_pos)
                                       for _ in range(b)])
                counts_neg = np.stack([np.bincount(rng.integers(0, n_neg, n_neg), minlength=n_neg)
                                       for _ in range(b)])
                weights = np.where(positive, counts_pos[:, frame_pos], counts_neg[:, frame_neg])
                auroc, aupr = weighted_auroc_aupr(values, positive, weights)
                aurocs.append(auroc)
                auprs.append(aupr)
            auroc_b, aupr_b = np.concatenate(aurocs), np.concatenate(auprs)
            point_auroc, point_aupr = weighted_auroc_aupr(values, positive, np.ones(len(values)))
            row.update({
                "n_positive_scenarios": n_pos, "n_negative_scenarios": n_neg,
                "auroc": float(point_auroc[0]),
                "auroc_low": float(np.nanquantile(auroc_b, alpha)),
                "auroc_high": float(np.nanquantile(auroc_b, 1 - alpha)),
                "aupr": float(point_aupr[0]),
                "aupr_low": float(np.nanquantile(aupr_b, alpha)),
                "aupr_high": float(np.nanquantile(aupr_b, 1 - alpha)),
                "aupr_base_rate": float(positive.mean()),
                "inverted": bool(point_auroc[0] < 0.5)})
            rows.append(row)
    schema = {"score_column": pl.String, "category": pl.String, "n_positive": pl.Int64,
              "n_negative": pl.Int64, "n_positive_scenarios": pl.Int64,
              "n_negative_scenarios": pl.Int64, "auroc": pl.Float64, "auroc_low": pl.Float64,
              "auroc_high": pl.Float64, "aupr": pl.Float64, "aupr_low": pl.Float64,
              "aupr_high": pl.Float64, "aupr_base_rate": pl.Float64, "inverted": pl.Boolean}
    return pl.DataFrame(rows, schema=schema)


def format_cells(cells: pl.DataFrame) -> str:
    """Markdown: one row per score column, cells ``AUROC [low, high] / AUPR [low, high]``, the
    base rate row first; inverted AUROCs (below 0.5) in italics."""
    categories = [c for c in CATEGORY_NAMES if c in set(cells["category"])]
    header = "| score | " + " | ".join(c.replace("_", " ", 1) for c in categories) + " |"
    lines = [header, "|---|" + "---|" * len(categories)]
    base = {r["category"]: r["aupr_base_rate"] for r in cells.iter_rows(named=True)}
    lines.append("| AUPR base rate | " + " | ".join(
        "-" if base.get(c) is None else f"{base[c]:.3f}" for c in categories) + " |")
    for column in cells["score_column"].unique(maintain_order=True).to_list():
        by = {r["category"]: r for r in cells.filter(pl.col("score_column") == column)
              .iter_rows(named=True)}
        parts = []
        for category in categories:
            r = by.get(category)
            if r is None or r["auroc"] is None:
                parts.append("-")
                continue
            auroc = (f"{r['auroc']:.3f} [{r['auroc_low']:.3f}, {r['auroc_high']:.3f}]")
            if r["inverted"]:
                auroc = f"*{auroc}*"
            parts.append(f"{auroc} / {r['aupr']:.3f} [{r['aupr_low']:.3f}, {r['aupr_high']:.3f}]")
        lines.append(f"| {column} | " + " | ".join(parts) + " |")
    lines += ["", "Cells: AUROC [95 % CI] / AUPR [95 % CI], scenario-level bootstrap; *italic*: "
              "AUROC below 0.5 (inverted score)."]
    return "\n".join(lines) + "\n"
