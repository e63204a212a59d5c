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


def test_scenario_curves_equal_scikit_learn_on_the_frame_weights_of_scenario_counts() -> None:
    """The per-scenario shortcut (pair wins, frames above each threshold) gives, for random
    scenario counts, scikit-learn's AUROC and average precision with each frame weighted by its
    scenario's count (ties and zero counts included)."""
    rng = np.random.default_rng(7)
    n_pos_scen, n_neg_scen = 6, 4
    positive = rng.random(400) < 0.4
    scenario = np.where(positive, rng.integers(0, n_pos_scen, 400), rng.integers(0, n_neg_scen, 400))
    values = np.round(rng.normal(size=400) + positive * scenario * 0.2, 1)  # ties
    curves = bootstrap.ScenarioCurves(values, positive, scenario[positive], n_pos_scen,
                                      scenario[~positive], n_neg_scen)
    counts_pos = rng.integers(0, 3, (5, n_pos_scen))
    counts_neg = rng.integers(0, 3, (5, n_neg_scen))
    counts_pos[:, 0] = np.maximum(counts_pos[:, 0], 1)
    counts_neg[:, 0] = np.maximum(counts_neg[:, 0], 1)
    auroc, aupr = curves.auroc_aupr(counts_pos, counts_neg)
    for b in range(5):
        weights = np.empty(400)
        weights[positive] = counts_pos[b][scenario[positive]]
        weights[~positive] = counts_neg[b][scenario[~positive]]
        assert auroc[b] == pytest.approx(roc_auc_score(positive, values, sample_weight=weights),
                                         abs=1e-12)
        assert aupr[b] == pytest.approx(
            average_precision_score(positive, values, sample_weight=weights), abs=1e-12)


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


def test_location_matched_negatives_are_the_expert_frames_of_the_positives_location() -> None:
    """Expert drives in two locations, abnormal ones on FMTC only: the matched view keeps the
    FMTC expert frames as negatives; its AUROC is scikit-learn's on exactly those frames."""
    table = scores_table()
    rng = np.random.default_rng(3)
    urban = pl.DataFrame([{"scenario": f"u{index}", "frame": frame + 1, "is_expert": True,
                           **category_membership("urban/any/expert"),
                           "score_1f": round(rng.normal(-1.0, 0.5), 1)}
                          for index in range(3) for frame in range(40)])
    table = pl.concat([table.with_columns(partition_key=pl.lit("fmtc/any/expert")),
                       urban.with_columns(partition_key=pl.lit("urban/any/expert"))],
                      how="diagonal_relaxed")
    config = bootstrap.BootstrapConfig(resamples=100)
    every = bootstrap.bootstrap_cells(table, ["score_1f"], config, negatives="all")
    matched = bootstrap.bootstrap_cells(table, ["score_1f"], config, negatives="same_location")
    category = "straight_near_collision"
    cell_all = every.filter(pl.col("category") == category).row(0, named=True)
    cell = matched.filter(pl.col("category") == category).row(0, named=True)
    assert (cell_all["n_negative"], cell["n_negative"]) == (9 * 40, 6 * 40)
    assert (cell_all["n_negative_scenarios"], cell["n_negative_scenarios"]) == (9, 6)
    chosen = table.filter(pl.col(category) | (pl.col("is_expert")
                                              & pl.col("scenario").str.starts_with("s")))
    assert cell["auroc"] == pytest.approx(roc_auc_score(
        chosen[category].to_numpy(), chosen["score_1f"].to_numpy()), abs=1e-12)
    assert cell["auroc"] < cell_all["auroc"]  # the far-away urban negatives were easy
    with pytest.raises(ValueError, match="negatives 'nearby'"):
        bootstrap.bootstrap_cells(table, ["score_1f"], config, negatives="nearby")
