"""Perception on recorded LiDAR with labelled boxes (issue 12): does the production detector hold
on real sensors, not only on the project's simulator?

A *source* is a folder of labelled sweeps from one sensor rig, in one of two layouts:

- common: ``points/<frame>.bin`` (float32 N x 4: x, y, z, intensity) and ``labels/<frame>.txt``
  (``category cx cy cz length width height yaw``, box centre, yaw of the length axis about +z);
- KITTI object: ``velodyne/``, ``label_2/``, ``calib/``; boxes are moved from rectified camera
  coordinates into the Velodyne frame (``X_velo = inv(R0_rect Tr_velo_to_cam) X_rect``, centre
  ``(x, y - h/2, z)``, ``yaw = -rotation_y - pi/2``); ``DontCare`` is dropped.

Each source's rig (:mod:`r3_ops.perception.rigs`) gives the sensor height, the beam layout, the body box and
which label categories are vehicles; the detector configuration is otherwise the same for every
source (:func:`r3_ops.perception.detect.rig_config`).

**Scoring** (per sweep, then summed): a vehicle box is *evaluated* when at least ``min_returns``
points lie in it (box grown ``box_margin_m``, counted from ``clearance_m`` above its bottom, as
:mod:`r3_ops.perception.detection_quality`) and its centre is inside the range bins (0-15, 15-30, 30-50 m
from the sensor, horizontally). Detections are matched one-to-one (Hungarian) to all vehicle
boxes, by bird's-eye-view IoU >= ``iou_threshold`` and separately by centre distance <=
``centre_threshold_m``; a detection matched to a vehicle that is not evaluated is neither a true
nor a false positive. A false positive is attributed to the label it sits on (its centre inside a
box, else the box it overlaps most) by that label's category, else ``unlabelled`` (walls, poles,
vegetation, unlabelled parked cars).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import polars as pl

from r3_ops.perception.detect import DEFAULT, DetectionConfig, detect_frame, rig_config
from r3_ops.perception.detection_quality import (COUNT_COLUMNS, MATCHINGS, QualityConfig,
                                                 bev_figure_png, bev_iou, box_containing,
                                                 box_polygons, count_frame, range_bin,
                                                 summarize_quality)
from r3_ops.perception.rigs import Rig, rig_for_source

LABEL_COLUMNS = ("category", "cx", "cy", "cz", "length", "width", "height", "yaw")


EVALUATION = QualityConfig(centre_threshold_m=2.0)
"""How detections on recorded sweeps are scored (module docstring): the simulator's detection
quality rules, with a match allowed up to 2 m between centres (real labels are drawn by hand)."""


class Sweep(NamedTuple):
    """One labelled sweep of a source."""

    source: str
    frame: str
    points: np.ndarray
    """(N, 4) float32: x, y, z, intensity in the rig's frame."""
    labels: pl.DataFrame
    """LABEL_COLUMNS, one box a row."""
    labelled_half_fov_deg: float = 180.0
    """Objects are labelled within this azimuth of +x only, deg (KITTI: the front camera's view);
    detections outside are not scored."""


@dataclass
class SourceResult:
    """A source's evaluation: raw counts, false positives and per-sweep detections and timings."""

    source: str
    rig: Rig
    counts: pl.DataFrame
    """source, matching, range_bin + COUNT_COLUMNS."""
    false_positives: pl.DataFrame
    """source, frame, matching, range_bin, category (of the label the FP sits on)."""
    seconds: list[float] = field(default_factory=list)
    """Detector wall time per sweep, s."""
    detections: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    sweeps: list[Sweep] = field(default_factory=list)


def _label_frame(rows: list[tuple]) -> pl.DataFrame:
    schema = {"category": pl.String, **{c: pl.Float64 for c in LABEL_COLUMNS[1:]}}
    return pl.DataFrame(rows, schema=schema, orient="row")


def _read_common(folder: Path) -> list[Sweep]:
    sweeps = []
    for path in sorted((folder / "points").glob("*.bin")):
        label_path = folder / "labels" / f"{path.stem}.txt"
        if not label_path.exists():
            raise ValueError(f"{path}: no labels file {label_path}")
        rows = []
        for number, line in enumerate(label_path.read_text().splitlines(), 1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) != 8:
                raise ValueError(f"{label_path}:{number}: expected 8 fields "
                                 f"({' '.join(LABEL_COLUMNS)}), got {len(fields)}")
            rows.append((fields[0], *map(float, fields[1:])))
        points = np.fromfile(path, np.float32).reshape(-1, 4)
        sweeps.append(Sweep(folder.name, path.stem, points, _label_frame(rows)))
    return sweeps


def _read_kitti(folder: Path) -> list[Sweep]:
    sweeps = []
    for velodyne in sorted((folder / "velodyne").glob("*.bin")):
        stem = velodyne.stem
        calib = {}
        for line in (folder / "calib" / f"{stem}.txt").read_text().splitlines():
            if ":" in line:
                key, values = line.split(":", 1)
                calib[key.strip()] = np.array(values.split(), float)
        r0 = np.eye(4)
        r0[:3, :3] = calib["R0_rect"].reshape(3, 3)
        velo_to_cam = np.eye(4)
        velo_to_cam[:3, :] = calib["Tr_velo_to_cam"].reshape(3, 4)
        rect_to_velo = np.linalg.inv(r0 @ velo_to_cam)
        rows = []
        for line in (folder / "label_2" / f"{stem}.txt").read_text().splitlines():
            f = line.split()
            if not f or f[0] == "DontCare":
                continue
            h, w, length, x, y, z, rotation_y = map(float, f[8:15])
            centre = rect_to_velo @ np.array([x, y - h / 2, z, 1.0])
            yaw = (-rotation_y - np.pi / 2 + np.pi) % (2 * np.pi) - np.pi
            rows.append((f[0], centre[0], centre[1], centre[2], length, w, h, yaw))
        points = np.fromfile(velodyne, np.float32).reshape(-1, 4)
        # KITTI labels objects in the left colour camera's image only: half its horizontal view
        # from P2 (principal point cx at half the image width, focal length fx)
        p2 = calib["P2"].reshape(3, 4)
        half_fov = float(np.degrees(np.arctan2(p2[0, 2], p2[0, 0])))
        sweeps.append(Sweep(folder.name, stem, points, _label_frame(rows), half_fov))
    return sweeps


def is_source(folder: str | Path) -> bool:
    folder = Path(folder)
    return (folder / "points").is_dir() or (folder / "velodyne").is_dir()


def read_source(folder: str | Path) -> list[Sweep]:
    """Every labelled sweep of a source folder (common or KITTI layout, module docstring)."""
    folder = Path(folder)
    if (folder / "points").is_dir():
        return _read_common(folder)
    if (folder / "velodyne").is_dir():
        return _read_kitti(folder)
    raise ValueError(f"{folder}: not a LiDAR source (expected points/ + labels/ or KITTI's "
                     "velodyne/ + label_2/ + calib/)")


def sources_in(folder: str | Path) -> list[Path]:
    """The source folders of ``folder``: itself when it is one, else its sub-folders that are."""
    folder = Path(folder)
    if is_source(folder):
        return [folder]
    found = sorted(p for p in folder.iterdir() if p.is_dir() and is_source(p))
    if not found:
        raise ValueError(f"{folder}: holds no LiDAR source (sub-folders with points/ or velodyne/)")
    return found


def returns_in_labels(points: np.ndarray, labels: pl.DataFrame, margin_m: float = 0.1,
                      clearance_m: float = 0.2) -> np.ndarray:
    """Points inside each label box (grown ``margin_m`` sideways and on top, from ``clearance_m``
    above the bottom), (M,) int."""
    out = np.zeros(labels.height, np.int64)
    x, y, z = (points[:, i].astype(np.float64) for i in range(3))
    for i, b in enumerate(labels.iter_rows(named=True)):
        dz = z - b["cz"]
        c, s = np.cos(b["yaw"]), np.sin(b["yaw"])
        dx, dy = x - b["cx"], y - b["cy"]
        inside = ((dz <= b["height"] / 2 + margin_m) & (dz >= -b["height"] / 2 + clearance_m)
                  & (np.abs(c * dx + s * dy) <= b["length"] / 2 + margin_m)
                  & (np.abs(-s * dx + c * dy) <= b["width"] / 2 + margin_m))
        out[i] = int(inside.sum())
    return out


def score_sweep(objects: dict[str, np.ndarray], labels: pl.DataFrame, returns: np.ndarray,
                vehicle: np.ndarray, config: QualityConfig, labelled_half_fov_deg: float = 180.0
                ) -> tuple[dict[str, np.ndarray], list[tuple[str, int, str]]]:
    """Counts (matching -> (bins, COUNT_COLUMNS) array) and false positives (matching, bin,
    category) of one sweep's detections against its labels (detections outside the labelled
    field of view are left out)."""
    edges = np.asarray(config.range_bins_m, dtype=np.float64)
    n_bins = edges.size - 1
    dx, dy = np.asarray(objects["cx"], float), np.asarray(objects["cy"], float)
    in_view = np.abs(np.degrees(np.arctan2(dy, dx))) <= labelled_half_fov_deg
    objects = {k: np.asarray(v)[in_view] for k, v in objects.items()}
    dx, dy = dx[in_view], dy[in_view]
    veh = labels.filter(pl.Series(vehicle))
    g_bin = range_bin(np.hypot(veh["cx"].to_numpy(), veh["cy"].to_numpy()), edges)
    evaluated = (returns[vehicle] >= config.min_returns) & (g_bin >= 0)
    sits_on = _labels_under(dx, dy, objects, labels)
    counts = {m: np.zeros((n_bins, len(COUNT_COLUMNS))) for m in MATCHINGS}
    unmatched = count_frame(counts, [objects[c] for c in ("cx", "cy", "yaw", "length", "width")],
                            [veh[c].to_numpy() for c in ("cx", "cy", "yaw", "length", "width")],
                            evaluated, edges, config)
    d_bin = range_bin(np.hypot(dx, dy), edges)
    false_positives = [(m, int(d_bin[r]), sits_on[r]) for m in MATCHINGS for r in unmatched[m]]
    return counts, false_positives


def _labels_under(dx: np.ndarray, dy: np.ndarray, objects: dict[str, np.ndarray],
                  labels: pl.DataFrame) -> list[str]:
    """The label category each detection sits on: centre inside a box, else the most
    overlapped box, else ``unlabelled``."""
    under = box_containing(dx, dy, labels["cx"], labels["cy"], labels["yaw"], labels["length"],
                           labels["width"])
    dpoly = box_polygons(dx, dy, objects["yaw"], objects["length"], objects["width"])
    all_poly = box_polygons(labels["cx"], labels["cy"], labels["yaw"], labels["length"],
                            labels["width"])
    all_iou = bev_iou(dpoly, all_poly)
    categories = labels["category"].to_list()
    sits_on = []
    for r in range(dx.size):
        if under[r] >= 0:
            sits_on.append(categories[under[r]])
        elif all_iou.shape[1] and all_iou[r].max() > 0:
            sits_on.append(categories[int(np.argmax(all_iou[r]))])
        else:
            sits_on.append("unlabelled")
    return sits_on


def evaluate_source(folder: str | Path, rig: Rig | None = None,
                    detection: DetectionConfig = DEFAULT,
                    config: QualityConfig = EVALUATION) -> SourceResult:
    """Run the detector with ``rig`` (default: the shipped rig of the source) on every sweep of a
    source and score it (module docstring)."""
    folder = Path(folder)
    rig = rig or rig_for_source(folder)
    detector = rig_config(rig, detection)
    warm = True
    edges = np.asarray(config.range_bins_m, dtype=np.float64)
    bin_names = [f"{edges[i]:g}-{edges[i + 1]:g}" for i in range(edges.size - 1)]
    rows, fp_rows = [], []
    result = SourceResult(folder.name, rig, pl.DataFrame(), pl.DataFrame())
    for sweep in read_source(folder):
        xyz = sweep.points[:, :3].astype(np.float64)
        if warm:  # the first call compiles the numba kernels: not part of the time per sweep
            detect_frame(xyz, detector)
            warm = False
        started = time.perf_counter()
        objects = detect_frame(xyz, detector)
        result.seconds.append(time.perf_counter() - started)
        result.detections[sweep.frame] = objects
        result.sweeps.append(sweep)
        returns = returns_in_labels(sweep.points, sweep.labels, config.box_margin_m, config.clearance_m)
        vehicle = sweep.labels["category"].is_in(list(rig.vehicle_categories)).to_numpy()
        counts, fps = score_sweep(objects, sweep.labels, returns, vehicle, config,
                                  sweep.labelled_half_fov_deg)
        for matching, table in counts.items():
            for b, name in enumerate(bin_names):
                rows.append({"source": folder.name, "matching": matching, "range_bin": name,
                             **{c: (int(table[b, j]) if j < 3 else float(table[b, j]))
                                for j, c in enumerate(COUNT_COLUMNS)}})
        fp_rows += [{"source": folder.name, "frame": sweep.frame, "matching": m,
                     "range_bin": bin_names[b], "category": cat} for m, b, cat in fps]
    schema = {"source": pl.String, "matching": pl.String, "range_bin": pl.String,
              "tp": pl.Int64, "fp": pl.Int64, "fn": pl.Int64,
              **{c: pl.Float64 for c in COUNT_COLUMNS[3:]}}
    result.counts = pl.DataFrame(rows, schema=schema)
    result.false_positives = pl.DataFrame(fp_rows, schema={
        "source": pl.String, "frame": pl.String, "matching": pl.String, "range_bin": pl.String,
        "category": pl.String})
    return result


def summary(results: list[SourceResult]) -> pl.DataFrame:
    """Precision, recall and errors per source, matching and range bin (plus ``all`` bins, and
    ``0-30`` for the targets), with the median detector seconds per sweep."""
    counts = pl.concat([r.counts for r in results])
    within_30 = counts.filter(pl.col("range_bin").is_in(["0-15", "15-30"])).with_columns(
        pl.lit("0-30").alias("range_bin"))
    table = summarize_quality(pl.concat([counts, within_30]))
    seconds = pl.DataFrame({"source": [r.source for r in results],
                            "sweeps": [len(r.seconds) for r in results],
                            "seconds_per_sweep": [float(np.median(r.seconds)) for r in results]})
    return table.join(seconds, on="source", how="left")


def false_positive_table(results: list[SourceResult]) -> pl.DataFrame:
    """False positives per source, matching and the category of the label they sit on."""
    fps = pl.concat([r.false_positives for r in results])
    return fps.group_by("source", "matching", "category").len("false_positives") \
        .sort("source", "matching", "false_positives", "category",
              descending=[False, False, True, False])  # ties by name: the same table every run


def format_summary(table: pl.DataFrame, fps: pl.DataFrame | None = None) -> str:
    """The evaluation as aligned text: one line per source, matching and range bin."""
    header = (f"{'source':<28} {'match':<6} {'range':<6} {'tp':>4} {'fp':>4} {'fn':>4} "
              f"{'prec':>5} {'recall':>6} {'head°':>6} {'len m':>6} {'wid m':>6} {'s/sweep':>7}")
    lines = [header, "-" * len(header)]
    order = {"0-15": 0, "15-30": 1, "30-50": 2, "0-30": 3, "all": 4}
    table = table.with_columns(pl.col("range_bin").replace_strict(order, default=9).alias("_o")) \
        .sort("source", "matching", "_o", descending=[False, True, False])

    def f(value, digits=2):
        return "-" if value is None else f"{value:.{digits}f}"

    for row in table.iter_rows(named=True):
        lines.append(
            f"{row['source']:<28} {row['matching']:<6} {row['range_bin']:<6} {row['tp']:>4} "
            f"{row['fp']:>4} {row['fn']:>4} {f(row['precision']):>5} {f(row['recall']):>6} "
            f"{f(row['mean_heading_error_deg'], 1):>6} {f(row['mean_length_error_m']):>6} "
            f"{f(row['mean_width_error_m']):>6} {f(row['seconds_per_sweep'], 3):>7}")
    if fps is not None and fps.height:
        lines.append("")
        lines.append("false positives (centre matching, all ranges) by the label they sit on:")
        for source in fps["source"].unique(maintain_order=True):
            part = fps.filter((pl.col("source") == source) & (pl.col("matching") == "centre"))
            text = ", ".join(f"{c} {n}" for c, n in part.select("category", "false_positives").rows())
            lines.append(f"  {source}: {text or 'none'}")
    return "\n".join(lines)


def bev_png(sweep: Sweep, objects: dict[str, np.ndarray], vehicle_categories: tuple[str, ...],
            extent_m: float = 50.0, title: str = "") -> bytes:
    """Bird's-eye view of a sweep: points (grey), vehicle labels (green), other labels (blue,
    with their category), detections (red)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    xyz = sweep.points
    fig = Figure(figsize=(9, 9), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    near = (np.abs(xyz[:, 0]) < extent_m) & (np.abs(xyz[:, 1]) < extent_m)
    ax.scatter(xyz[near, 0], xyz[near, 1], s=0.2, c="0.6", linewidths=0, rasterized=True)
    labels = sweep.labels
    polys = box_polygons(labels["cx"], labels["cy"], labels["yaw"], labels["length"], labels["width"])
    for poly, category in zip(polys, labels["category"].to_list()):
        x, y = np.asarray(poly.exterior.coords).T
        is_vehicle = category in vehicle_categories
        ax.plot(x, y, color="tab:green" if is_vehicle else "tab:blue", linewidth=1.0)
        if not is_vehicle and abs(x.mean()) < extent_m and abs(y.mean()) < extent_m:
            ax.text(x.mean(), y.mean(), category, fontsize=5, color="tab:blue")
    det = box_polygons(objects["cx"], objects["cy"], objects["yaw"], objects["length"],
                       objects["width"])
    for poly in det:
        x, y = np.asarray(poly.exterior.coords).T
        ax.plot(x, y, color="tab:red", linewidth=1.0)
    for radius in (15.0, 30.0):
        t = np.linspace(0, 2 * np.pi, 200)
        ax.plot(radius * np.cos(t), radius * np.sin(t), color="0.8", linewidth=0.6, linestyle=":")
    return bev_figure_png(fig, ax, extent_m, title or f"{sweep.source}/{sweep.frame}: {len(det)} "
                          "detections (red), labels: vehicles green, others blue")


def evaluate(folder: str | Path, out: str | Path | None = None, rig: Rig | None = None,
             detection: DetectionConfig = DEFAULT,
             config: QualityConfig = EVALUATION) -> list[SourceResult]:
    """Evaluate every source under ``folder`` (or ``folder`` itself); with ``out``, write a
    bird's-eye-view PNG per sweep there (``<source>_<frame>.png``) and ``summary.csv``."""
    results = [evaluate_source(source, rig, detection, config) for source in sources_in(folder)]
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        for result in results:
            for sweep in result.sweeps:
                png = bev_png(sweep, result.detections[sweep.frame], result.rig.vehicle_categories)
                (out / f"{result.source}_{sweep.frame}.png").write_bytes(png)
        summary(results).write_csv(out / "summary.csv")
        false_positive_table(results).write_csv(out / "false_positives.csv")
    return results


__all__ = ["EVALUATION", "Sweep", "SourceResult", "read_source", "sources_in",
           "evaluate_source", "evaluate", "summary", "false_positive_table", "format_summary",
           "bev_png", "returns_in_labels", "score_sweep"]
