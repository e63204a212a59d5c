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

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import polars as pl
from numba import njit
from threadpoolctl import threadpool_limits

from r3_ops.config.learning import BootstrapConfig
from r3_ops.core.categories import CATEGORY_NAMES

__all__ = ["BootstrapConfig", "NEGATIVES", "ScenarioCurves", "weighted_auroc_aupr",
           "negative_frames", "bootstrap_cells", "format_cells"]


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


class ScenarioCurves:
    """AUROC and AUPR of one cell for many scenario weightings at once.

    A bootstrap replicate weights every frame by how often its scenario was drawn, so both
    metrics depend on the frames only through per-scenario sums, computed once here:

    - AUROC is the weighted share of (positive, negative) frame pairs ranked right (ties half):
      ``c' A d / ((c' n_pos)(d' n_neg))``, with ``A[i, j]`` the pairs positive scenario ``i``
      wins against negative scenario ``j`` and ``c``, ``d`` the scenario counts;
    - AUPR (average precision) sums precision times the recall step over the distinct positive
      scores ``t`` (descending): true and false positives at ``t`` are ``c' P[:, t]`` and
      ``d' N[:, t]``, with ``P``/``N`` the frames of each scenario scoring at least ``t``.

    Equal to :func:`weighted_auroc_aupr` on the frame weights (to float rounding), at the cost
    of matrix products over scenarios instead of a sort and cumulative sums over frames per
    replicate.
    """

    def __init__(self, values: np.ndarray, positive: np.ndarray, positive_scenario: np.ndarray,
                 n_positive_scenarios: int, negative_scenario: np.ndarray,
                 n_negative_scenarios: int) -> None:
        values = np.asarray(values, dtype=np.float64)
        positive = np.asarray(positive, dtype=bool)
        pos_values, neg_values = values[positive], values[~positive]
        self.thresholds = np.unique(pos_values)[::-1]
        self.wins = np.zeros((n_positive_scenarios, n_negative_scenarios))
        self.at_least_neg = np.zeros((n_negative_scenarios, self.thresholds.size))
        for j in range(n_negative_scenarios):
            ranked = np.sort(neg_values[negative_scenario == j])
            below = np.searchsorted(ranked, pos_values, side="left")
            tied = np.searchsorted(ranked, pos_values, side="right") - below
            self.wins[:, j] = np.bincount(positive_scenario, below + 0.5 * tied,
                                          minlength=n_positive_scenarios)
            self.at_least_neg[j] = ranked.size - np.searchsorted(ranked, self.thresholds, "left")
        self.at_least_pos = np.zeros((n_positive_scenarios, self.thresholds.size))
        for i in range(n_positive_scenarios):
            ranked = np.sort(pos_values[positive_scenario == i])
            self.at_least_pos[i] = ranked.size - np.searchsorted(ranked, self.thresholds, "left")
        self.at_least_pos = self.at_least_pos.astype(np.float32)
        self.at_least_neg = self.at_least_neg.astype(np.float32)
        self.n_pos = np.bincount(positive_scenario, minlength=n_positive_scenarios).astype(float)
        self.n_neg = np.bincount(negative_scenario, minlength=n_negative_scenarios).astype(float)

    def auroc_aupr(self, counts_pos: np.ndarray, counts_neg: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """AUROC and AUPR per row of the scenario counts ``counts_pos`` (B, positive
        scenarios) and ``counts_neg`` (B, negative scenarios); NaN where a class weighs 0."""
        c = np.asarray(counts_pos, dtype=np.float64)
        d = np.asarray(counts_neg, dtype=np.float64)
        total_pos, total_neg = c @ self.n_pos, d @ self.n_neg
        # integer counts below 2**24: float32 products are exact, and twice as fast
        true_positive = c.astype(np.float32) @ self.at_least_pos
        false_positive = d.astype(np.float32) @ self.at_least_neg
        with np.errstate(divide="ignore", invalid="ignore"):
            auroc = np.einsum("bi,ij,bj->b", c, self.wins, d) / (total_pos * total_neg)
            aupr = _precision_sums(true_positive, false_positive) / total_pos
        bad = (total_pos <= 0) | (total_neg <= 0)
        auroc[bad] = np.nan
        aupr[bad] = np.nan
        return auroc, aupr


@njit(cache=True, nogil=True)
def _precision_sums(true_positive: np.ndarray, false_positive: np.ndarray) -> np.ndarray:
    """Per row: the sum over thresholds of (recall step in positives) x precision, for the
    cumulative true and false positive weights (B, thresholds) at descending thresholds."""
    out = np.zeros(true_positive.shape[0])
    for b in range(true_positive.shape[0]):
        previous = 0.0
        for k in range(true_positive.shape[1]):
            tp = np.float64(true_positive[b, k])  # float32 in: exact integers, summed in float64
            if tp > previous:
                out[b] += (tp - previous) * tp / (tp + np.float64(false_positive[b, k]))
            previous = tp
    return out


NEGATIVES = ("all", "same_location")
"""Which expert frames are a cell's negatives: all of them, or only those recorded at the
locations of the category's positive frames (the location-matched view: in the release every
abnormal scenario is on the FMTC track, so mixed-location negatives also measure how far the
other locations lie from it)."""


def negative_frames(scores: pl.DataFrame, member: np.ndarray, negatives: str) -> np.ndarray:
    """The expert frames that are negatives of a cell whose positives are ``member``; the
    location is the first level of ``partition_key`` (``fmtc/straight/expert`` -> ``fmtc``)."""
    expert = scores["is_expert"].to_numpy()
    if negatives == "all":
        return expert
    if negatives != "same_location":
        raise ValueError(f"negatives {negatives!r}: expected one of {NEGATIVES}")
    location = scores["partition_key"].str.split("/").list.first().to_numpy()
    return expert & np.isin(location, np.unique(location[member]))


def bootstrap_cells(scores: pl.DataFrame, score_columns: list[str],
                    config: BootstrapConfig = BootstrapConfig(),
                    negatives: str = "all") -> pl.DataFrame:
    """One row per (score column, category): point AUROC / AUPR, their intervals, base rate,
    counts and ``inverted``. ``scores``: a scores table (``scenario``, ``is_expert``, the category
    columns, the score columns, and ``partition_key`` for ``negatives="same_location"``; rows
    with a null score are left out of that column); ``negatives``: see :data:`NEGATIVES`."""
    # the category columns side by side on the cores (threads: the matrix products and the
    # kernel release the GIL; each column draws from its own seeded generator, so the rows do
    # not depend on the thread count), one BLAS thread each (BLAS threads spin and
    # oversubscribe a shared machine)
    with threadpool_limits(limits=1), ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        per_category = pool.map(lambda job: _category_cells(scores, score_columns, config,
                                                            negatives, *job),
                                enumerate(CATEGORY_NAMES))
        rows = [row for category_rows in per_category for row in category_rows]
    schema = {"score_column": pl.String, "category": pl.String, "n_positive": pl.Int64,
              "n_negative": pl.Int64, "n_positive_scenarios": pl.Int64,
              "n_negative_scenarios": pl.Int64, "auroc": pl.Float64, "auroc_low": pl.Float64,
              "auroc_high": pl.Float64, "aupr": pl.Float64, "aupr_low": pl.Float64,
              "aupr_high": pl.Float64, "aupr_base_rate": pl.Float64, "inverted": pl.Boolean}
    return pl.DataFrame(rows, schema=schema)


def _category_cells(scores: pl.DataFrame, score_columns: list[str], config: BootstrapConfig,
                    negatives: str, column_index: int, category: str) -> list[dict]:
    """The rows of :func:`bootstrap_cells` for one category column."""
    expert_all = scores["is_expert"].to_numpy()
    scenario_all = scores["scenario"].to_numpy()
    alpha = (1.0 - config.confidence) / 2
    rows, draws = [], {}
    member = scores[category].to_numpy() & ~expert_all
    negative = negative_frames(scores, member, negatives)
    for column in score_columns:
        values_all = scores[column].to_numpy().astype(np.float64)
        keep = (member | negative) & np.isfinite(values_all)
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
        curves = ScenarioCurves(values, positive, codes_pos[1], n_pos, codes_neg[1], n_neg)
        if (n_pos, n_neg) not in draws:  # the same replicates for every score of the column
            draws[n_pos, n_neg] = _scenario_counts(config, column_index, n_pos, n_neg)
        aurocs, auprs = [], []
        for counts_pos, counts_neg in draws[n_pos, n_neg]:
            auroc, aupr = curves.auroc_aupr(counts_pos, counts_neg)
            aurocs.append(auroc)
            auprs.append(aupr)
        auroc_b, aupr_b = np.concatenate(aurocs), np.concatenate(auprs)
        point_auroc, point_aupr = curves.auroc_aupr(np.ones((1, n_pos)), np.ones((1, n_neg)))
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
    return rows


def _scenario_counts(config: BootstrapConfig, column_index: int, n_pos: int, n_neg: int
                     ) -> list[tuple[np.ndarray, np.ndarray]]:
    """The replicates of one category column in chunks: how often each positive and each
    negative scenario is drawn, with replacement, from ``default_rng([seed, column_index])``."""
    rng = np.random.default_rng([config.seed, column_index])
    chunks = []
    for start in range(0, config.resamples, config.chunk):
        b = min(config.chunk, config.resamples - start)
        counts_pos = np.stack([np.bincount(rng.integers(0, n_pos, n_pos), minlength=n_pos)
                               for _ in range(b)])
        counts_neg = np.stack([np.bincount(rng.integers(0, n_neg, n_neg), minlength=n_neg)
                               for _ in range(b)])
        chunks.append((counts_pos, counts_neg))
    return chunks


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
