"""Tracking quality against ground truth (issue 5): CLEAR-MOT and identity metrics, motion errors.

:func:`tracking_quality` scores a TRACKS table against the simulator's GROUND_TRUTH, one row per
scenario, with ``motmetrics`` doing the frame-by-frame assignment on box-centre distances computed
here. Evaluated truth: vehicles of the configured classes whose centre is within ``max_range_m`` of
the ego origin (parked cars only when ``include_parked``). Truth outside that set is a *distractor*:
a track whose nearest truth box is a distractor within ``match_distance_m`` is removed before
scoring (neither a hit nor a false positive), as for distractors in the MOT benchmarks; this keeps a
car at 30.5 m or a parked car from counting against the tracker.

Each row carries the raw counts (objects, matches, misses, false positives, switches,
fragmentations, IDTP / IDFP / IDFN, summed distance, summed squared motion errors and their count),
so :func:`summarize_quality` combines any set of rows (partitions, the whole run) exactly.

Motion errors are over matched pairs (motmetrics MATCH and SWITCH events). Box headings are
180-degree ambiguous, so a track heading more than 90 degrees from the truth's is compared with
its speed and acceleration negated (the same motion described facing the other way).

:func:`noisy_detections` turns truth into OBJECT_LISTS-shaped detections with known noise, to
separate tracking error from detection error (synthetic scenes with exact truth:
:mod:`r3_ops.sim.synthetic`).
"""

from __future__ import annotations

from collections.abc import Sequence

import motmetrics as mm
import numpy as np
import polars as pl
import pyarrow as pa

from r3_ops.core.schemas import GROUND_TRUTH, OBJECT_LISTS, TRACKS
from r3_ops.core.tables import sum_by
from r3_ops.tracking import track
from r3_ops.tracking.track import TrackingConfig
from r3_ops.config.tracking import NoiseConfig, QualityConfig

COUNT_COLUMNS: tuple[str, ...] = (
    "num_frames", "num_objects", "num_predictions", "num_matches", "num_misses",
    "num_false_positives", "num_switches", "num_fragmentations", "idtp", "idfp", "idfn",
    "distance_sum_m", "motion_pairs", "speed_sq_error_sum", "accel_sq_error_sum",
    "yaw_rate_sq_error_sum",
)
"""Additive columns of a quality row: summing them over rows gives the combined figures."""

METRIC_COLUMNS: tuple[str, ...] = ("mota", "motp_m", "idf1", "speed_rmse_mps",
                                   "accel_rmse_mps2", "yaw_rate_rmse_rps")


def _frame(table: pa.Table | pl.DataFrame) -> pl.DataFrame:
    return table if isinstance(table, pl.DataFrame) else pl.from_arrow(table)


def noisy_detections(ground_truth: pa.Table | pl.DataFrame, noise: NoiseConfig = NoiseConfig(),
                     seed: int = 0) -> pa.Table:
    """OBJECT_LISTS-shaped detections from truth boxes plus noise (position, heading with random
    180-degree flips, size, dropouts). Deterministic for a given seed.

    ``z_min``/``z_max`` come from the truth box (z -/+ h/2); the boxes are the truth at the frame
    time (``capture_dt_s`` 0); ``point_count``, ``final_loss`` and ``iterations`` describe a box fit
    and are 0, NaN and 0 here.
    """
    truth = _frame(ground_truth).sort("scenario", "frame", "id")
    rng = np.random.default_rng(seed)
    n = truth.height
    x, y = truth["x"].to_numpy(), truth["y"].to_numpy()
    keep = (np.hypot(x, y) <= noise.max_range_m) & (rng.random(n) >= noise.dropout_probability)
    if not noise.include_parked:
        keep &= ~truth["parked"].to_numpy()
    heading = (truth["theta"].to_numpy() + rng.normal(0.0, noise.heading_std_rad, n)
               + np.pi * (rng.random(n) < noise.flip_probability))
    heading = (heading + np.pi) % (2 * np.pi) - np.pi
    cx = x + rng.normal(0.0, noise.position_std_m, n)
    cy = y + rng.normal(0.0, noise.position_std_m, n)
    length = np.maximum(truth["l"].to_numpy() + rng.normal(0.0, noise.size_std_m, n), 0.1)
    width = np.maximum(truth["w"].to_numpy() + rng.normal(0.0, noise.size_std_m, n), 0.1)
    z, h = truth["z"].to_numpy(), truth["h"].to_numpy()
    kept = truth.filter(pl.Series(keep)).select("scenario", "frame")
    index = kept.with_columns(pl.int_range(pl.len()).over("scenario", "frame")
                              .alias("object_index"))["object_index"].to_numpy()
    k = int(keep.sum())
    return pa.table({
        "scenario": pa.array(kept["scenario"].to_list(), pa.string()),
        "frame": pa.array(kept["frame"].to_numpy(), pa.int32()),
        "object_index": pa.array(index, pa.int32()),
        "cx": cx[keep], "cy": cy[keep], "yaw": heading[keep], "length": length[keep],
        "width": width[keep], "z_min": (z - h / 2)[keep], "z_max": (z + h / 2)[keep],
        "capture_dt_s": np.zeros(k), "point_count": pa.array(np.zeros(k, np.int32)),
        "final_loss": np.full(k, np.nan),
        "iterations": pa.array(np.zeros(k, np.int32)),
    }, schema=OBJECT_LISTS)


def _scenario_quality(tracks: pl.DataFrame, truth: pl.DataFrame, frames: np.ndarray,
                      config: QualityConfig) -> dict[str, float]:
    """Counts and motion error sums of one scenario."""
    evaluated = (np.hypot(truth["x"].to_numpy(), truth["y"].to_numpy()) <= config.max_range_m)
    evaluated &= truth["vehicle_class"].is_in(list(config.vehicle_classes)).to_numpy()
    if not config.include_parked:
        evaluated &= ~truth["parked"].to_numpy()
    truth = truth.with_columns(pl.Series("evaluated", evaluated))
    truth_by_frame = truth.partition_by("frame", as_dict=True)
    tracks_by_frame = tracks.partition_by("frame", as_dict=True)
    accumulator = mm.MOTAccumulator(auto_id=False)
    empty = np.zeros((0, 0))
    for frame in frames:
        gt = truth_by_frame.get((frame,))
        hyp = tracks_by_frame.get((frame,))
        gt_xy = np.zeros((0, 2)) if gt is None else gt.select("x", "y").to_numpy()
        gt_ids = np.zeros(0, np.int64) if gt is None else gt["id"].to_numpy()
        gt_eval = np.zeros(0, bool) if gt is None else gt["evaluated"].to_numpy()
        hyp_xy = np.zeros((0, 2)) if hyp is None else hyp.select("x", "y").to_numpy()
        hyp_ids = np.zeros(0, np.int64) if hyp is None else hyp["id"].to_numpy()
        dist = (np.hypot(gt_xy[:, None, 0] - hyp_xy[None, :, 0],
                         gt_xy[:, None, 1] - hyp_xy[None, :, 1])
                if len(gt_xy) and len(hyp_xy) else empty.reshape(len(gt_xy), len(hyp_xy)))
        keep_hyp = np.hypot(hyp_xy[:, 0], hyp_xy[:, 1]) <= (config.max_range_m
                                                             + config.match_distance_m)
        if len(gt_xy) and len(hyp_xy):
            nearest = dist.argmin(axis=0)
            on_distractor = (~gt_eval[nearest]) & (dist.min(axis=0) <= config.match_distance_m)
            keep_hyp &= ~on_distractor
        d = dist[gt_eval][:, keep_hyp]
        d = np.where(d <= config.match_distance_m, d, np.nan)
        accumulator.update(gt_ids[gt_eval].tolist(), hyp_ids[keep_hyp].tolist(), d,
                           frameid=int(frame))
    names = ["num_frames", "num_objects", "num_predictions", "num_matches", "num_misses",
             "num_false_positives", "num_switches", "num_fragmentations", "idtp", "idfp", "idfn"]
    summary = mm.metrics.create().compute(accumulator, metrics=names, name="s")
    row = {name: float(summary[name].iloc[0]) for name in names}
    events = accumulator.mot_events
    pairs = events[events["Type"].isin(["MATCH", "SWITCH"])].reset_index()
    row["distance_sum_m"] = float(pairs["D"].sum())
    row["motion_pairs"] = float(len(pairs))
    for name in ("speed_sq_error_sum", "accel_sq_error_sum", "yaw_rate_sq_error_sum"):
        row[name] = 0.0
    if len(pairs):
        match = pl.DataFrame({"frame": pairs["FrameId"].to_numpy().astype(np.int32),
                              "gt_id": pairs["OId"].to_numpy().astype(np.int64),
                              "hyp_id": pairs["HId"].to_numpy().astype(np.int64)})
        match = (match
                 .join(truth.select("frame", pl.col("id").alias("gt_id"), "theta", "v", "ax",
                                    "omega"), on=["frame", "gt_id"])
                 .join(tracks.select("frame", pl.col("id").alias("hyp_id"),
                                     pl.col("theta").alias("t_theta"), pl.col("v").alias("t_v"),
                                     pl.col("ax").alias("t_ax"),
                                     pl.col("omega").alias("t_omega")),
                       on=["frame", "hyp_id"]))
        turn = np.abs((match["t_theta"].to_numpy() - match["theta"].to_numpy() + np.pi)
                      % (2 * np.pi) - np.pi) > np.pi / 2
        sign = np.where(turn, -1.0, 1.0)
        row["speed_sq_error_sum"] = float(np.sum((sign * match["t_v"].to_numpy()
                                                  - match["v"].to_numpy()) ** 2))
        row["accel_sq_error_sum"] = float(np.sum((sign * match["t_ax"].to_numpy()
                                                  - match["ax"].to_numpy()) ** 2))
        row["yaw_rate_sq_error_sum"] = float(np.sum((match["t_omega"].to_numpy()
                                                     - match["omega"].to_numpy()) ** 2))
    return row


def _with_metrics(counts: pl.DataFrame) -> pl.DataFrame:
    """Add the ratio metrics computed from the additive count columns (null where undefined:
    MOTA without truth objects, MOTP and RMSEs without matches, IDF1 with nothing at all)."""
    objects = pl.col("num_objects")
    pairs = pl.col("motion_pairs")
    return counts.with_columns(
        pl.when(objects > 0).then(
            1.0 - (pl.col("num_misses") + pl.col("num_false_positives") + pl.col("num_switches"))
            / objects).alias("mota"),
        (pl.col("distance_sum_m") / pl.col("num_matches")).alias("motp_m"),
        (2.0 * pl.col("idtp") / (2.0 * pl.col("idtp") + pl.col("idfp") + pl.col("idfn")))
        .alias("idf1"),
        (pl.col("speed_sq_error_sum") / pairs).sqrt().alias("speed_rmse_mps"),
        (pl.col("accel_sq_error_sum") / pairs).sqrt().alias("accel_rmse_mps2"),
        (pl.col("yaw_rate_sq_error_sum") / pairs).sqrt().alias("yaw_rate_rmse_rps"),
    ).with_columns(pl.col(METRIC_COLUMNS).fill_nan(None))


def tracking_quality(tracks: pa.Table | pl.DataFrame, ground_truth: pa.Table | pl.DataFrame,
                     config: QualityConfig = QualityConfig(),
                     scenarios: Sequence[str] | None = None) -> pl.DataFrame:
    """One row per scenario: ``scenario``, the :data:`COUNT_COLUMNS` and the
    :data:`METRIC_COLUMNS` (MOTA, MOTP in metres, IDF1, RMSE of speed, acceleration, yaw rate).

    ``scenarios``: the scenarios to score (e.g. every scenario of the partition's ego states);
    default: those of ``ground_truth`` and ``tracks``. A scenario without truth rows is an empty
    road: each of its track rows is a false positive (MOTA undefined, IDF1 0 when it has tracks).
    Tracks of a scenario outside ``scenarios`` are an error. Frames scored are those of the
    scenario's truth and tracks together.
    """
    tracks_df = _frame(tracks)
    truth_df = _frame(ground_truth)
    for name, table, schema in (("tracks", tracks_df, TRACKS),
                                ("ground_truth", truth_df, GROUND_TRUTH)):
        missing = [c for c in schema.names if c not in table.columns]
        if missing:
            raise ValueError(f"{name}: missing columns {missing}")
    present = set(tracks_df["scenario"].unique().to_list()) | set(
        truth_df["scenario"].unique().to_list())
    chosen = present if scenarios is None else set(scenarios)
    extra = present - chosen
    if extra:
        raise ValueError(f"tracks / ground_truth: scenario {sorted(extra)[0]!r} is not one of the "
                         f"scenarios scored ({len(chosen)}: {sorted(chosen)[:5]}...)")
    rows = []
    for scenario in sorted(chosen):
        truth = truth_df.filter(pl.col("scenario") == scenario)
        hyp = tracks_df.filter(pl.col("scenario") == scenario)
        frames = np.union1d(truth["frame"].unique().to_numpy(), hyp["frame"].unique().to_numpy())
        rows.append({"scenario": scenario, **_scenario_quality(hyp, truth, frames, config)})
    counts = pl.DataFrame(rows, schema={"scenario": pl.String,
                                        **{c: pl.Float64 for c in COUNT_COLUMNS}})
    return _with_metrics(counts)


def summarize_quality(rows: pl.DataFrame, by: Sequence[str] = ()) -> pl.DataFrame:
    """Combine quality rows (per scenario or per partition) by summing their counts and
    recomputing the metrics; one row per group of ``by`` (one row overall when empty)."""
    return _with_metrics(sum_by(rows, by, COUNT_COLUMNS))


def detector_and_reference_quality(tracks: pl.DataFrame, ground_truth: pl.DataFrame,
                                   ego_states: pl.DataFrame, tracking: TrackingConfig,
                                   quality: QualityConfig = QualityConfig(),
                                   noise: NoiseConfig = NoiseConfig()) -> pl.DataFrame:
    """Tracking quality of the detector's ``tracks`` and, to separate tracking error from
    detection error, of the tracker run on :func:`noisy_detections` of the truth (seed 0).

    One row per scenario of ``ego_states`` (empty roads included) and ``input`` (``detections``
    or ``noisy_ground_truth``), sorted."""
    scenarios = _frame(ego_states)["scenario"].unique().to_list()
    detected = tracking_quality(tracks, ground_truth, quality, scenarios)
    reference = tracking_quality(
        track.run(noisy_detections(ground_truth, noise, seed=0), ego_states, tracking),
        ground_truth, quality, scenarios)
    return pl.concat([detected.with_columns(input=pl.lit("detections")),
                      reference.with_columns(input=pl.lit("noisy_ground_truth"))],
                     how="diagonal_relaxed").sort(["scenario", "input"])
