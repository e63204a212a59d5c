"""Asset checks on every table: schema, non-empty, finite values, value ranges, and frame counts
against the source's summaries. Each is its own check so a failure shows by name in the UI."""

from collections.abc import Callable, Mapping

import warnings

import dagster as dg
import polars as pl
import pyarrow as pa

from r3_assets.partitions import categories
from r3_assets.resources import RawLogs, ReleaseSource

warnings.filterwarnings("ignore", message="Specifying a partitions_def on an AssetCheckSpec")


def table_checks(key: list[str], schema: pa.Schema | None,
                 value_ranges: Mapping[str, tuple[float, float]] | None = None,
                 must_have_rows: bool = True,
                 partitioned: bool = True) -> list[dg.AssetChecksDefinition]:
    """Checks for one table asset: ``schema`` (columns and types), ``non_empty``, ``finite``
    (no NaN/inf in float columns) and ``value_ranges`` (column -> (low, high), inclusive)."""
    asset_key = dg.AssetKey(key)
    partitions_def = categories if partitioned else None
    checks = []

    if schema is not None:
        @dg.asset_check(asset=asset_key, name="schema", partitions_def=partitions_def,
                        description="Columns and types equal the declared table schema.")
        def schema_check(table: pl.LazyFrame) -> dg.AssetCheckResult:
            actual = table.collect_schema()
            expected = pl.from_arrow(schema.empty_table()).schema
            problems = [f"{name}: missing" for name in expected if name not in actual]
            problems += [f"{name}: {actual[name]} instead of {dtype}"
                         for name, dtype in expected.items()
                         if name in actual and actual[name] != dtype]
            return dg.AssetCheckResult(passed=not problems,
                                       metadata={"problems": "\n".join(problems) or "none"})
        checks.append(schema_check)

    @dg.asset_check(asset=asset_key, name="non_empty", partitions_def=partitions_def,
                    description="The table has rows (a warning only where empty is possible).")
    def non_empty(table: pl.LazyFrame) -> dg.AssetCheckResult:
        rows = table.select(pl.len()).collect().item()
        return dg.AssetCheckResult(
            passed=rows > 0, metadata={"rows": rows},
            severity=dg.AssetCheckSeverity.ERROR if must_have_rows else dg.AssetCheckSeverity.WARN)
    checks.append(non_empty)

    @dg.asset_check(asset=asset_key, name="finite", partitions_def=partitions_def,
                    description="No NaN or infinite value in any float column.")
    def finite(table: pl.LazyFrame) -> dg.AssetCheckResult:
        floats = [n for n, t in table.collect_schema().items() if t.is_float()]
        if not floats:
            return dg.AssetCheckResult(passed=True, metadata={"columns": 0})
        bad = table.select([(~pl.col(c).is_finite()).sum().alias(c) for c in floats]).collect()
        counts = {c: int(bad[c][0] or 0) for c in floats}
        offenders = {c: n for c, n in counts.items() if n}
        return dg.AssetCheckResult(passed=not offenders,
                                   metadata={"non_finite": dg.MetadataValue.json(offenders)})
    checks.append(finite)

    if value_ranges:
        @dg.asset_check(asset=asset_key, name="value_ranges", partitions_def=partitions_def,
                        description="Physical ranges: " + ", ".join(
                            f"{low} <= {c} <= {high}" for c, (low, high) in value_ranges.items()))
        def ranges(table: pl.LazyFrame) -> dg.AssetCheckResult:
            out = table.select([((pl.col(c) < low) | (pl.col(c) > high)).sum().alias(c)
                                for c, (low, high) in value_ranges.items()]).collect()
            offenders = {c: int(out[c][0] or 0) for c in value_ranges if out[c][0]}
            return dg.AssetCheckResult(passed=not offenders,
                                       metadata={"out_of_range": dg.MetadataValue.json(offenders)})
        checks.append(ranges)
    return checks


def frame_count_check(key: list[str],
                      expected: Callable[[dg.AssetCheckExecutionContext], int],
                      resource_key: str) -> dg.AssetChecksDefinition:
    """Frames in the table equal the frames the source's summaries declare."""

    @dg.asset_check(asset=dg.AssetKey(key), name="frame_count", partitions_def=categories,
                    required_resource_keys={resource_key},
                    description="Frames equal the sum of n_frames of the partition's summaries.")
    def frame_count(context: dg.AssetCheckExecutionContext,
                    table: pl.LazyFrame) -> dg.AssetCheckResult:
        frames = table.select(pl.len()).collect().item()
        wanted = expected(context)
        return dg.AssetCheckResult(passed=frames == wanted,
                                   metadata={"frames": frames, "summary_frames": wanted})
    return frame_count


def _log_frames(context: dg.AssetCheckExecutionContext) -> int:
    raw: RawLogs = context.resources.raw
    return sum(log.n_frames for log in raw.logs_for(context.partition_key))


def _release_frames(context: dg.AssetCheckExecutionContext) -> int:
    source: ReleaseSource = context.resources.release_source
    return sum(s.n_frames for s in source.open().scenarios()
               if s.partition_key == context.partition_key)


def ingest_checks() -> list[dg.AssetChecksDefinition]:
    """Checks of the ingest tables of both chains."""
    from r3_ops.schemas import EGO_STATES, GROUND_TRUTH, POINT_CLOUDS, TRACKS

    ego_ranges = {"speed_mps": (-60.0, 60.0), "yaw_rate_rps": (-3.0, 3.0),
                  "accel_lon_mps2": (-30.0, 30.0), "latitude_deg": (-90.0, 90.0),
                  "longitude_deg": (-180.0, 180.0)}
    object_ranges = {"v": (-60.0, 60.0), "l": (0.0, 30.0), "w": (0.0, 10.0)}
    return [
        *table_checks(["logs", "point_clouds"], POINT_CLOUDS,
                      {"x": (-110.0, 110.0), "y": (-110.0, 110.0), "z": (-20.0, 20.0)}),
        *table_checks(["logs", "ego_states"], EGO_STATES, ego_ranges),
        *table_checks(["logs", "ground_truth"], GROUND_TRUTH, object_ranges,
                      must_have_rows=False),
        *table_checks(["release", "ego_states"], EGO_STATES, ego_ranges),
        *table_checks(["release", "tracks"], TRACKS, object_ranges, must_have_rows=False),
        frame_count_check(["logs", "ego_states"], _log_frames, "raw"),
        frame_count_check(["release", "ego_states"], _release_frames, "release_source"),
    ]


def rows_match_check(key: list[str], upstream: list[str], name: str,
                     description: str) -> dg.AssetChecksDefinition:
    """Frames (distinct scenario, frame) of a table equal those of its upstream table."""

    @dg.asset_check(asset=dg.AssetKey(key), name=name, partitions_def=categories,
                    additional_ins={"upstream": dg.AssetIn(upstream)}, description=description)
    def rows_match(table: pl.LazyFrame, upstream: pl.LazyFrame) -> dg.AssetCheckResult:
        mine = table.select(pl.struct("scenario", "frame").n_unique()).collect().item()
        theirs = upstream.select(pl.struct("scenario", "frame").n_unique()).collect().item()
        return dg.AssetCheckResult(passed=mine == theirs,
                                   metadata={"frames": mine, "upstream_frames": theirs})
    return rows_match


def learning_checks(source: str) -> list[dg.AssetChecksDefinition]:
    """Checks of features, models and metric tables of one source."""
    from r3_assets.learning import unpack_models

    @dg.asset_check(asset=dg.AssetKey([source, "models"]), name="training_loss_decreased",
                    description="Every network's last-epoch training loss is below its first.")
    def training_loss_decreased(models: bytes) -> dg.AssetCheckResult:
        curves = {f"{protocol}/{name}": curve for protocol, model_set in
                  unpack_models(models).items()
                  for name, curve in model_set.training_curves.items() if len(curve) > 1}
        worse = sorted(name for name, curve in curves.items() if not curve[-1] < curve[0])
        return dg.AssetCheckResult(passed=bool(curves) and not worse, metadata={
            "networks": len(curves), "not_decreased": ", ".join(worse) or "none"})

    @dg.asset_check(asset=dg.AssetKey([source, "metric_table"]), name="auroc_above_chance",
                    description="The MDN's 1-frame epistemic score separates all abnormal test "
                                "frames from expert test frames better than chance (AUROC > 0.5) "
                                "in every protocol.")
    def auroc_above_chance(metric_table: pl.LazyFrame) -> dg.AssetCheckResult:
        rows = metric_table.filter((pl.col("score") == "mdn_epistemic") & (pl.col("frames") == 1)) \
            .select("protocol", "all_abnormal_auroc").collect()
        values = dict(rows.iter_rows())
        return dg.AssetCheckResult(passed=bool(values) and all(v > 0.5 for v in values.values()),
                                   metadata={"auroc": dg.MetadataValue.json(values)})

    return [
        *table_checks([source, "features"], None),
        rows_match_check([source, "features"], [source, "ego_states"], "frames_match_ego_states",
                         "One feature row per ego-state frame."),
        training_loss_decreased,
        auroc_above_chance,
        *table_checks([source, "scores"], None, partitioned=False),
    ]


def perception_checks() -> list[dg.AssetChecksDefinition]:
    """Checks of the logs chain's object lists and tracks."""
    from r3_ops.schemas import OBJECT_LISTS, TRACKS

    return [
        *table_checks(["logs", "object_lists"], OBJECT_LISTS,
                      {"length": (0.0, 30.0), "width": (0.0, 10.0)}, must_have_rows=False),
        *table_checks(["logs", "tracks"], TRACKS, {"v": (-60.0, 60.0)}, must_have_rows=False),
        rows_match_check(["logs", "point_clouds"], ["logs", "ego_states"],
                         "frames_match_ego_states", "Every frame of ego states has points."),
    ]
