"""Asset checks on every table: schema, non-empty, finite values, value ranges, and frame counts
against the source's summaries or the upstream table. Each is its own named check, so a failure
shows by name in the UI; the checks of one table run together in one step (one process in the
multiprocess executor, one Celery task in the cluster), reading the table once."""

import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass

import dagster as dg
import polars as pl
import pyarrow as pa

from r3_assets.partitions import categories
from r3_assets.resources import RawLogs, ReleaseSource

warnings.filterwarnings("ignore", message="Specifying a partitions_def on an AssetCheckSpec")


@dataclass(frozen=True)
class FrameCount:
    """Frames of a table must equal what the source's summaries declare for the partition."""

    resource_key: str
    expected: Callable[[dg.AssetCheckExecutionContext], dict[str, int]]
    """scenario -> n_frames of the partition's summaries."""


COMPLETE = "complete"
"""The ego-state flag of a frame with every input present (r3_ops.core.schemas.EGO_STATES)."""


def _schema(table: pl.LazyFrame, schema: pa.Schema) -> dict:
    actual = table.collect_schema()
    expected = pl.from_arrow(schema.empty_table()).schema
    problems = [f"{name}: missing" for name in expected if name not in actual]
    problems += [f"{name}: {actual[name]} instead of {dtype}"
                 for name, dtype in expected.items() if name in actual and actual[name] != dtype]
    return {"passed": not problems, "metadata": {"problems": "\n".join(problems) or "none"}}


def _non_empty(table: pl.LazyFrame, must_have_rows: bool) -> dict:
    rows = table.select(pl.len()).collect().item()
    return {"passed": rows > 0, "metadata": {"rows": rows},
            "severity": dg.AssetCheckSeverity.ERROR if must_have_rows
            else dg.AssetCheckSeverity.WARN}


def _finite(table: pl.LazyFrame) -> dict:
    """No NaN/inf in a float column; in a table with a ``complete`` flag (ego states: an
    incomplete frame may lack INS values), none in a row flagged complete."""
    schema = table.collect_schema()
    floats = [n for n, t in schema.items() if t.is_float()]
    if not floats:
        return {"passed": True, "metadata": {"columns": 0}}
    if schema.get(COMPLETE) == pl.Boolean:
        table = table.filter(pl.col(COMPLETE))
    bad = table.select([(~pl.col(c).is_finite()).sum().alias(c) for c in floats]).collect()
    offenders = {c: int(bad[c][0]) for c in floats if bad[c][0]}
    return {"passed": not offenders, "metadata": {"non_finite": dg.MetadataValue.json(offenders)}}


def _frame_count(table: pl.LazyFrame, wanted: Mapping[str, int]) -> dict:
    """Rows (one per frame) per scenario equal the source's summary (``wanted``: scenario ->
    n_frames)."""
    counts = dict(table.group_by("scenario").agg(pl.len())
                  .collect().iter_rows())
    wrong = {name: {"frames": counts.get(name, 0), "summary_frames": n}
             for name, n in wanted.items() if counts.get(name, 0) != n}
    wrong |= {name: {"frames": n, "summary_frames": 0}
              for name, n in counts.items() if name not in wanted}
    return {"passed": not wrong, "metadata": {
        "frames": sum(counts.values()), "summary_frames": sum(wanted.values()),
        "wrong_scenarios": dg.MetadataValue.json(dict(sorted(wrong.items())))}}


def _value_ranges(table: pl.LazyFrame, ranges: Mapping[str, tuple[float, float]],
                  severity: dg.AssetCheckSeverity = dg.AssetCheckSeverity.ERROR) -> dict:
    out = table.select([((pl.col(c) < low) | (pl.col(c) > high)).sum().alias(c)
                        for c, (low, high) in ranges.items()]).collect()
    offenders = {c: int(out[c][0]) for c in ranges if out[c][0]}
    return {"passed": not offenders, "severity": severity,
            "metadata": {"out_of_range": dg.MetadataValue.json(offenders)}}


def _frames(table: pl.LazyFrame, skipped: int = 0) -> int:
    """Distinct (scenario, frame) of ``table``, less the first ``skipped`` frames of every
    scenario."""
    per_scenario = table.group_by("scenario").agg(
        pl.col("frame").n_unique().cast(pl.Int64).alias("n"))
    return per_scenario.select((pl.col("n") - skipped).clip(lower_bound=0).sum()).collect().item()


def table_checks(key: list[str], schema: pa.Schema | None = None,
                 value_ranges: Mapping[str, tuple[float, float]] | None = None,
                 must_have_rows: bool = True, partitioned: bool = True,
                 frame_count: FrameCount | None = None,
                 frames_match: tuple[list[str], str] | None = None,
                 skipped_frames: int = 0,
                 range_severity: dg.AssetCheckSeverity = dg.AssetCheckSeverity.ERROR
                 ) -> dg.AssetChecksDefinition:
    """The checks of one table asset, evaluated together in one step (the table is read once):
    ``schema`` (columns and types), ``non_empty`` (a warning only where ``must_have_rows`` is
    False), ``finite`` (no NaN/inf in float columns), ``value_ranges`` (column -> (low, high),
    inclusive; of severity ``range_severity``), ``frame_count`` (frames vs the source's summaries) and
    ``frames_match_<upstream>`` (distinct (scenario, frame) equal to the upstream table's, less
    the first ``skipped_frames`` of every scenario; ``frames_match = (upstream key,
    description)``)."""
    asset_key = dg.AssetKey(key)
    described: dict[str, str] = {}
    if schema is not None:
        described["schema"] = "Columns and types equal the declared table schema."
    described["non_empty"] = "The table has rows (a warning only where empty is possible)."
    described["finite"] = ("No NaN or infinite value in any float column (of a frame flagged "
                           "complete, where the table has that flag).")
    if value_ranges:
        described["value_ranges"] = "Physical ranges: " + ", ".join(
            f"{low} <= {c} <= {high}" for c, (low, high) in value_ranges.items())
    if frame_count is not None:
        described["frame_count"] = ("Every scenario's frames equal n_frames of its summary (a "
                                    "dropped frame fails).")
    ins = {"table": dg.AssetIn(asset_key)}
    match_name = None
    if frames_match is not None:
        upstream_key, description = frames_match
        match_name = f"frames_match_{upstream_key[-1]}"
        described[match_name] = description
        ins["upstream"] = dg.AssetIn(dg.AssetKey(upstream_key))
    # blocking: a result of severity ERROR that fails makes the step fail after every result is
    # recorded (Dagster's execute_step raises DagsterAssetCheckFailedError naming the checks),
    # so the run fails and its downstream does not run; a failed WARN result does not
    specs = [dg.AssetCheckSpec(name, asset=asset_key, description=description, blocking=True,
                               partitions_def=categories if partitioned else None,
                               additional_deps=[ins["upstream"].key] if name == match_name
                               else None)
             for name, description in described.items()]

    def evaluate(context: dg.AssetCheckExecutionContext, table: pl.LazyFrame,
                 upstream: pl.LazyFrame | None) -> Iterator[dg.AssetCheckResult]:
        results: dict[str, dict] = {}
        if schema is not None:
            results["schema"] = _schema(table, schema)
        results["non_empty"] = _non_empty(table, must_have_rows)
        results["finite"] = _finite(table)
        if value_ranges:
            results["value_ranges"] = _value_ranges(table, value_ranges, range_severity)
        if frame_count is not None:
            results["frame_count"] = _frame_count(table, frame_count.expected(context))
        if upstream is not None:
            mine, theirs = _frames(table), _frames(upstream, skipped_frames)
            results[match_name] = {"passed": mine == theirs,
                                   "metadata": {"frames": mine, "upstream_frames": theirs}}
        for name, result in results.items():
            yield dg.AssetCheckResult(asset_key=asset_key, check_name=name, **result)

    decorate = dg.multi_asset_check(
        name=f"{'__'.join(key)}__checks", specs=specs, ins=ins,
        required_resource_keys={frame_count.resource_key} if frame_count else None,
        description=f"Checks of {asset_key.to_user_string()}: {', '.join(described)}.")
    if frames_match is None:
        @decorate
        def checks(context: dg.AssetCheckExecutionContext, table: pl.LazyFrame):
            yield from evaluate(context, table, None)
    else:
        @decorate
        def checks(context: dg.AssetCheckExecutionContext, table: pl.LazyFrame,
                   upstream: pl.LazyFrame):
            yield from evaluate(context, table, upstream)
    return checks


def _log_frames(context: dg.AssetCheckExecutionContext) -> dict[str, int]:
    raw: RawLogs = context.resources.raw
    return {log.scenario: log.n_frames for log in raw.logs_for(context.partition_key)}


def _release_frames(context: dg.AssetCheckExecutionContext) -> dict[str, int]:
    source: ReleaseSource = context.resources.release_source
    return {s.name: s.n_frames for s in source.open().scenarios()
            if s.partition_key == context.partition_key}


def ingest_checks() -> list[dg.AssetChecksDefinition]:
    """Checks of the ingest tables of both chains."""
    from r3_ops.core.schemas import EGO_STATES, GROUND_TRUTH, POINT_CLOUDS, TRACKS

    ego_ranges = {"speed_mps": (-60.0, 60.0), "yaw_rate_rps": (-3.0, 3.0),
                  "accel_lon_mps2": (-30.0, 30.0), "latitude_deg": (-90.0, 90.0),
                  "longitude_deg": (-180.0, 180.0)}
    object_ranges = {"v": (-60.0, 60.0), "l": (0.0, 30.0), "w": (0.0, 10.0)}
    return [
        table_checks(["logs", "point_clouds"], POINT_CLOUDS,
                     {"x": (-110.0, 110.0), "y": (-110.0, 110.0), "z": (-20.0, 20.0)},
                     frames_match=(["logs", "ego_states"], "Every frame of ego states has points.")),
        table_checks(["logs", "ego_states"], EGO_STATES, ego_ranges,
                     frame_count=FrameCount("raw", _log_frames)),
        table_checks(["logs", "ground_truth"], GROUND_TRUTH, object_ranges, must_have_rows=False),
        # WARN: the release is real data as published (its expert_scenario_003 holds 7 frames
        # at 112 m/s, a GNSS glitch the paper's code reads too); reported, never blocking
        table_checks(["release", "ego_states"], EGO_STATES, ego_ranges,
                     frame_count=FrameCount("release_source", _release_frames),
                     range_severity=dg.AssetCheckSeverity.WARN),
        table_checks(["release", "tracks"], TRACKS, object_ranges, must_have_rows=False),
    ]


LEAKAGE_LIMIT = 0.6
"""Issue 13: the nuisance classifier's AUROC must stay at or below this."""

LEAKAGE_SEVERITY = {"logs": dg.AssetCheckSeverity.ERROR, "release": dg.AssetCheckSeverity.WARN}
"""ERROR for the simulated logs (a leaking simulator makes the logs metric table meaningless, and
it is ours to fix); WARN for the release (its leakage is a fact of the real data to report)."""


CHANCE_SEVERITY = {"logs": dg.AssetCheckSeverity.WARN, "release": dg.AssetCheckSeverity.ERROR}
"""WARN for the simulated logs: at the ``small`` preset the blocked protocol's test split has 26
expert blocks and 1-9 abnormal scenarios per category, the scenario-bootstrap intervals of the
1-frame epistemic score are 0.3-0.5 wide, and its all-abnormal AUROC moved from 0.55 to 0.42 when
tracks moved by under a metre (capture-time tracking, issue 12): a check that flips on noise must
not fail the demo. ERROR for the release (thousands of frames on both sides)."""


def learning_checks(source: str, warmup_frames: int = 0) -> list[dg.AssetChecksDefinition]:
    """Checks of features, models and metric tables of one source, whose features leave out
    the first ``warmup_frames`` of every scenario (``FeatureConfig.warmup_frames``)."""

    @dg.asset_check(asset=dg.AssetKey([source, "models"]), name="training_loss_decreased",
                    description="Every network's last-epoch training loss is below its first.")
    def training_loss_decreased(models: bytes) -> dg.AssetCheckResult:
        from r3_ops.learning.models import unpack_model_sets

        curves = {f"{protocol}/{name}": curve for protocol, model_set in
                  unpack_model_sets(models).items()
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
                                   severity=CHANCE_SEVERITY[source],
                                   metadata={"auroc": dg.MetadataValue.json(values)})

    @dg.asset_check(asset=dg.AssetKey([source, "nuisance_leakage"]), name="no_label_leakage",
                    description=f"Nuisance features alone separate FMTC expert from abnormal frames "
                                f"with AUROC <= {LEAKAGE_LIMIT} (GroupKFold by scenario).")
    def no_label_leakage(nuisance_leakage: pl.LazyFrame) -> dg.AssetCheckResult:
        from r3_ops.learning.nuisance import LEAKAGE_ROW

        row = nuisance_leakage.filter(pl.col("statistic") == LEAKAGE_ROW).collect()
        auroc = float(row[row.columns[1]][0]) if len(row) else float("nan")
        # NaN (fewer than two scenarios of a class) cannot show leakage: it passes, said so
        return dg.AssetCheckResult(
            passed=not auroc > LEAKAGE_LIMIT, severity=LEAKAGE_SEVERITY[source],
            metadata={"leakage_auroc": dg.MetadataValue.float(auroc), "limit": LEAKAGE_LIMIT})

    return [
        no_label_leakage,
        table_checks([source, "features"], skipped_frames=warmup_frames,
                     frames_match=([source, "ego_states"],
                                   "One feature row per ego-state frame" + (
                                       f" after the first {warmup_frames} of every scenario "
                                       f"(the tracker's warm-up)." if warmup_frames else "."))),
        training_loss_decreased,
        auroc_above_chance,
        table_checks([source, "scores"], partitioned=False),
    ]


def perception_checks() -> list[dg.AssetChecksDefinition]:
    """Checks of the logs chain's object lists and tracks."""
    from r3_ops.core.schemas import OBJECT_LISTS, TRACKS

    return [
        table_checks(["logs", "object_lists"], OBJECT_LISTS,
                     {"length": (0.0, 30.0), "width": (0.0, 10.0)}, must_have_rows=False),
        table_checks(["logs", "tracks"], TRACKS, {"v": (-60.0, 60.0)}, must_have_rows=False),
    ]
