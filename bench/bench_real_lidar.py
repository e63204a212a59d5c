"""Benchmark: the production detector on the recorded, labelled sweeps of ``../shared/data/real-lidar``.

Every source with its shipped rig (``r3_ops/perception/rigs/*.toml``) and the one detector
configuration, scored as ``r3 evaluate-lidar`` does (vehicles with >= 20 points; centre within
2 m and BEV IoU >= 0.5; range bins 0-15, 15-30, 30-50 m). Reference in the same run: the same
detector with the learned vehicle classifier switched off (its rules alone). Time per sweep on one
core (NUMBA_NUM_THREADS=1), the first sweep of each source (numba compilation) left out.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import sys
import time
from dataclasses import replace
from pathlib import Path

import polars as pl

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from r3_ops.perception import lidar_eval, vehicle_classifier  # noqa: E402
from r3_ops.perception.detect import DEFAULT  # noqa: E402

REAL_LIDAR = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-lidar"


def _f(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def main() -> str:
    if not REAL_LIDAR.is_dir():
        raise FileNotFoundError(f"{REAL_LIDAR}: the recorded sources are missing (../shared beside the clone)")
    rules_only = replace(DEFAULT, vehicle=replace(DEFAULT.vehicle, min_vehicle_probability=0.0))
    started = time.perf_counter()
    now = lidar_eval.evaluate(REAL_LIDAR)
    before = lidar_eval.evaluate(REAL_LIDAR, detection=rules_only)
    table, reference = lidar_eval.summary(now), lidar_eval.summary(before)
    fps = lidar_eval.false_positive_table(now)
    trees = vehicle_classifier.load(DEFAULT.vehicle.classifier_file)
    load = os.getloadavg()[0]
    lines = ["## Detection on recorded LiDAR (issue 12)", "",
             f"{len(now)} sources of `../shared/data/real-lidar`, each with its shipped rig and the one "
             f"detector configuration (vehicle classifier: {trees.roots.size} trees, threshold "
             f"{trees.min_probability:.3f}); vehicles with >= 20 points; reference: the same detector "
             "without the classifier (rules only), same run. One core.", "",
             "| source | range | recall / precision, centre <= 2 m | IoU >= 0.5 | rules only (centre) "
             "| heading error deg | length / width error m | s / sweep |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    key = ["source", "matching", "range_bin"]
    both = table.join(reference, on=key, suffix="_ref")
    for source in sorted(table["source"].unique()):
        for bin_name in ("0-15", "15-30", "30-50", "0-30"):
            def row(matching: str, frame: pl.DataFrame = both) -> dict:
                return frame.filter((pl.col("source") == source) & (pl.col("matching") == matching)
                                    & (pl.col("range_bin") == bin_name)).row(0, named=True)
            c, i = row("centre"), row("iou")
            label = f"**{bin_name}**" if bin_name == "0-30" else bin_name
            lines.append(
                f"| {source} | {label} | {_f(c['recall'])} / {_f(c['precision'])} ({c['tp']} tp, "
                f"{c['fp']} fp, {c['fn']} fn) | {_f(i['recall'])} / {_f(i['precision'])} | "
                f"{_f(c['recall_ref'])} / {_f(c['precision_ref'])} | {_f(c['mean_heading_error_deg'], 1)} | "
                f"{_f(c['mean_length_error_m'])} / {_f(c['mean_width_error_m'])} | "
                f"{_f(c['seconds_per_sweep'], 3)} |")
    lines += ["", "Targets (vehicles within 30 m, every source): recall >= 0.9 and precision >= 0.8. "
              "Met on: " + (", ".join(
                  r["source"] for r in table.filter((pl.col("matching") == "centre")
                                                    & (pl.col("range_bin") == "0-30")).iter_rows(named=True)
                  if r["recall"] is not None and r["precision"] is not None
                  and r["recall"] >= 0.9 and r["precision"] >= 0.8) or "none") + ".", "",
              "False positives (centre matching, all ranges) by the label they sit on:", ""]
    for source in sorted(fps["source"].unique()):
        part = fps.filter((pl.col("source") == source) & (pl.col("matching") == "centre"))
        lines.append(f"- {source}: " + (", ".join(f"{c} {n}" for c, n in part.select("category", "false_positives").rows())
                                         or "none"))
    lines += ["", f"Load average (1 min) {load:.1f} on {os.cpu_count()} cores; both runs "
              f"{time.perf_counter() - started:.0f} s. Bird's-eye views: `r3 evaluate-lidar "
              "../shared/data/real-lidar --out DIR`.", "",
              f"(run {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})"]
    return "\n".join(lines)


if __name__ == "__main__":
    print(main())
