"""Calibration of the simulator's nuisance against the real release (issue 13).

:func:`release_nuisance` computes the release's per-frame nuisance features of one location from
its tracks; :func:`simulated_nuisance` the same for a preset's scenarios from the simulator's
ground truth (dynamics only, no LiDAR: much faster than detection and tracking; objects kept
within the release tracker's reach, parked cars dropped). :func:`calibration_report` puts both side
by side (:func:`r3_ops.learning.nuisance.nuisance_table`), adds the leakage AUROC of each and the
background density that would match the release's objects per frame
(:func:`r3_ops.learning.nuisance.calibrated_density`). Nothing here is typed in from the release:
every figure is computed from it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import polars as pl

from r3_ops.core.categories import VEHICLE_CLASSES
from r3_ops.learning import nuisance
from r3_ops.sim.behaviours import NUISANCE
from r3_ops.sim.presets import preset_scenarios
from r3_ops.sim.simulate import simulate_dynamics
from r3_ops.sources.release import open_release


def release_nuisance(path: str | os.PathLike, location: str = "fmtc") -> tuple[pl.DataFrame, float]:
    """The release's nuisance features of ``location`` and its tracker's reach (m)."""
    with open_release(path) as release:
        chosen = [s for s in release.scenarios() if s.partition_key.startswith(f"{location}/")]
        ego, tracks = release.read_scenarios(chosen)
    ego, tracks = pl.from_arrow(ego), pl.from_arrow(tracks)
    is_expert = {s.name: s.data_type == "expert" for s in chosen}
    return nuisance.nuisance_features(ego, tracks, is_expert), nuisance.object_range(tracks)


def simulated_nuisance(preset: str, seed: int, range_m: float, location: str = "fmtc",
                       limit: int | None = None) -> pl.DataFrame:
    """Nuisance features of ``preset``'s ``location`` scenarios from ground truth within
    ``range_m``; ``limit`` keeps the first scenarios of each class only (tests)."""
    egos, truths, is_expert = [], [], {}
    taken = {"expert": 0, "abnormal": 0}
    for spec in preset_scenarios(preset):
        if not spec.partition_key.startswith(f"{location}/"):
            continue
        if limit is not None and taken[spec.data_type] >= limit:
            continue
        taken[spec.data_type] += 1
        dynamics = simulate_dynamics(spec, seed)
        n = len(dynamics.ego["time_s"])
        egos.append(pl.DataFrame({"scenario": [spec.name] * n, "frame": np.arange(1, n + 1, dtype=np.int32),
                                  "speed_mps": dynamics.ego["speed_mps"]}))
        vehicle = np.isin(dynamics.ground_truth["vehicle_class"].astype(str), VEHICLE_CLASSES)
        truth = {k: v[vehicle] for k, v in dynamics.ground_truth.items() if k != "vehicle_class"}
        truths.append(pl.DataFrame(truth).with_columns(scenario=pl.lit(spec.name)))
        is_expert[spec.name] = spec.data_type == "expert"
    return nuisance.nuisance_features(pl.concat(egos), pl.concat(truths, how="diagonal_relaxed"),
                                      is_expert, range_m=range_m)


@dataclass(frozen=True)
class CalibrationReport:
    """The release and a simulated preset side by side."""

    table: pl.DataFrame
    """:func:`nuisance_table` of both plus the leakage AUROC and single-feature AUROCs."""
    release_auroc: float
    simulated_auroc: float
    suggested_density: float
    """Background vehicles per km per lane matching the release's objects per frame (both
    classes' frames pooled)."""


def _single_feature_auroc(table: pl.DataFrame, column: str) -> float:
    from sklearn.metrics import roc_auc_score

    y = ~table["is_expert"].to_numpy()
    if y.all() or not y.any():
        return float("nan")
    auroc = float(roc_auc_score(y, table[column].to_numpy()))
    return max(auroc, 1.0 - auroc)


def calibration_report(release_path: str | os.PathLike, preset: str = "small", seed: int = 0,
                       location: str = "fmtc") -> CalibrationReport:
    """Release vs ``preset`` (seed ``seed``) for ``location``."""
    released, reach = release_nuisance(release_path, location)
    simulated = simulated_nuisance(preset, seed, reach, location)
    table = nuisance.nuisance_table({"release": released, "simulated": simulated})
    aurocs = {"release": nuisance.leakage_auroc(released), "simulated": nuisance.leakage_auroc(simulated)}
    extra = {"statistic": ["leakage AUROC (grouped CV, both classes)",
                           "|AUROC - 0.5| + 0.5 of object count alone",
                           "|AUROC - 0.5| + 0.5 of share heading the other way alone"]}
    for source, frames in (("release", released), ("simulated", simulated)):
        values = [aurocs[source], _single_feature_auroc(frames, "n_objects"),
                  _single_feature_auroc(frames, "share_opposite")]
        for label in ("expert", "abnormal"):
            extra[f"{source} {label}"] = [round(v, 3) for v in values]
    table = pl.concat([table, pl.DataFrame(extra)])
    density = nuisance.calibrated_density(NUISANCE.fmtc_background_per_km_lane,
                                          float(simulated["n_objects"].mean()),
                                          float(released["n_objects"].mean()))
    return CalibrationReport(table, aurocs["release"], aurocs["simulated"], density)
