"""The ``published`` variant in the release chain (issue 14): the authors' experiment code
re-implemented (:mod:`r3_ops.learning.published`), beside the project's own definitions.

``<source>/published_features`` (partitioned, the authors' feature rules), ``published_models``,
``published_scores``, ``published_metric_table`` (protocol ``published``, the same layout as
``metric_table``), ``paper_comparison`` (Table III of the paper, cell by cell) and
``declared_detector`` (one detector chosen on a validation half of the blocked protocol's
held-out frames, reported on the other half against the paper's best per column).

The variant's code (torch, matplotlib) is imported in the asset bodies; the definitions need only
its configs (:mod:`r3_ops.config.learning`).
"""


import json
from pathlib import Path

import dagster as dg
import polars as pl

from r3_assets.assets.learning_chain import build_features_asset
from r3_assets.metadata import describe, image, markdown_table
from r3_assets.resources import Dataset
from r3_assets.stages import Stages
from r3_assets.versions import code_version, parameters
from r3_ops.config.learning import PUBLISHED_FEATURES, PublishedConfig
from r3_ops.learning import metrics


def build_published_assets(source: str, stages: Stages, paper_table_path: str) -> list:
    """The published variant's assets for one source (``release``), and the declared
    detector reported against the paper."""
    return [*_learning_assets(source, stages.published),
            *_report_assets(source, stages.published, paper_table_path),
            _declared_asset(source, stages, paper_table_path)]


def _paper_table(paper_table_path: str) -> dict:
    path = Path(paper_table_path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: the paper's Table III (paper_table3.json) is "
                                f"missing; set R3_PAPER_TABLE")
    return json.loads(path.read_text())


def _learning_assets(source: str, config: PublishedConfig) -> list:
    """``<source>/published_features``, ``published_models``, ``published_scores``."""

    published_features = build_features_asset(
        source, "published_features", PUBLISHED_FEATURES,
        "Features as the authors' loader reads them: objects in list order, zero dummies, raw "
        "headings.")

    @dg.asset(key=[source, "published_models"], group_name=source,
              io_manager_key="artefact_io_manager", code_version=code_version(config),
              kinds={"pytorch"}, pool="heavy",
              ins={"published_features": dg.AssetIn([source, "published_features"])},
              description="The authors' MDN and VAE (1 and 5 frames), trained their way "
                          "(split, normalisation, optimiser, schedule, clipping).")
    def published_models(context: dg.AssetExecutionContext,
                         published_features: pl.LazyFrame) -> dg.Output:
        from r3_ops.learning import published

        table = published_features.collect()
        trained = published.train_published(table, config, progress=context.log.info)
        seconds = pl.DataFrame([{"model": name, "seconds": round(t, 2)}
                                for name, t in trained.training_seconds.items()])
        return dg.Output(trained.to_bytes(), metadata={
            "training_seconds": dg.MetadataValue.md(markdown_table(seconds, max_rows=20)),
            "parameters": dg.MetadataValue.json(parameters(config)),
        })

    @dg.asset(key=[source, "published_scores"], group_name=source, kinds={"parquet"},
              code_version=code_version(config, PUBLISHED_FEATURES),
              ins={"published_models": dg.AssetIn([source, "published_models"]),
                   "published_features": dg.AssetIn([source, "published_features"])},
              description="The authors' scores of their test windows (held-out expert, every "
                          "abnormal window), per window length.")
    def published_scores(published_models: bytes,
                         published_features: pl.LazyFrame) -> dg.Output:
        from r3_ops.learning import published

        table = published_features.collect()
        result = published.score_published(published.PublishedModels.from_bytes(published_models),
                                           table)
        return dg.Output(result, metadata=describe(result))

    return [published_features, published_models, published_scores]


def _report_assets(source: str, config: PublishedConfig, paper_table_path: str) -> list:
    """``<source>/published_metric_table`` and ``<source>/paper_comparison``."""

    @dg.asset(key=[source, "published_metric_table"], group_name=source, kinds={"parquet"},
              code_version="1", ins={"published_scores": dg.AssetIn([source, "published_scores"])},
              description="AUROC / AUPR of the published variant (protocol 'published'), the "
                          "metric table's layout; also CSV, Markdown and ROC PNG.")
    def published_metric_table(published_scores: pl.LazyFrame, dataset: Dataset) -> dg.Output:
        from r3_ops.learning import plots, published

        scores = published_scores.collect()
        table = published.published_metric_table(scores)
        markdown = metrics.format_table(table, style="markdown")
        dataset.write_result(source, "metric_table_published.md", markdown)
        roc = plots.roc_png(scores.filter(pl.col("frames") == 5).drop("frames").rename(
            {name: f"{name}_5f" for name in published.SCORE_NAMES}))
        dataset.write_result(source, "roc_published_5f.png", roc)
        combined = table.with_columns(protocol=pl.lit("published"))
        csv = dataset.write_result(source, "metric_table_published.csv", combined.write_csv())
        return dg.Output(combined, metadata={
            "metric_table_published": dg.MetadataValue.md(markdown),
            "roc_published_5f": image(roc, "ROC curves (published variant, five frames)"),
            "csv": dg.MetadataValue.path(csv)})

    @dg.asset(key=[source, "paper_comparison"], group_name=source, kinds={"parquet"},
              code_version="1",
              ins={"published_metric_table": dg.AssetIn([source, "published_metric_table"])},
              description="The paper's Table III against the published variant, cell by cell: "
                          "paper, ours, difference; mean and max |dAUROC| and |dAUPR|.")
    def paper_comparison(context: dg.AssetExecutionContext, published_metric_table: pl.LazyFrame,
                         dataset: Dataset) -> dg.Output:
        from r3_ops.learning import paper_report, published

        paper = _paper_table(paper_table_path)
        table = published_metric_table.collect().drop("protocol")
        comparison = published.paper_comparison(table, paper)
        summary = published.comparison_summary(comparison)
        title = f"Published variant (seed {config.seed}) against the paper's Table III"
        markdown = paper_report.comparison_markdown(comparison, summary, title=f"## {title}")
        png = paper_report.comparison_png(comparison, title)
        dataset.write_result(source, "paper_comparison.md", markdown)
        csv = dataset.write_result(source, "paper_comparison.csv", comparison.write_csv())
        dataset.write_result(source, "paper_comparison.png", png)
        context.log.info(f"paper comparison: {summary}")
        return dg.Output(comparison, metadata={
            "comparison": dg.MetadataValue.md(markdown),
            "picture": image(png, title),
            "csv": dg.MetadataValue.path(csv),
            **{key: dg.MetadataValue.float(float(value)) for key, value in summary.items()}})

    return [published_metric_table, paper_comparison]


def _declared_asset(source: str, stages: Stages, paper_table_path: str) -> dg.AssetsDefinition:
    """``<source>/declared_detector``: one detector chosen on the validation half, reported on
    the test half (:mod:`r3_ops.learning.declared`)."""
    config = stages.declared

    @dg.asset(key=[source, "declared_detector"], group_name=source, kinds={"parquet"},
              code_version=code_version(config, stages.intervals),
              ins={"scores": dg.AssetIn([source, "scores"]),
                   "features": dg.AssetIn([source, "features"]),
                   "published_metric_table": dg.AssetIn([source, "published_metric_table"])},
              description="One declared detector (issue 14, part 3): the blocked protocol's "
                          "held-out frames cut into validation and test halves (expert blocks "
                          "and abnormal scenarios disjoint, per partition key); a score or a "
                          "rank fusion of two or three, averaged over a trailing 0-4 s, "
                          "chosen on validation alone, reported on test "
                          "with scenario-level bootstrap intervals against the paper's best per "
                          "column.")
    def declared_detector(context: dg.AssetExecutionContext, scores: pl.LazyFrame,
                          features: pl.LazyFrame, published_metric_table: pl.LazyFrame,
                          dataset: Dataset) -> dg.Output:
        from r3_ops.learning import declared

        held_out = (scores.filter(pl.col("protocol") == config.protocol).drop("protocol")
                    .join(features.select("scenario", "frame", "block"),
                          on=["scenario", "frame"], how="left").collect())
        halves = declared.validation_halves(held_out, config)
        validation = held_out.filter(pl.Series(halves == "validation"))
        test = held_out.filter(pl.Series(halves == "test"))
        choice = declared.choose_detector(validation, config)
        targets = declared.column_targets(_paper_table(paper_table_path),
                                          published_metric_table.collect())
        report = declared.declared_report(test, choice, targets, stages.intervals)
        summary = declared.split_summary(held_out, halves)
        markdown = declared.report_markdown(report, choice, summary, config.protocol)
        png = declared.report_png(report, f"Declared detector {choice.name}: test half, "
                                          f"{config.protocol} protocol")
        dataset.write_result(source, "declared_detector.md", markdown)
        csv = dataset.write_result(source, "declared_detector.csv", report.write_csv())
        dataset.write_result(source, "declared_detector.png", png)
        context.log.info(f"declared detector: {choice.name}")
        return dg.Output(report, metadata={
            "detector": dg.MetadataValue.text(choice.name),
            "beaten": dg.MetadataValue.int(int(report["beaten"].fill_null(False).sum())),
            "report": dg.MetadataValue.md(markdown),
            "picture": image(png, "declared detector against the targets"),
            "validation_ranking": dg.MetadataValue.md(markdown_table(choice.ranking, max_rows=20)),
            "csv": dg.MetadataValue.path(csv)})

    return declared_detector
