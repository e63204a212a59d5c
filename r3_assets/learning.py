"""Features, models, scores and metric tables: one factory, built for both sources
(``release`` and ``logs``), so the two chains are the same code side by side."""

import dataclasses
import io
import multiprocessing
import os
import zipfile
from concurrent.futures import ProcessPoolExecutor

import dagster as dg
import polars as pl

from r3_assets.metadata import describe, image, markdown_table
from r3_assets.partitions import categories
from r3_assets.resources import Dataset
from r3_assets.versions import code_version, parameters
from r3_ops import features, metrics, models, plots, scores
from r3_ops.schemas import HIVE_COLUMNS

PROTOCOLS: tuple[str, ...] = ("blocked", "paper")
FEATURES = features.FeatureConfig()

QUICK_TRAINING = models.TrainingConfig(epochs=3, late_epoch=2, ensemble_size=2,
                                       isolation_forest_estimators=50)
"""A few epochs: for tests and quick looks (``R3_TRAINING=quick``)."""


def training_config(preset: str) -> models.TrainingConfig:
    """``full``: SPEC section 7 (100 epochs); ``quick``: :data:`QUICK_TRAINING`."""
    return QUICK_TRAINING if preset == "quick" else models.TrainingConfig()


def pack_models(sets: dict[str, models.ModelSet]) -> bytes:
    """Model sets per protocol in one zip artefact (``<protocol>.bin`` members)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
        for protocol, model_set in sets.items():
            archive.writestr(f"{protocol}.bin", model_set.to_bytes())
    return buffer.getvalue()


def unpack_models(payload: bytes) -> dict[str, models.ModelSet]:
    with zipfile.ZipFile(io.BytesIO(payload)) as archive:
        return {name.removesuffix(".bin"): models.ModelSet.from_bytes(archive.read(name))
                for name in archive.namelist()}


def _train_protocol(features_ipc: bytes, protocol: str,
                    training: models.TrainingConfig) -> bytes:
    """One protocol's models, in a worker process (one torch thread per process)."""
    table = pl.read_ipc(io.BytesIO(features_ipc))
    return models.train_models(table, protocol, training).to_bytes()


def train_protocols(table: pl.DataFrame, training: models.TrainingConfig,
                    log=print) -> dict[str, models.ModelSet]:
    """Both protocols' models, trained side by side on up to one core each (the protocols are
    independent; results equal sequential training with one torch thread). One after another
    on one core, or inside a daemonic process (a Celery worker's pool process may not start
    children; a worker slot is one core anyway)."""
    workers = min(len(PROTOCOLS), os.cpu_count() or 1)
    single = dataclasses.replace(training, threads=1)
    if workers < 2 or multiprocessing.current_process().daemon:
        return {p: models.train_models(table, p, single, progress=log) for p in PROTOCOLS}
    buffer = io.BytesIO()
    table.write_ipc(buffer)
    payload = buffer.getvalue()
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = {p: pool.submit(_train_protocol, payload, p, single) for p in PROTOCOLS}
        sets = {}
        for protocol, future in futures.items():
            sets[protocol] = models.ModelSet.from_bytes(future.result())
            log(f"{protocol}: trained in {sum(sets[protocol].training_seconds.values()):.0f} s")
    return sets


def _drop_hive(frame: pl.DataFrame) -> pl.DataFrame:
    return frame.drop([c for c in HIVE_COLUMNS if c in frame.columns and c != "scenario"])


def build_learning_assets(source: str, training: models.TrainingConfig) -> list:
    """``<source>/features`` (partitioned), ``<source>/models``, ``<source>/scores`` and
    ``<source>/metric_table`` (over all partitions)."""

    @dg.asset(key=[source, "features"], partitions_def=categories, group_name=source,
              code_version=code_version(FEATURES), kinds={"parquet"},
              ins={"ego_states": dg.AssetIn([source, "ego_states"]),
                   "tracks": dg.AssetIn([source, "tracks"])},
              description="33-d state and 2-d action per frame (SPEC section 6), category "
                          "labels and the splits of both protocols.")
    def features_asset(context: dg.AssetExecutionContext, ego_states: pl.LazyFrame,
                       tracks: pl.LazyFrame) -> dg.Output:
        ego = _drop_hive(ego_states.collect())
        objects = _drop_hive(tracks.collect())
        keys = {name: context.partition_key for name in ego["scenario"].unique().to_list()}
        table = features.build_features(ego, objects, keys, FEATURES)
        return dg.Output(table, metadata=describe(
            table, parameters=dg.MetadataValue.json(parameters(FEATURES))))

    @dg.asset(key=[source, "models"], group_name=source, io_manager_key="artefact_io_manager",
              code_version=code_version(training), kinds={"pytorch"}, pool="heavy",
              ins={"features": dg.AssetIn([source, "features"])},
              description="MDN and VAE (1 and 5 frames), a five-MDN ensemble and classical "
                          "detectors, trained on expert training frames, per protocol.")
    def models_asset(context: dg.AssetExecutionContext, features: pl.LazyFrame) -> dg.Output:
        table = _drop_hive(features.collect())
        sets = train_protocols(table, training, log=context.log.info)
        seconds = pl.DataFrame([{"protocol": p, "model": name, "seconds": round(t, 2)}
                                for p, s in sets.items()
                                for name, t in s.training_seconds.items()])
        return dg.Output(pack_models(sets), metadata={
            "training_seconds": dg.MetadataValue.md(markdown_table(seconds, max_rows=100)),
            "total_training_seconds": dg.MetadataValue.float(float(seconds["seconds"].sum())),
            "training_curves": image(plots.training_curves_png(sets["blocked"]),
                                     "training curves (blocked protocol)"),
            "parameters": dg.MetadataValue.json(parameters(training)),
        })

    @dg.asset(key=[source, "scores"], group_name=source, kinds={"parquet"},
              code_version=code_version(training, FEATURES),
              ins={"models": dg.AssetIn([source, "models"]),
                   "features": dg.AssetIn([source, "features"])},
              description="Anomaly scores of every test frame, per protocol.")
    def scores_asset(models: bytes, features: pl.LazyFrame) -> dg.Output:
        table = _drop_hive(features.collect())
        sets = unpack_models(models)
        frames = [scores.score_frames(sets[p], table, p).with_columns(protocol=pl.lit(p))
                  for p in PROTOCOLS]
        result = pl.concat(frames, how="diagonal_relaxed")
        return dg.Output(result, metadata=describe(result))

    @dg.asset(key=[source, "metric_table"], group_name=source, kinds={"parquet"},
              code_version="1", ins={"scores": dg.AssetIn([source, "scores"])},
              description="AUROC / AUPR of every score against every abnormal category "
                          "(SPEC section 8), per protocol; also CSV, Markdown and ROC PNG.")
    def metric_table_asset(scores: pl.LazyFrame, dataset: Dataset) -> dg.Output:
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

    return [features_asset, models_asset, scores_asset, metric_table_asset]
