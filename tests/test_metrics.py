"""Metric table (REFERENCE §8): values equal scikit-learn's, best per column marked, ROC image."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest
from sklearn.metrics import average_precision_score, roc_auc_score

from r3_ops.learning import metrics
from r3_ops.learning import plots
from r3_ops.core.categories import CATEGORY_NAMES, category_membership

KEYS = ("fmtc/any/expert", "fmtc/straight/unstable_driving+failing_lane_keeping",
        "fmtc/straight/dangerous_lane_changing+dangerous_overtaking+near_collision",
        "fmtc/crossroad/unstable_driving", "fmtc/crossroad/failing_lane_keeping",
        "fmtc/crossroad/near_collision", "fmtc/straight/near_collision")


def synthetic_scores(seed: int = 0, n_per_key: int = 60) -> pl.DataFrame:
    """A scores table: frames of several partition keys, scores shifted by their abnormality."""
    rng = np.random.default_rng(seed)
    rows = []
    for key_index, key in enumerate(KEYS):
        membership = category_membership(key)
        for frame in range(n_per_key):
            rows.append({"scenario": f"scenario_{key_index}", "frame": frame + 1, "partition_key": key,
                         "is_expert": key.endswith("/expert"), **membership})
    table = pl.DataFrame(rows)
    abnormal = ~table["is_expert"].to_numpy()
    shift = np.array([KEYS.index(k) for k in table["partition_key"]]) / len(KEYS)
    return table.with_columns(
        pl.Series("mdn_epistemic_1f", rng.normal(size=len(table)) + abnormal * shift),
        pl.Series("mdn_epistemic_5f", rng.normal(size=len(table)) + 2 * abnormal * shift),
        pl.Series("knn_distance_1f", rng.normal(size=len(table)) - abnormal * shift),
        pl.Series("fusion_5f", rng.uniform(size=len(table))),
    )


def test_auroc_and_aupr_equal_scikit_learn_recomputed_on_stored_scores(tmp_path: Path) -> None:
    path = tmp_path / "scores.parquet"
    synthetic_scores().write_parquet(path)
    stored = pl.read_parquet(path)
    table = metrics.metric_table(stored)
    assert table["score"].to_list() == ["mdn_epistemic", "mdn_epistemic", "knn_distance", "fusion"]
    assert table["frames"].to_list() == [1, 5, 1, 5]
    expert = stored["is_expert"].to_numpy()
    for row in table.iter_rows(named=True):
        values = stored[f"{row['score']}_{row['frames']}f"].to_numpy()
        for category in (*CATEGORY_NAMES, "all_abnormal"):
            positive = ~expert if category == "all_abnormal" else stored[category].to_numpy()
            keep = positive | expert
            assert row[f"{category}_auroc"] == pytest.approx(
                roc_auc_score(positive[keep], values[keep]), abs=1e-12)
            assert row[f"{category}_aupr"] == pytest.approx(
                average_precision_score(positive[keep], values[keep]), abs=1e-12)
    assert (table["n_expert"] == int(expert.sum())).all()


def test_frames_of_other_categories_are_not_counted_as_negatives() -> None:
    scores = synthetic_scores()
    # a score that is high only on crossroad near collisions and low on everything else
    target = scores["crossroad_near_collision"].to_numpy()
    expert = scores["is_expert"].to_numpy()
    scores = scores.with_columns(pl.Series("oracle_1f", np.where(target, 1.0, np.where(expert, 0.5, -1.0))))
    row = metrics.metric_table(scores).filter(pl.col("score") == "oracle").row(0, named=True)
    assert row["crossroad_near_collision_auroc"] == 1.0
    assert row["crossroad_near_collision_aupr"] == pytest.approx(1.0)
    # other abnormal frames score below experts: AUROC 0 for their categories
    assert row["straight_unstable_driving_auroc"] == 0.0


def test_a_separable_score_gives_auroc_one_and_its_negation_zero() -> None:
    scores = synthetic_scores()
    abnormal = ~scores["is_expert"].to_numpy()
    rng = np.random.default_rng(4)
    separable = np.where(abnormal, 10.0, 0.0) + rng.uniform(size=len(abnormal))
    scores = scores.with_columns(pl.Series("separable_1f", separable), pl.Series("reversed_1f", -separable))
    table = metrics.metric_table(scores)
    good = table.filter(pl.col("score") == "separable").row(0, named=True)
    bad = table.filter(pl.col("score") == "reversed").row(0, named=True)
    for category in (*CATEGORY_NAMES, "all_abnormal"):
        assert good[f"{category}_auroc"] == pytest.approx(1.0)
        assert good[f"{category}_aupr"] == pytest.approx(1.0)
        assert bad[f"{category}_auroc"] == pytest.approx(0.0)


def test_a_category_without_frames_gets_nulls() -> None:
    scores = synthetic_scores().filter(~pl.col("crossroad_failing_lane_keeping"))
    table = metrics.metric_table(scores)
    assert table["crossroad_failing_lane_keeping_auroc"].null_count() == table.height
    assert table["crossroad_near_collision_auroc"].null_count() == 0
    assert "-" in metrics.format_table(table, "markdown")


def test_markdown_marks_the_best_value_of_every_column_in_bold() -> None:
    table = metrics.metric_table(synthetic_scores())
    text = metrics.format_table(table, "markdown")
    lines = [line for line in text.splitlines() if line.startswith("| ")]
    header, body = lines[0], lines[1:]
    assert header.split(" | ")[2] == "straight: unstable driving"
    assert len(body) == table.height
    for position, category in enumerate(metrics.METRIC_COLUMNS):
        cells = [line.strip("| ").split(" | ")[2 + position] for line in body]
        for metric, part in (("auroc", 0), ("aupr", 1)):
            values = table[f"{category}_{metric}"].to_numpy()
            marked = [cell.split(" / ")[part].startswith("**") for cell in cells]
            assert marked[int(np.argmax(values))], (category, metric)
            assert sum(marked) == int((values >= values.max() - 5e-4).sum())
            best_text = cells[int(np.argmax(values))].split(" / ")[part]
            assert best_text == f"**{values.max():.3f}**"


def test_terminal_table_is_aligned_and_stars_the_best_per_column() -> None:
    table = metrics.metric_table(synthetic_scores())
    text = metrics.format_table(table, "terminal")
    lines = text.splitlines()
    rows = lines[4:4 + table.height]
    assert lines[2].split()[:2] == ["score", "frames"]
    # every row's cells start at the same columns: the " / " separators line up
    separators = [[i for i in range(len(r)) if r.startswith(" / ", i)] for r in rows]
    assert all(s == separators[0] for s in separators) and len(separators[0]) == len(metrics.METRIC_COLUMNS)
    best = int(np.argmax(table["all_abnormal_auroc"].to_numpy()))
    last_cell = rows[best][separators[best][-1] - 6:separators[best][-1]]
    assert last_cell.endswith("*")
    assert "".join(rows).count("*") == sum(int(m.sum()) for m in metrics.best_marks(table).values())
    with pytest.raises(ValueError, match="style"):
        metrics.format_table(table, "html")


def test_roc_png_is_a_png_image() -> None:
    png = plots.roc_png(synthetic_scores())
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(png) > 50_000


def test_missing_label_columns_are_named_in_the_error() -> None:
    with pytest.raises(ValueError, match="straight_near_collision"):
        metrics.metric_table(synthetic_scores().drop("straight_near_collision"))
    with pytest.raises(ValueError, match="no score columns"):
        metrics.metric_table(synthetic_scores().select("is_expert", *CATEGORY_NAMES))
