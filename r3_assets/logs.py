"""The MCAP chain: ``logs/point_clouds``, ``logs/ego_states``, ``logs/ground_truth`` from raw
logs, then detection and tracking."""


from collections.abc import Iterator
from dataclasses import dataclass

import dagster as dg
import polars as pl
import pyarrow as pa

from r3_assets.metadata import describe, image, markdown_table
from r3_assets.partitions import categories
from r3_assets.resources import RawLogs
from r3_assets.versions import code_version, parameters
from r3_ops import detect, detection_quality, ingest, track, tracking_quality
from r3_ops.schemas import EGO_STATES, GROUND_TRUTH
from r3_ops.tables import sum_by
from r3_ops.detect import DetectionConfig
from r3_ops.detection_quality import QualityConfig as DetectionQualityConfig
from r3_ops.ingest import IngestConfig
from r3_ops.track import TrackingConfig
from r3_ops.tracking_quality import NoiseConfig
from r3_ops.tracking_quality import QualityConfig as TrackingQualityConfig
from storage.parquet import TableStream


@dataclass(frozen=True)
class LogStages:
    """The configs of the logs chain's stages (each stage's parameters live in its r3_ops config;
    a changed value changes that asset's code version and nothing upstream)."""

    ingest: IngestConfig = IngestConfig()
    detection: DetectionConfig = detect.DEFAULT
    detection_quality: DetectionQualityConfig = DetectionQualityConfig()
    tracking: TrackingConfig = track.DEFAULT
    tracking_quality: TrackingQualityConfig = TrackingQualityConfig()
    tracking_noise: NoiseConfig = NoiseConfig()


FRAMES_PER_CHUNK = 100
"""Frames of points held in memory at once by the per-frame stages."""


def _point_chunks(point_clouds: pl.LazyFrame, scenarios: list[str]) -> Iterator[pl.DataFrame]:
    """The partition's points a scenario and ``FRAMES_PER_CHUNK`` frames at a time (row-group
    pruning on ``scenario`` and ``frame`` keeps each read to its own frames)."""
    for scenario in scenarios:
        mine = point_clouds.filter(pl.col("scenario") == scenario)
        last = mine.select(pl.col("frame").max()).collect().item()
        for first in range(1, (last or 0) + 1, FRAMES_PER_CHUNK):
            yield mine.filter(pl.col("frame").is_between(first, first + FRAMES_PER_CHUNK - 1)) \
                .drop(["location", "road_type", "hazards"]).collect()


def _scenarios(ego_states: pl.LazyFrame) -> list[str]:
    return sorted(ego_states.select(pl.col("scenario").unique()).collect()["scenario"].to_list())


def build_logs_assets(stages: LogStages = LogStages()) -> list[dg.AssetsDefinition]:
    """The logs chain's assets from raw logs to tracking quality."""

    @dg.multi_asset(
        outs={
            "point_clouds": dg.AssetOut(key=["logs", "point_clouds"], code_version=code_version(stages.ingest),
                                        kinds={"parquet"}, description="One row per LiDAR point in "
                                        "base_link (SPEC section 3 frames), hive partitioned."),
            "ego_states": dg.AssetOut(key=["logs", "ego_states"], code_version=code_version(stages.ingest),
                                      kinds={"parquet"}, description="Ego state, lanes and decision "
                                      "per frame."),
            "ground_truth": dg.AssetOut(key=["logs", "ground_truth"], code_version=code_version(stages.ingest),
                                        kinds={"parquet"}, description="Simulator ground-truth "
                                        "vehicles per frame (empty for real logs)."),
        },
        partitions_def=categories, group_name="logs", deps=["raw_logs"], pool="heavy",
    )
    def logs_ingest(context: dg.AssetExecutionContext, raw: RawLogs):
        """Frame assembly of every log in the partition, streamed to Parquet frame by frame."""
        logs = raw.logs_for(context.partition_key)
        opened = [ingest.open_log(log.path, stages.ingest) for log in logs]
        stats: list[dict] = []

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

        yield dg.Output(TableStream(frames(), tuple(log.scenario for log in opened), totals),
                        output_name="point_clouds")
        ego = pa.concat_tables([log.ego_states for log in opened]) if opened \
            else EGO_STATES.empty_table()
        truth = pa.concat_tables([log.ground_truth for log in opened]) if opened \
            else GROUND_TRUTH.empty_table()
        incomplete = int((~pa.compute.fill_null(ego.column("complete"), False).to_numpy(
            zero_copy_only=False)).sum()) if ego.num_rows else 0
        names = tuple(log.scenario for log in opened)
        yield dg.Output(TableStream([ego], names), output_name="ego_states",
                        metadata=describe(ego, incomplete_frames=dg.MetadataValue.int(incomplete)))
        yield dg.Output(TableStream([truth], names), output_name="ground_truth",
                        metadata=describe(truth))



    @dg.asset(key=["logs", "object_lists"], partitions_def=categories, group_name="logs",
              code_version=code_version(stages.detection), kinds={"parquet"}, pool="heavy",
              ins={"point_clouds": dg.AssetIn(["logs", "point_clouds"]),
                   "ego_states": dg.AssetIn(["logs", "ego_states"])},
              description="Detected vehicles per frame: ground removal, voxel Euclidean clustering, "
                          "GJK hull merge, box fitting (SPEC section 5).")
    def logs_object_lists(context: dg.AssetExecutionContext, point_clouds: pl.LazyFrame,
                          ego_states: pl.LazyFrame) -> dg.Output:
        scenarios = _scenarios(ego_states)
        counts = {"frames": 0, "objects": 0}

        def chunks() -> Iterator[pa.Table]:
            for points in _point_chunks(point_clouds, scenarios):
                objects = detect.detect(points, stages.detection)
                counts["frames"] += points["frame"].n_unique()
                counts["objects"] += objects.num_rows
                yield objects
            context.log.info(f"{context.partition_key}: {counts['objects']} objects in "
                             f"{counts['frames']} frames")

        def summary() -> dict:
            return {"detected_objects": dg.MetadataValue.int(counts["objects"]),
                    "frames_with_points": dg.MetadataValue.int(counts["frames"]),
                    "parameters": dg.MetadataValue.json(parameters(stages.detection))}

        return dg.Output(TableStream(chunks(), tuple(scenarios), summary))


    @dg.asset(key=["logs", "detection_quality"], partitions_def=categories, group_name="logs",
              code_version=code_version(stages.detection_quality), kinds={"parquet"},
              ins={"object_lists": dg.AssetIn(["logs", "object_lists"]),
                   "ground_truth": dg.AssetIn(["logs", "ground_truth"]),
                   "point_clouds": dg.AssetIn(["logs", "point_clouds"]),
                   "ego_states": dg.AssetIn(["logs", "ego_states"])},
              description="Detections against ground truth: precision, recall, heading and size "
                          "error per range bin (IoU >= 0.5 and centre distance <= 1 m matchings).")
    def logs_detection_quality(context: dg.AssetExecutionContext, object_lists: pl.LazyFrame,
                               ground_truth: pl.LazyFrame, point_clouds: pl.LazyFrame,
                               ego_states: pl.LazyFrame) -> dg.Output:
        scenarios = _scenarios(ego_states)
        objects = object_lists.drop(["location", "road_type", "hazards"]).collect()
        truth = ground_truth.drop(["location", "road_type", "hazards"]).collect()
        parts = []
        for points in _point_chunks(point_clouds, scenarios):
            scenario = points["scenario"][0]
            frames = points["frame"].unique()
            in_chunk = (pl.col("scenario") == scenario) & pl.col("frame").is_in(frames.implode())
            parts.append(detection_quality.detection_counts(
                objects.filter(in_chunk), truth.filter(in_chunk), points,
                stages.detection_quality).with_columns(scenario=pl.lit(scenario)))
        if not parts:
            raise ValueError(f"logs/detection_quality {context.partition_key}: "
                             f"no frames with points")
        additive = detection_quality.COUNT_COLUMNS
        counts = sum_by(pl.concat(parts), ["scenario", "matching", "range_bin"], additive) \
            .sort(["scenario", "matching", "range_bin"])
        summary = detection_quality.summarize_quality(
            sum_by(counts, ["matching", "range_bin"], additive).sort(["matching", "range_bin"]))
        png = None
        first = next(_point_chunks(point_clouds, scenarios[:1]), None)
        if first is not None:
            frame = int(first["frame"].min()) + min(20, first["frame"].n_unique() - 1)
            pick = pl.col("frame") == frame
            png = detection_quality.bev_png(first.filter(pick),
                                            objects.filter((pl.col("scenario") == scenarios[0]) & pick),
                                            truth.filter((pl.col("scenario") == scenarios[0]) & pick))
        meta = {"quality": dg.MetadataValue.md(markdown_table(summary, max_rows=50)),
                "parameters": dg.MetadataValue.json(parameters(stages.detection_quality))}
        if png is not None:
            meta["bird_eye_view"] = image(png, f"{scenarios[0]} frame {frame}")
        return dg.Output(counts.with_columns(partition_key=pl.lit(context.partition_key)),
                         metadata=meta)


    @dg.asset(key=["logs", "tracks"], partitions_def=categories, group_name="logs",
              code_version=code_version(stages.tracking), kinds={"parquet"},
              ins={"object_lists": dg.AssetIn(["logs", "object_lists"]),
                   "ego_states": dg.AssetIn(["logs", "ego_states"])},
              description="Tracked vehicles per frame (EKF, greedy cost-ordered matching), in the "
                          "release's object fields.")
    def logs_tracks(context: dg.AssetExecutionContext, object_lists: pl.LazyFrame,
                    ego_states: pl.LazyFrame) -> dg.Output:
        ego = ego_states.drop(["location", "road_type", "hazards"]).collect()
        objects = object_lists.drop(["location", "road_type", "hazards"]).collect()
        tracks = track.run(objects, ego, stages.tracking)
        scenarios = tuple(sorted(ego["scenario"].unique().to_list()))
        return dg.Output(TableStream([tracks], scenarios), metadata=describe(
            tracks, tracks=dg.MetadataValue.int(
                pl.from_arrow(tracks).select(pl.struct("scenario", "id").n_unique()).item()
                if tracks.num_rows else 0),
            parameters=dg.MetadataValue.json(parameters(stages.tracking))))


    @dg.asset(key=["logs", "tracking_quality"], partitions_def=categories, group_name="logs",
              code_version=code_version(stages.tracking_quality, stages.tracking_noise, stages.tracking),
              kinds={"parquet"},
              ins={"tracks": dg.AssetIn(["logs", "tracks"]),
                   "ground_truth": dg.AssetIn(["logs", "ground_truth"]),
                   "ego_states": dg.AssetIn(["logs", "ego_states"])},
              description="MOTA, MOTP, IDF1, ID switches, fragmentations and motion RMSE against "
                          "ground truth (vehicles within 30 m), for the tracks of the detector and, "
                          "to separate tracking from detection error, for the tracker run on noisy "
                          "ground-truth boxes.")
    def logs_tracking_quality(context: dg.AssetExecutionContext, tracks: pl.LazyFrame,
                              ground_truth: pl.LazyFrame, ego_states: pl.LazyFrame) -> dg.Output:
        truth = ground_truth.drop(["location", "road_type", "hazards"]).collect()
        ego = ego_states.drop(["location", "road_type", "hazards"]).collect()
        detected = tracking_quality.tracking_quality(
            tracks.drop(["location", "road_type", "hazards"]).collect(), truth, stages.tracking_quality)
        noisy_tracks = track.run(tracking_quality.noisy_detections(truth, stages.tracking_noise, seed=0),
                                 ego, stages.tracking)
        noisy = tracking_quality.tracking_quality(noisy_tracks, truth, stages.tracking_quality)
        rows = pl.concat([detected.with_columns(input=pl.lit("detections")),
                          noisy.with_columns(input=pl.lit("noisy_ground_truth"))],
                         how="diagonal_relaxed").sort(["scenario", "input"])
        overall = tracking_quality.summarize_quality(rows, by=["input"])
        return dg.Output(rows.with_columns(partition_key=pl.lit(context.partition_key)), metadata={
            "quality": dg.MetadataValue.md(markdown_table(overall, max_rows=20)),
            "per_scenario": dg.MetadataValue.md(markdown_table(rows, max_rows=30)),
            "parameters": dg.MetadataValue.json(parameters(stages.tracking_quality))})

    @dg.asset(key=["logs", "perception_quality"], group_name="logs", kinds={"parquet"},
              code_version="1",
              ins={"detection_quality_rows": dg.AssetIn(["logs", "detection_quality"]),
                   "tracking_quality_rows": dg.AssetIn(["logs", "tracking_quality"])},
              description="Detection and tracking quality over every partition, and per "
                          "partition, in one table each (the figures the targets refer to).")
    def logs_perception_quality(detection_quality_rows: pl.LazyFrame,
                                tracking_quality_rows: pl.LazyFrame) -> dg.Output:
        detections = detection_quality_rows.collect()
        tracking = tracking_quality_rows.collect()
        additive = detection_quality.COUNT_COLUMNS
        overall = detection_quality.summarize_quality(
            sum_by(detections, ["matching", "range_bin"], additive).sort(["matching", "range_bin"]))
        per_partition = detection_quality.summarize_quality(
            sum_by(detections.filter(pl.col("range_bin") != "30-50"),
                   ["partition_key", "matching"], additive).sort(["partition_key", "matching"])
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
            "tracking_per_partition": dg.MetadataValue.md(
                markdown_table(track_partition, max_rows=50)),
        })

    return [logs_ingest, logs_object_lists, logs_detection_quality, logs_tracks,
            logs_tracking_quality, logs_perception_quality]
