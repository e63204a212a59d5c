"""Features, models, scores and metric tables: one factory, built for both sources
(``release`` and ``logs``), so the two chains are the same code side by side.

Models, scores and plots (torch, scikit-learn, matplotlib) are imported in the asset bodies, so
loading the definitions does not (docs/ARCHITECTURE.md, Start-up).
"""

from dataclasses import replace

import dagster as dg
import polars as pl

from r3_assets.metadata import describe, image, markdown_table
from r3_assets.partitions import categories
from r3_assets.resources import Dataset
from r3_assets.stages import Stages
from r3_assets.versions import code_version, parameters
from r3_ops.config.learning import FeatureConfig
from r3_ops.config.learning import BootstrapConfig
from r3_ops.learning import features
from r3_ops.learning import metrics
from r3_ops.learning import nuisance
from r3_ops.learning.uncertainty import SCORE_NAMES

PROTOCOLS = features.PROTOCOLS

LEAKAGE_LOCATION = "fmtc"
"""The location where both classes were driven (every R3 abnormal scenario is FMTC)."""

LEAKAGE_ROW = nuisance.LEAKAGE_ROW


def build_features_asset(source: str, name: str, config: FeatureConfig,
                         description: str) -> dg.AssetsDefinition:
    """``<source>/<name>``: features of one partition's ego states and tracks with ``config``."""

    @dg.asset(key=[source, name], partitions_def=categories, group_name=source,
              code_version=code_version(config), kinds={"parquet"},
              ins={"ego_states": dg.AssetIn([source, "ego_states"]),
                   "tracks": dg.AssetIn([source, "tracks"])},
              description=description)
    def features_asset(context: dg.AssetExecutionContext, ego_states: pl.LazyFrame,
                       tracks: pl.LazyFrame) -> dg.Output:
        ego = ego_states.collect()
        keys = {scenario: context.partition_key for scenario in ego["scenario"].unique().to_list()}
        table = features.build_features(ego, tracks.collect(), keys, config)
        return dg.Output(table, metadata=describe(
            table, parameters=dg.MetadataValue.json(parameters(config))))

    return features_asset


def features_config(source: str, stages: Stages) -> features.FeatureConfig:
    """The feature stage of ``source``: the logs chain's features leave out its own tracker's
    warm-up frames at the start of every scenario (:func:`~r3_ops.learning.features.tracker_warmup`,
    the same for both classes); the release's frames come tracked and are kept whole."""
    if source != "logs":
        return stages.features
    return replace(stages.features,
                   warmup_frames=features.tracker_warmup(stages.tracking.min_hits_to_report))


def build_learning_assets(source: str, stages: Stages) -> list:
    """``<source>/features`` (partitioned), ``<source>/models``, ``<source>/scores`` and
    ``<source>/metric_table`` (over all partitions)."""
    training = stages.training

    features_asset = build_features_asset(
        source, "features", features_config(source, stages),
        "33-d state and 2-d action per frame (REFERENCE §6), category labels and the splits of "
        "both protocols.")

    @dg.asset(key=[source, "models"], group_name=source, io_manager_key="artefact_io_manager",
              code_version=code_version(training), kinds={"pytorch"}, pool="heavy",
              ins={"features": dg.AssetIn([source, "features"])},
              description="MDN and VAE (1 and 5 frames), a five-MDN ensemble and classical "
                          "detectors, trained on expert training frames, per protocol.")
    def models_asset(context: dg.AssetExecutionContext, features: pl.LazyFrame,
                     dataset: Dataset) -> dg.Output:
        from r3_ops.learning import models, plots

        table = features.collect()
        sets = models.train_protocols(table, training, log=context.log.info)
        seconds = pl.DataFrame([{"protocol": p, "model": name, "seconds": round(t, 2)}
                                for p, s in sets.items()
                                for name, t in s.training_seconds.items()])
        curves = plots.training_curves_png(sets["blocked"])
        dataset.write_result(source, "training_curves_blocked.png", curves)
        return dg.Output(models.pack_model_sets(sets), metadata={
            "training_seconds": dg.MetadataValue.md(markdown_table(seconds, max_rows=100)),
            "total_training_seconds": dg.MetadataValue.float(float(seconds["seconds"].sum())),
            "training_curves": image(curves, "training curves (blocked protocol)"),
            "parameters": dg.MetadataValue.json(parameters(training)),
        })

    @dg.asset(key=[source, "scores"], group_name=source, kinds={"parquet"},
              code_version=code_version(training, features_config(source, stages),
                                        extra="scores:" + ",".join(SCORE_NAMES)),
              ins={"models": dg.AssetIn([source, "models"]),
                   "features": dg.AssetIn([source, "features"])},
              description="Anomaly scores of every test frame, per protocol.")
    def scores_asset(models: bytes, features: pl.LazyFrame) -> dg.Output:
        from r3_ops.learning import scores
        from r3_ops.learning.models import unpack_model_sets

        table = features.collect()
        sets = unpack_model_sets(models)
        frames = [scores.score_frames(sets[p], table, p).with_columns(protocol=pl.lit(p))
                  for p in PROTOCOLS]
        result = pl.concat(frames, how="diagonal_relaxed")
        return dg.Output(result, metadata=describe(result))

    @dg.asset(key=[source, "metric_table"], group_name=source, kinds={"parquet"},
              code_version="1", ins={"scores": dg.AssetIn([source, "scores"])},
              description="AUROC / AUPR of every score against every abnormal category "
                          "(REFERENCE §8), per protocol; also CSV, Markdown and ROC PNG.")
    def metric_table_asset(scores: pl.LazyFrame, dataset: Dataset) -> dg.Output:
        from r3_ops.learning import plots

        table = scores.collect()
        tables = []
        meta: dict = {}
        for protocol in PROTOCOLS:
            chosen = table.filter(pl.col("protocol") == protocol).drop("protocol")
            result = metrics.metric_table(chosen)
            tables.append(result.with_columns(protocol=pl.lit(protocol)))
            markdown = metrics.format_table(result, style="markdown")
            dataset.write_result(source, f"metric_table_{protocol}.md", markdown)
            png = plots.roc_png(chosen)
            dataset.write_result(source, f"roc_{protocol}.png", png)
            meta[f"metric_table_{protocol}"] = dg.MetadataValue.md(markdown)
            meta[f"roc_{protocol}"] = image(png, f"ROC curves ({protocol} protocol)")
        combined = pl.concat(tables, how="diagonal_relaxed")
        csv = dataset.write_result(source, "metric_table.csv", combined.write_csv())
        meta["csv"] = dg.MetadataValue.path(csv)
        return dg.Output(combined, metadata=meta)

    return [features_asset, models_asset, scores_asset, metric_table_asset,
            metric_intervals_asset(source, stages.intervals), nuisance_leakage_asset(source)]


NEGATIVE_VIEWS = {"all": "every held-out expert frame",
                  "same_location": "held-out expert frames of the positives' location only"}


def metric_intervals_asset(source: str, config: BootstrapConfig) -> dg.AssetsDefinition:
    """``<source>/metric_intervals``: every metric-table cell with its scenario-level bootstrap
    interval, the AUPR base rate and the inverted flag, per protocol, with all expert negatives
    and with the location-matched ones."""

    @dg.asset(key=[source, "metric_intervals"], group_name=source, kinds={"parquet"},
              code_version=code_version(config, extra="views:" + ",".join(NEGATIVE_VIEWS)),
              ins={"scores": dg.AssetIn([source, "scores"])},
              description="The metric table's cells with 95 % scenario-level bootstrap "
                          "intervals, AUPR base rates and inverted scores, per protocol; with "
                          "all expert negatives and location-matched ones (issue 14, part 2).")
    def metric_intervals(scores: pl.LazyFrame, dataset: Dataset) -> dg.Output:
        from r3_ops.learning import bootstrap

        table = scores.collect()
        cells, meta = [], {}
        for protocol in PROTOCOLS:
            chosen = table.filter(pl.col("protocol") == protocol).drop("protocol")
            text = [f"# Metric table with intervals: {source}, {protocol} protocol", ""]
            for view, words in NEGATIVE_VIEWS.items():
                result = bootstrap.bootstrap_cells(chosen, metrics.score_column_names(chosen),
                                                   config, negatives=view)
                cells.append(result.with_columns(protocol=pl.lit(protocol),
                                                 negatives=pl.lit(view)))
                text += [f"## Negatives: {words}", "", bootstrap.format_cells(result)]
            markdown = "\n".join(text)
            dataset.write_result(source, f"metric_intervals_{protocol}.md", markdown)
            meta[f"metric_intervals_{protocol}"] = dg.MetadataValue.md(markdown)
        combined = pl.concat(cells)
        meta["inverted_cells"] = dg.MetadataValue.int(int(combined["inverted"].sum()))
        meta["csv"] = dg.MetadataValue.path(
            dataset.write_result(source, "metric_intervals.csv", combined.write_csv()))
        return dg.Output(combined, metadata=meta)

    return metric_intervals


def nuisance_leakage_asset(source: str) -> dg.AssetsDefinition:
    """``<source>/nuisance_leakage``: the nuisance table and the leakage AUROC (FMTC frames)."""

    @dg.asset(key=[source, "nuisance_leakage"], group_name=source, kinds={"parquet"},
              code_version="2",
              ins={"features": dg.AssetIn([source, "features"]),
                   "ego_states": dg.AssetIn([source, "ego_states"]),
                   "tracks": dg.AssetIn([source, "tracks"])},
              description="Label leakage (issue 13): a classifier on nuisance features only "
                          "(object count, relative headings and speeds, tracker age, position in "
                          "the scenario, scenario length) separates FMTC expert from abnormal "
                          "frames with this AUROC (GroupKFold by scenario); and the nuisance "
                          "statistics per class.")
    def nuisance_leakage(features: pl.LazyFrame, ego_states: pl.LazyFrame, tracks: pl.LazyFrame,
                         dataset: Dataset) -> dg.Output:
        keys = features.select("scenario", "partition_key", "is_expert").unique().collect()
        keys = keys.filter(pl.col("partition_key").str.starts_with(f"{LEAKAGE_LOCATION}/"))
        chosen = keys["scenario"].to_list()
        is_expert = dict(zip(chosen, keys["is_expert"].to_list()))
        # the frames the features keep (after the tracker's warm-up), as the detectors see them
        kept = features.filter(pl.col("scenario").is_in(chosen)).select("scenario", "frame")
        ego = ego_states.join(kept, on=["scenario", "frame"], how="semi").collect()
        objects = tracks.filter(pl.col("scenario").is_in(chosen)).collect()
        table = nuisance.nuisance_features(ego, objects, is_expert)
        auroc = nuisance.leakage_auroc(table)
        summary = nuisance.nuisance_table({source: table})
        summary = pl.concat([summary, pl.DataFrame(
            {"statistic": [LEAKAGE_ROW], **{c: [round(auroc, 3)] for c in summary.columns[1:]}})])
        markdown = markdown_table(summary, max_rows=20)
        dataset.write_result(source, "nuisance_leakage.md", markdown)
        return dg.Output(summary, metadata={
            "leakage_auroc": dg.MetadataValue.float(auroc),
            "nuisance_table": dg.MetadataValue.md(markdown),
            "frames": dg.MetadataValue.int(len(table)),
            "scenarios": dg.MetadataValue.int(len(chosen))})

    return nuisance_leakage
