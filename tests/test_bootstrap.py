"""Scenario-level bootstrap of the metric table's cells (issue 14 section 2)."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from sklearn.metrics import average_precision_score, roc_auc_score

from r3_ops.learning import bootstrap
from r3_ops.core.categories import CATEGORY_NAMES, category_membership


def scores_table(seed: int = 0) -> pl.DataFrame:
    """Scenarios of 40 frames with a per-scenario offset (frames of a scenario are correlated),
    abnormal scenarios shifted up; scores rounded so that ties occur."""
    rng = np.random.default_rng(seed)
    rows = []
    keys = ["fmtc/any/expert"] * 6 + ["fmtc/straight/near_collision"] * 5 + \
        ["fmtc/crossroad/unstable_driving"] * 4
    for index, key in enumerate(keys):
        offset = rng.normal(0, 0.7) + (0.0 if key.endswith("expert") else 0.8)
        for frame in range(40):
            rows.append({"scenario": f"s{index:02d}", "frame": frame + 1,
                         "is_expert": key.endswith("expert"), **category_membership(key),
                         "score_1f": round(offset + rng.normal(0, 0.5), 1)})
    return pl.DataFrame(rows)


def test_weighted_auroc_and_aupr_equal_scikit_learn_with_sample_weights() -> None:
    rng = np.random.default_rng(1)
    values = np.round(rng.normal(size=300), 1)               # many ties
    positive = rng.random(300) < 0.3
    weights = rng.integers(0, 4, size=(3, 300)).astype(float)
    auroc, aupr = bootstrap.weighted_auroc_aupr(values, positive, weights)
    for b in range(3):
        assert auroc[b] == pytest.approx(roc_auc_score(positive, values, sample_weight=weights[b]),
                                         abs=1e-12)
        assert aupr[b] == pytest.approx(
            average_precision_score(positive, values, sample_weight=weights[b]), abs=1e-12)


def test_bootstrap_is_seeded_and_brackets_the_point_estimate() -> None:
    table = scores_table()
    config = bootstrap.BootstrapConfig(resamples=200, seed=5)
    first = bootstrap.bootstrap_cells(table, ["score_1f"], config)
    assert first.equals(bootstrap.bootstrap_cells(table, ["score_1f"], config))
    other = bootstrap.bootstrap_cells(table, ["score_1f"], bootstrap.BootstrapConfig(
        resamples=200, seed=6))
    assert not first.equals(other)
    cell = first.filter(pl.col("category") == "straight_near_collision").row(0, named=True)
    chosen = table.filter(pl.col("is_expert") | pl.col("straight_near_collision"))
    assert cell["auroc"] == pytest.approx(roc_auc_score(
        chosen["straight_near_collision"].to_numpy(), chosen["score_1f"].to_numpy()), abs=1e-12)
    assert cell["auroc_low"] < cell["auroc"] < cell["auroc_high"]
    assert cell["aupr_low"] < cell["aupr"] < cell["aupr_high"]
    assert cell["aupr_base_rate"] == pytest.approx(200 / 440)
    assert (cell["n_positive_scenarios"], cell["n_negative_scenarios"]) == (5, 6)
    assert first.filter(pl.col("category") == "straight_unstable_driving")["auroc"].is_null().all()
    assert set(first["category"]) == set(CATEGORY_NAMES)


def test_scenario_resampling_is_wider_than_frame_resampling() -> None:
    # with per-scenario offsets, frames are not independent: resampling scenarios must give a
    # wider interval than resampling frames (the frame bootstrap is the optimistic one)
    table = scores_table()
    cell = bootstrap.bootstrap_cells(table, ["score_1f"], bootstrap.BootstrapConfig(
        resamples=300)).filter(pl.col("category") == "straight_near_collision").row(0, named=True)
    chosen = table.filter(pl.col("is_expert") | pl.col("straight_near_collision"))
    labels, values = chosen["straight_near_collision"].to_numpy(), chosen["score_1f"].to_numpy()
    rng = np.random.default_rng(0)
    frame_level = []
    for _ in range(300):
        rows = rng.integers(0, len(values), len(values))
        frame_level.append(roc_auc_score(labels[rows], values[rows]))
    frame_width = np.quantile(frame_level, 0.975) - np.quantile(frame_level, 0.025)
    assert cell["auroc_high"] - cell["auroc_low"] > 1.5 * frame_width


def test_inverted_scores_are_flagged() -> None:
    table = scores_table().with_columns(flipped_1f=-pl.col("score_1f"))
    cells = bootstrap.bootstrap_cells(table, ["score_1f", "flipped_1f"],
                                      bootstrap.BootstrapConfig(resamples=50))
    chosen = cells.filter(pl.col("category") == "straight_near_collision")
    assert chosen.select("score_column", "inverted").rows() == [("score_1f", False),
                                                                ("flipped_1f", True)]
    assert "*" in bootstrap.format_cells(cells)
