"""Nuisance features and label leakage (issue 13): does anything but driving tell the classes apart?

Per frame, :func:`nuisance_features` computes only what says nothing about how the ego drives:
the number of objects, their mean absolute relative heading, the share heading the other way,
their mean speed relative to the ego, the distance of the nearest, their mean tracker age, the
frame's position within its scenario (0..1) and the scenario's length (frames).
:func:`leakage_auroc` trains a gradient-boosted classifier on them under cross-validation grouped
by scenario (no scenario in both training and test folds) and reports the AUROC of its out-of-fold
predictions for expert (0) vs abnormal (1) frames: about 0.5 means the nuisance carries no label,
1.0 that the classes can be told apart without looking at the driving.

:func:`nuisance_table` puts the statistics the simulator is calibrated on (objects per frame,
share of empty frames, relative speed and heading, frames per scenario) side by side per source
and class; :func:`calibrated_density` turns a measured objects-per-frame into a traffic density.

Objects come from ``tracks`` (columns scenario, frame, x, y, theta, v and optionally age) or from
simulator ground truth (no age: the age is the frames since the id was first seen in the scenario;
parked cars are dropped). ``range_m`` keeps objects within that distance, so simulated ground truth
(100 m) can be compared with the release's tracker, whose objects reach about 50 m.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import polars as pl

__all__ = ["NUISANCE_COLUMNS", "nuisance_features", "leakage_auroc", "nuisance_table",
           "calibrated_density", "object_range"]

NUISANCE_COLUMNS: tuple[str, ...] = (
    "n_objects", "mean_abs_rel_heading", "share_opposite", "mean_rel_speed", "nearest_m",
    "mean_age", "position", "scenario_frames")
"""Per-frame nuisance features, in classifier order."""

LEAKAGE_ROW = "leakage AUROC (grouped CV)"
"""The ``<source>/nuisance_leakage`` table's row holding the leakage AUROC (every column)."""

NO_OBJECT_DISTANCE_M = 100.0
"""``nearest_m`` of a frame without objects: the simulator's ground-truth range (REFERENCE §4's
100 m LiDAR range)."""


def object_range(objects: pl.DataFrame) -> float:
    """The farthest object distance in ``objects`` (m): the reach of the source's tracker."""
    if not len(objects):
        return 0.0
    return float(objects.select((pl.col("x") ** 2 + pl.col("y") ** 2).sqrt().max()).item())


def nuisance_features(ego_states: pl.DataFrame, objects: pl.DataFrame,
                      is_expert: Mapping[str, bool], range_m: float | None = None) -> pl.DataFrame:
    """One row per ego-state frame: scenario, frame, is_expert and :data:`NUISANCE_COLUMNS`."""
    missing = [n for n in ego_states["scenario"].unique().to_list() if n not in is_expert]
    if missing:
        raise ValueError(f"nuisance_features: scenarios {missing[:5]} have no class")
    ego = ego_states.select("scenario", pl.col("frame").cast(pl.Int32), "speed_mps")
    obj = objects
    if "parked" in obj.columns:
        obj = obj.filter(~pl.col("parked"))
    if "age" not in obj.columns:
        obj = obj.sort("scenario", "frame").with_columns(
            age=(pl.col("frame") - pl.col("frame").min().over("scenario", "id")).cast(pl.Int32))
    obj = obj.select("scenario", pl.col("frame").cast(pl.Int32), "x", "y", "theta", "v", "age")
    if range_m is not None:
        obj = obj.filter((pl.col("x") ** 2 + pl.col("y") ** 2) <= range_m ** 2)
    rel = ((pl.col("theta") + np.pi) % (2 * np.pi) - np.pi).abs()
    per_frame = obj.join(ego, on=["scenario", "frame"], how="inner").group_by("scenario", "frame").agg(
        n_objects=pl.len().cast(pl.Float64),
        mean_abs_rel_heading=rel.mean(),
        share_opposite=(rel > np.pi / 2).mean(),
        mean_rel_speed=(pl.col("v") - pl.col("speed_mps")).mean(),
        nearest_m=(pl.col("x") ** 2 + pl.col("y") ** 2).sqrt().min(),
        mean_age=pl.col("age").cast(pl.Float64).mean())
    table = ego.join(per_frame, on=["scenario", "frame"], how="left").with_columns(
        pl.col("n_objects").fill_null(0.0),
        pl.col("mean_abs_rel_heading", "share_opposite", "mean_rel_speed", "mean_age").fill_null(0.0),
        pl.col("nearest_m").fill_null(NO_OBJECT_DISTANCE_M),
        scenario_frames=pl.len().over("scenario").cast(pl.Float64),
        is_expert=pl.col("scenario").replace_strict(dict(is_expert), return_dtype=pl.Boolean))
    table = table.with_columns(
        position=((pl.col("frame") - pl.col("frame").min().over("scenario"))
                  / pl.col("scenario_frames")).cast(pl.Float64))
    return table.select("scenario", "frame", "is_expert", "speed_mps", *NUISANCE_COLUMNS) \
        .sort("scenario", "frame")


def leakage_auroc(features: pl.DataFrame, folds: int = 5, seed: int = 0) -> float:
    """AUROC (abnormal positive) of out-of-fold predictions of a histogram gradient-boosting
    classifier on :data:`NUISANCE_COLUMNS`, ``GroupKFold`` by scenario. Each class weighs the
    same in training. A fold whose training part holds one class only predicts that class's
    training share. NaN when either class has fewer than two scenarios."""
    from sklearn.metrics import roc_auc_score
    from sklearn.model_selection import GroupKFold
    from threadpoolctl import threadpool_limits

    x = features.select(NUISANCE_COLUMNS).to_numpy().astype(np.float64)
    y = (~features["is_expert"].to_numpy()).astype(int)
    groups = features["scenario"].to_numpy()
    per_class = features.group_by("is_expert").agg(pl.col("scenario").n_unique())
    if len(per_class) < 2 or per_class["scenario"].min() < 2:
        return float("nan")
    n_groups = len(np.unique(groups))
    prediction = np.zeros(len(y))
    with threadpool_limits(limits=1):  # OpenMP threads oversubscribe a shared machine badly
        for train, test in GroupKFold(n_splits=min(folds, n_groups)).split(x, y, groups):
            prediction[test] = _fold_prediction(x, y, train, test, seed)
    return float(roc_auc_score(y, prediction))


def _fold_prediction(x: np.ndarray, y: np.ndarray, train: np.ndarray, test: np.ndarray,
                     seed: int) -> np.ndarray:
    from sklearn.ensemble import HistGradientBoostingClassifier

    if len(np.unique(y[train])) < 2:
        return np.full(len(test), y[train].mean())
    weight = np.where(y[train] == 1, 0.5 / y[train].mean(), 0.5 / (1 - y[train].mean()))
    model = HistGradientBoostingClassifier(max_iter=100, random_state=seed)
    model.fit(x[train], y[train], sample_weight=weight)
    return model.predict_proba(x[test])[:, 1]


def nuisance_table(sources: Mapping[str, pl.DataFrame]) -> pl.DataFrame:
    """Side by side: one row per statistic, one column per ``<source> <class>`` (sources map a
    name to :func:`nuisance_features` output)."""
    columns: dict[str, list[float]] = {}
    names = ("objects per frame", "share of empty frames", "mean relative speed of objects (m/s)",
             "mean |relative heading| of objects (rad)", "share of objects heading the other way",
             "mean tracker age (frames)", "frames per scenario (mean)", "scenarios")
    for source, table in sources.items():
        for expert, label in ((True, "expert"), (False, "abnormal")):
            part = table.filter(pl.col("is_expert") == expert)
            seen = part.filter(pl.col("n_objects") > 0)
            weight = seen["n_objects"]

            def weighted(column: str) -> float:
                return float((seen[column] * weight).sum() / weight.sum()) if len(seen) else float("nan")

            columns[f"{source} {label}"] = [
                float(part["n_objects"].mean()) if len(part) else float("nan"),
                float((part["n_objects"] == 0).mean()) if len(part) else float("nan"),
                weighted("mean_rel_speed"), weighted("mean_abs_rel_heading"),
                weighted("share_opposite"), weighted("mean_age"),
                float(part.group_by("scenario").len()["len"].mean()) if len(part) else float("nan"),
                float(part["scenario"].n_unique())]
    return pl.DataFrame({"statistic": list(names), **{k: [round(v, 3) for v in vals]
                                                      for k, vals in columns.items()}})


def calibrated_density(density: float, simulated_per_frame: float, target_per_frame: float) -> float:
    """The density (vehicles per km per lane) that gives ``target_per_frame`` objects per frame,
    when ``density`` gave ``simulated_per_frame`` (objects in range grow linearly with density)."""
    if simulated_per_frame <= 0:
        raise ValueError("calibrated_density: the simulated run saw no objects; raise its density")
    return density * target_per_frame / simulated_per_frame
