"""The MCAP chain: ``logs/point_clouds``, ``logs/ego_states``, ``logs/ground_truth`` from raw
logs, then detection, tracking and their quality against ground truth.

The stages (numba, mcap, shapely, motmetrics) are imported in the asset bodies, so loading the
definitions does not (docs/ARCHITECTURE.md, Start-up).
"""

import hashlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import dagster as dg
import polars as pl
import pyarrow as pa

from r3_assets.metadata import describe, image, markdown_table
from r3_assets.partitions import categories
from r3_assets.resources import Dataset, RawLogs
from r3_assets.stages import Stages
from r3_assets.versions import code_version, parameters
from r3_ops.config.perception import PROJECT_RIG_FILE, DetectionConfig
from r3_ops.core.schemas import EGO_STATES, GROUND_TRUTH
from storage.parquet import TableStream

if TYPE_CHECKING:
    from r3_ops.sources.catalogue import LogFile

FRAMES_PER_CHUNK = 100
"""Frames of points held in memory at once by the per-frame stages."""

DETECTION_COLUMNS: tuple[str, ...] = ("x", "y", "z", "capture_dt_us")
"""The POINT_CLOUDS columns detection reads (besides scenario and frame)."""


def _point_chunks(point_clouds: pl.LazyFrame, scenarios: list[str],
                  columns: tuple[str, ...] | None = None) -> Iterator[pl.DataFrame]:
    """The partition's points a scenario and ``FRAMES_PER_CHUNK`` frames at a time (row-group
    pruning on ``scenario`` and ``frame`` keeps each read to its own frames), only ``columns``
    when given (with ``scenario`` and ``frame``)."""
    if columns is not None:
        point_clouds = point_clouds.select("scenario", "frame", *columns)
    for scenario in scenarios:
        mine = point_clouds.filter(pl.col("scenario") == scenario)
        last = mine.select(pl.col("frame").max()).collect().item()
        for first in range(1, (last or 0) + 1, FRAMES_PER_CHUNK):
            yield mine.filter(pl.col("frame").is_between(first, first + FRAMES_PER_CHUNK - 1)) \
                .collect()


def _scenarios(ego_states: pl.LazyFrame) -> list[str]:
    return sorted(ego_states.select(pl.col("scenario").unique()).collect()["scenario"].to_list())


def _spec(table: str, stages: Stages, description: str) -> dg.AssetSpec:
    return dg.AssetSpec(key=["logs", table], code_version=code_version(stages.ingest),
                        kinds={"parquet"}, description=description, deps=["raw_logs"],
                        group_name="logs", partitions_def=categories)


def ingest_asset(stages: Stages) -> dg.AssetsDefinition:
    """``logs/point_clouds``, ``logs/ego_states``, ``logs/ground_truth``: one streaming pass per
    log, committed together."""

    @dg.multi_asset(
        specs=[_spec("point_clouds", stages, "One row per LiDAR point in base_link, one file "
                     "per scenario."),
               _spec("ego_states", stages, "Ego state, lanes and decision per frame."),
               _spec("ground_truth", stages, "Simulator ground-truth objects per frame (empty "
                     "for real logs).")],
        partitions_def=categories, pool="heavy",
    )
    def logs_ingest(context: dg.AssetExecutionContext, raw: RawLogs, dataset: Dataset):
        """Frame assembly of every log in the partition, streamed to Parquet frame by frame;
        the three tables are committed as one unit (no materialization before the commit)."""
        from r3_ops.sources import ingest

        opened = [ingest.open_log(log.path, stages.ingest)
                  for log in raw.logs_for(context.partition_key)]
        names = tuple(log.scenario for log in opened)
        stats: list[dict] = []
        tables: dict[str, pa.Table] = {}

        def frames() -> Iterator[pa.Table]:
            for number, log in enumerate(opened, start=1):
                yield from log.frames()
                stats.append({"scenario": log.scenario, **log.stats})
                context.log.info(f"[{number}/{len(opened)}] {log.scenario}: "
                                 f"{log.stats.get('frames', 0)} frames, "
                                 f"{log.stats.get('points', 0)} points")

        def totals() -> dict:
            summed = {k: sum(s.get(k, 0) for s in stats) for k in
                      ("frames", "points", "incomplete_frames", "dropped_nonfinite_points")}
            return {**{k: dg.MetadataValue.int(v) for k, v in summed.items()},
                    "scenarios": dg.MetadataValue.int(len(opened)),
                    "parameters": dg.MetadataValue.json(parameters(stages.ingest))}

        def after_frames(table: str, empty: pa.Schema) -> Iterator[pa.Table]:
            """The per-log table ``table``, known once the frames have streamed."""
            tables[table] = pa.concat_tables([getattr(log, table) for log in opened]) \
                if opened else empty.empty_table()
            yield tables[table]

        def ego_metadata() -> dict:
            ego = tables["ego_states"]
            incomplete = int((~pa.compute.fill_null(ego.column("complete"), False).to_numpy(
                zero_copy_only=False)).sum()) if ego.num_rows else 0
            return describe(ego, incomplete_frames=dg.MetadataValue.int(incomplete))

        yield from dataset.commit_partition("logs", context.partition_key, "ingest", {
            "point_clouds": TableStream(frames(), names, totals),
            "ego_states": TableStream(after_frames("ego_states", EGO_STATES), names,
                                      ego_metadata),
            "ground_truth": TableStream(after_frames("ground_truth", GROUND_TRUTH), names,
                                        lambda: describe(tables["ground_truth"]))})

    return logs_ingest


def log_detection_config(logs: Mapping[str, "LogFile"], scenario: str, base: DetectionConfig,
                         where: str, rig_file: str | Path = PROJECT_RIG_FILE
                         ) -> tuple[DetectionConfig, dict]:
    """``base`` for the rig of ``scenario``'s raw log in ``logs`` (scenario -> log, as
    :meth:`RawLogs.logs_for` lists a partition's; sensor poses from its ``/tf_static``, models
    and body from ``rig_file``, the recording car's: :func:`r3_ops.perception.rigs.log_rig`),
    and the rig's figures for the metadata. Raises ``ValueError`` naming ``where`` and the
    scenario when its raw log is missing."""
    from r3_ops.perception import detect, rigs
    from r3_ops.sources import ingest

    if scenario not in logs:
        raise ValueError(f"{where}: scenario {scenario!r} has no raw log (the detector takes "
                         f"its rig, the sensor poses, from the log's /tf_static)")
    rig = rigs.log_rig(ingest.read_extrinsics(logs[scenario].path), rig_file)
    return detect.rig_config(rig, base), {
        "log": str(logs[scenario].path), "rig": rig.name,
        "sensor_height_m": round(rig.sensor_height_m, 3),
        "sensors": {m.name: [round(v, 3) for v in m.position_m] for m in rig.sensors},
        "models": {m.name: m.model.name for m in rig.sensors}}


def object_lists_asset(stages: Stages, rig_file: str | Path) -> dg.AssetsDefinition:
    """``logs/object_lists``; its code version covers the detection stage and the content of
    the recording car's rig file (another car or an edited one reruns detection) and of the
    vehicle classifier's trees (retrained trees rerun it too)."""
    rig_digest = hashlib.sha256(Path(rig_file).read_bytes()).hexdigest()[:12]
    trees_digest = hashlib.sha256(stages.detection.vehicle.classifier_file.read_bytes()).hexdigest()[:12]

    @dg.asset(key=["logs", "object_lists"], partitions_def=categories, group_name="logs",
              code_version=code_version(stages.detection,
                                       extra=f"rig:{rig_digest} trees:{trees_digest}"),
              kinds={"parquet"}, pool="heavy",
              ins={"point_clouds": dg.AssetIn(["logs", "point_clouds"]),
                   "ego_states": dg.AssetIn(["logs", "ego_states"])},
              description="Detected vehicles per frame: ground removal, voxel Euclidean "
                          "clustering, GJK hull merge, box fitting; the rig (sensor heights, "
                          "beam layout, ego body) from each log's /tf_static.")
    def logs_object_lists(context: dg.AssetExecutionContext, point_clouds: pl.LazyFrame,
                          ego_states: pl.LazyFrame, raw: RawLogs) -> dg.Output:
        from r3_ops.perception import detect

        scenarios = _scenarios(ego_states)
        counts = {"frames": 0, "objects": 0}
        used_rigs: dict[str, dict] = {}
        logs = {log.scenario: log for log in raw.logs_for(context.partition_key)}
        where = f"logs/object_lists {context.partition_key} (raw logs in {raw.folder})"

        def chunks() -> Iterator[pa.Table]:
            for scenario in scenarios:
                config, used_rigs[scenario] = log_detection_config(
                    logs, scenario, stages.detection, where, raw.rig_file)
                for points in _point_chunks(point_clouds, [scenario], DETECTION_COLUMNS):
                    objects = detect.detect(points, config)
                    counts["frames"] += points["frame"].n_unique()
                    counts["objects"] += objects.num_rows
                    yield objects
            context.log.info(f"{context.partition_key}: {counts['objects']} objects in "
                             f"{counts['frames']} frames")

        def summary() -> dict:
            return {"detected_objects": dg.MetadataValue.int(counts["objects"]),
                    "frames_with_points": dg.MetadataValue.int(counts["frames"]),
                    "rigs": dg.MetadataValue.json(used_rigs),
                    "parameters": dg.MetadataValue.json(parameters(stages.detection))}

        return dg.Output(TableStream(chunks(), tuple(scenarios), summary))

    return logs_object_lists


def detection_quality_asset(stages: Stages) -> dg.AssetsDefinition:
    @dg.asset(key=["logs", "detection_quality"], partitions_def=categories, group_name="logs",
              code_version=code_version(stages.detection_quality), kinds={"parquet"},
              ins={"object_lists": dg.AssetIn(["logs", "object_lists"]),
                   "ground_truth": dg.AssetIn(["logs", "ground_truth"]),
                   "point_clouds": dg.AssetIn(["logs", "point_clouds"]),
                   "ego_states": dg.AssetIn(["logs", "ego_states"])},
              description="Detections against ground truth: precision, recall, heading and size "
                          "error per range bin (IoU >= 0.5 and centre distance <= 1 m matchings); "
                          "per object class, vehicles found and non-vehicles reported as vehicles.")
    def logs_detection_quality(context: dg.AssetExecutionContext, object_lists: pl.LazyFrame,
                               ground_truth: pl.LazyFrame, point_clouds: pl.LazyFrame,
                               ego_states: pl.LazyFrame) -> dg.Output:
        from r3_ops.perception import detection_quality

        scenarios = _scenarios(ego_states)
        objects, truth = object_lists.collect(), ground_truth.collect()
        counts = detection_quality.scenario_counts(
            objects, truth, _point_chunks(point_clouds, scenarios, ("x", "y", "z")),
            stages.detection_quality)
        summary = detection_quality.quality_by(counts, ["matching", "range_bin"])
        meta = {"quality": dg.MetadataValue.md(markdown_table(summary, max_rows=50)),
                "quality_by_class": dg.MetadataValue.md(markdown_table(
                    detection_quality.class_table(counts), max_rows=50)),
                "parameters": dg.MetadataValue.json(parameters(stages.detection_quality))}
        first = next(_point_chunks(point_clouds, scenarios[:1]), None)
        if first is not None:
            frame = detection_quality.preview_frame(first)
            meta["bird_eye_view"] = image(detection_quality.frame_bev_png(
                first, objects, truth, scenarios[0], frame), f"{scenarios[0]} frame {frame}")
        return dg.Output(counts.with_columns(partition_key=pl.lit(context.partition_key)),
                         metadata=meta)

    return logs_detection_quality


def tracks_asset(stages: Stages) -> dg.AssetsDefinition:
    @dg.asset(key=["logs", "tracks"], partitions_def=categories, group_name="logs",
              code_version=code_version(stages.tracking), kinds={"parquet"},
              ins={"object_lists": dg.AssetIn(["logs", "object_lists"]),
                   "ego_states": dg.AssetIn(["logs", "ego_states"])},
              description="Tracked vehicles per frame (EKF, greedy cost-ordered matching), in "
                          "the release's object fields.")
    def logs_tracks(object_lists: pl.LazyFrame, ego_states: pl.LazyFrame) -> dg.Output:
        from r3_ops.tracking import track

        ego = ego_states.collect()
        tracks = track.run(object_lists.collect(), ego, stages.tracking)
        scenarios = tuple(sorted(ego["scenario"].unique().to_list()))
        return dg.Output(TableStream([tracks], scenarios), metadata=describe(
            tracks, tracks=dg.MetadataValue.int(track.track_count(tracks)),
            parameters=dg.MetadataValue.json(parameters(stages.tracking))))

    return logs_tracks


def tracking_quality_asset(stages: Stages) -> dg.AssetsDefinition:
    @dg.asset(key=["logs", "tracking_quality"], partitions_def=categories, group_name="logs",
              code_version=code_version(stages.tracking_quality, stages.tracking_noise,
                                        stages.tracking),
              kinds={"parquet"},
              ins={"tracks": dg.AssetIn(["logs", "tracks"]),
                   "ground_truth": dg.AssetIn(["logs", "ground_truth"]),
                   "ego_states": dg.AssetIn(["logs", "ego_states"])},
              description="MOTA, MOTP, IDF1, ID switches, fragmentations and motion RMSE against "
                          "ground truth (vehicles within 30 m), for the tracks of the detector "
                          "and, to separate tracking from detection error, for the tracker run "
                          "on noisy ground-truth boxes.")
    def logs_tracking_quality(context: dg.AssetExecutionContext, tracks: pl.LazyFrame,
                              ground_truth: pl.LazyFrame, ego_states: pl.LazyFrame) -> dg.Output:
        from r3_ops.tracking import tracking_quality

        rows = tracking_quality.detector_and_reference_quality(
            tracks.collect(), ground_truth.collect(), ego_states.collect(), stages.tracking,
            stages.tracking_quality, stages.tracking_noise)
        overall = tracking_quality.summarize_quality(rows, by=["input"])
        return dg.Output(rows.with_columns(partition_key=pl.lit(context.partition_key)), metadata={
            "quality": dg.MetadataValue.md(markdown_table(overall, max_rows=20)),
            "per_scenario": dg.MetadataValue.md(markdown_table(rows, max_rows=30)),
            "parameters": dg.MetadataValue.json(parameters(stages.tracking_quality))})

    return logs_tracking_quality


@dg.asset(key=["logs", "perception_quality"], group_name="logs", kinds={"parquet"},
          code_version="1",
          ins={"detection_quality_rows": dg.AssetIn(["logs", "detection_quality"]),
               "tracking_quality_rows": dg.AssetIn(["logs", "tracking_quality"])},
          description="Detection and tracking quality over every partition, and per partition, "
                      "in one table each (the figures the targets refer to).")
def logs_perception_quality(detection_quality_rows: pl.LazyFrame,
                            tracking_quality_rows: pl.LazyFrame) -> dg.Output:
    from r3_ops.perception import detection_quality
    from r3_ops.tracking import tracking_quality

    detections = detection_quality_rows.collect()
    tracking = tracking_quality_rows.collect()
    overall = detection_quality.quality_by(detections, ["matching", "range_bin"])
    per_partition = detection_quality.quality_by(
        detections.filter(pl.col("range_bin") != "30-50"), ["partition_key", "matching"]
    ).with_columns(range_bin=pl.lit("0-30"))
    track_overall = tracking_quality.summarize_quality(tracking, by=["input"])
    track_partition = tracking_quality.summarize_quality(
        tracking.sort(["partition_key", "input"]), by=["partition_key", "input"])
    table = pl.concat([
        overall.with_columns(table=pl.lit("detection"), partition_key=pl.lit("all")),
        per_partition.with_columns(table=pl.lit("detection")),
    ], how="diagonal_relaxed")
    return dg.Output(table, metadata={
        "detection_overall": dg.MetadataValue.md(markdown_table(overall, max_rows=50)),
        "detection_per_partition_0_30m": dg.MetadataValue.md(
            markdown_table(per_partition, max_rows=50)),
        "tracking_overall": dg.MetadataValue.md(markdown_table(track_overall, max_rows=10)),
        "tracking_per_partition": dg.MetadataValue.md(markdown_table(track_partition, max_rows=50)),
    })


def build_logs_assets(stages: Stages, rig_file: str | Path) -> list[dg.AssetsDefinition]:
    """The logs chain's assets from raw logs to perception quality; ``rig_file``: the recording
    car's rig (sensor models and body; ``RawLogs.rig_file``)."""
    return [ingest_asset(stages), object_lists_asset(stages, rig_file),
            detection_quality_asset(stages),
            tracks_asset(stages), tracking_quality_asset(stages), logs_perception_quality]
