"""End to end on the real release: import, features, models, scores and metric table,
materialized into a temporary Dagster instance (a subset of partitions, quick training)."""

from __future__ import annotations

import polars as pl
from sklearn.metrics import roc_auc_score

from r3_assets.definitions import build_definitions
from r3_assets.runtime.materialize import materialize
from r3_assets.settings import Settings
from r3_ops.core.categories import CATEGORY_NAMES
from storage.layout import DataRoot
from storage.parquet import scan_table

PARTITIONS = ["highway/any/expert", "fmtc/straight/dangerous_lane_changing+near_collision",
              "fmtc/crossroad/unstable_driving"]
"""Three drives on the highway (six held-out blocks, so the declared detector's validation half
has expert frames) and two abnormal keys (20 and 28 scenarios)."""


def test_release_chain_materializes_to_a_metric_table(tmp_path, release_archive,
                                                      dagster_instance):
    settings = Settings(data_root=str(tmp_path / "data"), raw_folder=str(tmp_path / "raw"),
                        preset="tiny", seed=0, release_path=str(release_archive),
                        training="quick")
    defs = build_definitions(settings)
    lines: list[str] = []
    assert materialize(defs, dagster_instance, selection="release/*", partitions=PARTITIONS,
                       echo=lines.append), "\n".join(lines)
    progress = [line for line in lines if line.startswith("[")]
    assert len(progress) == len(PARTITIONS) + 1  # a progress line per partition, then the fan-in
    # the release's crossroad unstable-driving scenarios list no tracked object: its non_empty
    # check warns (severity WARN for tables that may be empty) and says so at the end
    assert lines[len(progress):] == [
        "fmtc/crossroad/unstable_driving: check release/tracks:non_empty warned"]

    ego = scan_table(DataRoot(str(tmp_path / "data")), "release", "ego_states")
    frames = ego.group_by("hazards").agg(pl.len()).collect()
    assert dict(frames.iter_rows()) == {"expert": 9000, "dangerous_lane_changing+near_collision": 860,
                                        "unstable_driving": 1380}

    table = pl.read_parquet(tmp_path / "data/release/metric_table.parquet")
    assert set(table["protocol"]) == {"blocked", "paper"}
    csv = pl.read_csv(tmp_path / "data/release/metric_table.csv")
    assert csv.height == table.height
    assert (tmp_path / "data/release/roc_blocked.png").read_bytes()[:4] == b"\x89PNG"

    # the stored AUROC equals scikit-learn's on the stored scores
    scores = pl.read_parquet(tmp_path / "data/release/scores.parquet")
    chosen = scores.filter(pl.col("protocol") == "blocked")
    category = "straight_near_collision"
    rows = chosen.filter(pl.col("is_expert") | pl.col(category))
    column = "mdn_epistemic_5f"
    rows = rows.filter(pl.col(column).is_not_null())
    expected = roc_auc_score(rows[category].cast(int).to_numpy(), rows[column].to_numpy())
    stored = table.filter((pl.col("protocol") == "blocked") & (pl.col("score") == "mdn_epistemic")
                          & (pl.col("frames") == 5))
    assert abs(stored[f"{category}_auroc"][0] - expected) < 1e-12
    assert all(f"{c}_auroc" in table.columns for c in CATEGORY_NAMES)

    # the intervals' point estimates are the metric table's; the subset's expert drives are on
    # the highway, so the location-matched view has no negatives for the FMTC positives
    intervals = pl.read_parquet(tmp_path / "data/release/metric_intervals.parquet")
    cells = intervals.filter((pl.col("protocol") == "blocked") & (pl.col("category") == category)
                             & (pl.col("score_column") == column))
    every = cells.filter(pl.col("negatives") == "all").row(0, named=True)
    assert abs(every["auroc"] - expected) < 1e-12
    assert every["auroc_low"] <= every["auroc"] <= every["auroc_high"]
    assert every["aupr_base_rate"] == rows[category].mean()
    matched = cells.filter(pl.col("negatives") == "same_location").row(0, named=True)
    assert matched["n_negative"] == 0 and matched["auroc"] is None
    assert "held-out expert frames of the positives' location only" in \
        (tmp_path / "data/release/metric_intervals_blocked.md").read_text()

    # the declared detector: chosen on the validation half, its test cells named per category
    report = pl.read_parquet(tmp_path / "data/release/declared_detector.parquet")
    assert report["category"].to_list() == list(CATEGORY_NAMES)
    assert report["detector"].n_unique() == 1
    present = report.filter(pl.col("auroc").is_not_null())
    assert set(present["category"]) == {"straight_dangerous_lane_changing",
                                        "straight_near_collision", "crossroad_unstable_driving"}
    assert (present["auroc_low"] <= present["auroc"]).all()
    assert (report["target"] >= report["paper_best"]).all()
    text = (tmp_path / "data/release/declared_detector.md").read_text()
    assert f"`{report['detector'][0]}`" in text
