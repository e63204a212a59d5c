"""End to end on the real release: the published variant's chain up to the paper comparison,
materialized into a temporary Dagster instance (a subset of partitions, quick training)."""

from __future__ import annotations

import json

import polars as pl
from sklearn.metrics import average_precision_score, roc_auc_score

from r3_assets.definitions import build_definitions
from r3_assets.runtime.materialize import materialize
from r3_assets.settings import Settings

PARTITIONS = ["unknown/any/expert", "fmtc/straight/dangerous_lane_changing+near_collision",
              "fmtc/crossroad/unstable_driving"]


def test_published_chain_materializes_to_a_paper_comparison(tmp_path, release_archive,
                                                            paper_table3, dagster_instance):
    settings = Settings(data_root=str(tmp_path / "data"), raw_folder=str(tmp_path / "raw"),
                        preset="tiny", seed=0, release_path=str(release_archive),
                        training="quick", paper_table_path=str(paper_table3))
    defs = build_definitions(settings)
    lines: list[str] = []
    assert materialize(defs, dagster_instance, selection="*release/paper_comparison",
                       partitions=PARTITIONS, echo=lines.append), "\n".join(lines)

    root = tmp_path / "data/release"
    table = pl.read_parquet(root / "published_metric_table.parquet")
    assert set(table["protocol"]) == {"published"}
    assert table.select("score", "frames").rows() == [
        (s, n) for s in ("mdn_epistemic", "mdn_aleatoric", "mdn_pi_entropy",
                         "vae_reconstruction") for n in (1, 5)]
    # a stored cell equals scikit-learn's on the stored scores of its own window length
    scores = pl.read_parquet(root / "published_scores.parquet")
    category = "crossroad_unstable_driving"
    rows = scores.filter((pl.col("frames") == 5) & (pl.col("is_expert") | pl.col(category)))
    labels, values = rows[category].cast(int).to_numpy(), rows["mdn_epistemic"].to_numpy()
    stored = table.filter((pl.col("score") == "mdn_epistemic") & (pl.col("frames") == 5))
    assert abs(stored[f"{category}_auroc"][0] - roc_auc_score(labels, values)) < 1e-12
    assert abs(stored[f"{category}_aupr"][0] - average_precision_score(labels, values)) < 1e-12

    comparison = pl.read_csv(root / "paper_comparison.csv")
    assert comparison.height == 64
    paper = json.loads(paper_table3.read_text())
    first = paper["rows"][0]                                  # epistemic, 1 frame
    assert paper["columns"][2] == "straight/near_collision"
    cell = comparison.filter((pl.col("score") == "mdn_epistemic") & (pl.col("frames") == 1)
                             & (pl.col("category") == "straight_near_collision"))
    assert cell["paper_auroc"][0] == first["auroc"][2]
    assert abs(cell["d_auroc"][0] - (cell["auroc"][0] - first["auroc"][2])) < 1e-12
    # categories without frames in these partitions have no value (straight unstable driving)
    assert comparison.filter(pl.col("category") == "straight_unstable_driving")["auroc"] \
        .is_null().all()
    assert "Mean |dAUROC|" in (root / "paper_comparison.md").read_text()
    assert (root / "paper_comparison.png").read_bytes()[:4] == b"\x89PNG"
