"""Vehicle detection per frame: point clouds -> object lists (SPEC section 5, issue 4).

Pipeline, each step a function of its own module, its parameters one nested frozen config:

1. :func:`r3_ops.ground.segment_ground` removes ground returns (polar grid, slope-gated);
2. :func:`r3_ops.cluster.euclidean_clusters` clusters the rest exactly (voxel grid, 3-D);
3. :func:`r3_ops.cluster.cluster_hulls` gives each cluster's 2-D hull and height range;
4. :func:`r3_ops.cluster.merge_hulls` joins clusters whose hulls are closer than a threshold (GJK);
5. :func:`r3_ops.boxfit.fit_boxes` fits a box per merged cluster (batched gradient descent);
6. :func:`filter_vehicles` keeps the boxes that look like vehicles.

**Non-vehicle filter** (step 6, :class:`VehicleFilter`). A merged cluster is reported when all of
these hold (heights are above the local ground estimate of step 1, so slopes do not matter):

- at least ``min_points`` points (a handful of stray returns is not an object);
- its top between ``min_top_m`` and ``max_top_m`` (kerb stones and low bushes are lower than a car
  seen by a low sensor at 50 m; trees and buildings are taller than trucks); its bottom below
  ``max_bottom_m`` (tree crowns and signs float above the road);
- the fitted box within vehicle sizes: length ``min_length_m``..``max_length_m`` (cars to
  articulated trucks), width ``min_width_m``..``max_width_m``;
- the observed hull extent (before completion with the size prior) not longer than
  ``max_length_m``: walls and guard rails seen over tens of metres are not vehicles; a long thin
  hull (one face seen, thinner than ``thin_m``) longer than ``max_low_side_m`` must reach
  ``min_long_side_top_m`` (a truck's side, not a guard rail or a low wall);
- fit quality: the valid hull vertices lie within ``max_rms_m`` (RMS) of the box outline (a bush
  or a pole cluster hull does not look like a rectangle).

Non-finite points are dropped before step 1 (documented repair; the ingest already removes them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import polars as pl
import pyarrow as pa
from numba import njit

from r3_ops.boxfit import BoxFit, BoxFitConfig, fit_boxes
from r3_ops.cluster import ClusterConfig, Hulls, cluster_points
from r3_ops.ground import GroundConfig, segment_ground
from r3_ops.schemas import OBJECT_LISTS

OBJECT_COLUMNS: tuple[str, ...] = tuple(name for name in OBJECT_LISTS.names
                                        if name not in ("scenario", "frame"))
"""Columns of :func:`detect_frame`'s result (OBJECT_LISTS minus scenario and frame)."""


@dataclass(frozen=True)
class VehicleFilter:
    """What a vehicle looks like (module docstring, step 6)."""

    version: str = "1"
    min_points: int = 8
    """Fewest points of a reported object."""
    min_top_m: float = 0.6
    """Lowest acceptable top of the cluster above the local ground, m."""
    max_top_m: float = 4.5
    """Highest acceptable top above the local ground, m."""
    max_bottom_m: float = 1.0
    """Highest acceptable bottom above the local ground, m."""
    min_length_m: float = 2.0
    """Shortest fitted box, m."""
    max_length_m: float = 16.0
    """Longest fitted box and longest observed hull extent, m."""
    min_width_m: float = 1.0
    """Narrowest fitted box, m."""
    max_width_m: float = 3.2
    """Widest fitted box, m."""
    thin_m: float = 0.4
    """A hull thinner than this across the box heading shows one face, m."""
    max_low_side_m: float = 6.0
    """Longest single seen face allowed for an object lower than ``min_long_side_top_m``, m."""
    min_long_side_top_m: float = 2.0
    """Top above ground a long single-face object must reach (a truck side), m."""
    max_rms_m: float = 0.3
    """Largest RMS distance of the valid hull vertices to the box outline, m."""


@dataclass(frozen=True)
class DetectionConfig:
    """The detection stage: all steps' parameters. ``version`` covers the nested configs."""

    version: str = "1"
    ground: GroundConfig = field(default_factory=GroundConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    boxfit: BoxFitConfig = field(default_factory=BoxFitConfig)
    vehicle: VehicleFilter = field(default_factory=VehicleFilter)
    origin_xy: tuple[float, float] = (0.0, 0.0)
    """Ego origin O in the points' frame (x, y), m: the viewpoint of the occlusion rule."""


DEFAULT = DetectionConfig()
"""The project's rig: three VLP-16 Hi-Res about 0.6 m high, points in ``base_link`` (ground at z 0)."""

KITTI_HDL64E = DetectionConfig(
    ground=GroundConfig(ground_z_m=-1.73, sector_deg=1.0, range_bin_m=0.5, max_height_m=3.5),
    cluster=ClusterConfig(tolerance_m=0.5, merge_distance_m=0.5),
    vehicle=VehicleFilter(min_points=20, min_top_m=0.8),
)
"""KITTI's roof HDL-64E (64 lasers, 1.73 m high), points in its Velodyne frame (ground at -1.73 m).
Denser rings allow a finer polar grid."""


@njit(cache=True)
def _cluster_extremes(labels, values, k):
    lo = np.full(k, np.inf)
    hi = np.full(k, -np.inf)
    for i in range(labels.size):
        j = labels[i]
        v = values[i]
        if v < lo[j]:
            lo[j] = v
        if v > hi[j]:
            hi[j] = v
    return lo, hi


@njit(cache=True)
def _subset_hulls(start, xy, chosen):
    n = 0
    for j in chosen:
        n += start[j + 1] - start[j]
    new_start = np.zeros(chosen.size + 1, np.int64)
    out = np.empty((n, 2))
    h = 0
    for t in range(chosen.size):
        j = chosen[t]
        for v in range(start[j], start[j + 1]):
            out[h, 0] = xy[v, 0]
            out[h, 1] = xy[v, 1]
            h += 1
        new_start[t + 1] = h
    return new_start, out


@njit(cache=True)
def _observed_extents(start, xy, yaw):
    """Extent of each hull along and across its box heading, m."""
    k = start.size - 1
    along = np.empty(k)
    across = np.empty(k)
    for j in range(k):
        c = math.cos(yaw[j])
        s = math.sin(yaw[j])
        a_lo = np.inf
        a_hi = -np.inf
        b_lo = np.inf
        b_hi = -np.inf
        for v in range(start[j], start[j + 1]):
            a = xy[v, 0] * c + xy[v, 1] * s
            b = -xy[v, 0] * s + xy[v, 1] * c
            a_lo = min(a_lo, a)
            a_hi = max(a_hi, a)
            b_lo = min(b_lo, b)
            b_hi = max(b_hi, b)
        along[j] = a_hi - a_lo
        across[j] = b_hi - b_lo
    return along, across


def filter_vehicles(fit: BoxFit, hulls: Hulls, bottom_m: np.ndarray, top_m: np.ndarray,
                    config: VehicleFilter) -> np.ndarray:
    """Boolean mask (K,) of the fitted boxes that pass the vehicle filter (module docstring).

    ``hulls`` are the fitted clusters' hulls; ``bottom_m`` / ``top_m`` their lowest and highest
    point above the local ground, m.
    """
    along, across = _observed_extents(hulls.start, hulls.xy, fit.yaw)
    observed_long = np.maximum(along, across)
    single_face = np.minimum(along, across) < config.thin_m
    return ((hulls.point_count >= config.min_points)
            & (top_m >= config.min_top_m) & (top_m <= config.max_top_m)
            & (bottom_m <= config.max_bottom_m)
            & (fit.length >= config.min_length_m) & (fit.length <= config.max_length_m)
            & (fit.width >= config.min_width_m) & (fit.width <= config.max_width_m)
            & (observed_long <= config.max_length_m)
            & ~(single_face & (observed_long > config.max_low_side_m)
                & (top_m < config.min_long_side_top_m))
            & (fit.rms_m <= config.max_rms_m))


def _empty_objects() -> dict[str, np.ndarray]:
    return {name: np.empty(0, dtype=OBJECT_LISTS.field(name).type.to_pandas_dtype())
            for name in OBJECT_COLUMNS}


def detect_frame(xyz: np.ndarray, config: DetectionConfig = DEFAULT,
                 timings: dict[str, float] | None = None) -> dict[str, np.ndarray]:
    """Detected vehicles of one frame (points N x 3, m) as OBJECT_LISTS columns minus scenario/frame.

    Objects are numbered by increasing distance from ``config.origin_xy``. ``timings``, when
    given, accumulates seconds per step (keys ground, cluster, boxfit, filter).
    """
    import time

    clock = time.perf_counter
    t0 = clock()
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"detect_frame: expected an (N, 3) array of points, got shape {xyz.shape}")
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        xyz = xyz[finite]
    ground = segment_ground(xyz, config.ground)
    obstacles = xyz[ground.keep]
    height = ground.height_above_ground_m[ground.keep]
    t1 = clock()
    labels, hulls = cluster_points(obstacles, config.cluster)
    t2 = clock()
    k = hulls.point_count.size
    if k == 0:
        if timings is not None:
            for key, dt in (("ground", t1 - t0), ("cluster", t2 - t1), ("boxfit", 0.0), ("filter", 0.0)):
                timings[key] = timings.get(key, 0.0) + dt
        return _empty_objects()
    bottom, top = _cluster_extremes(labels, height, k)
    vf = config.vehicle
    ext = _hull_diameter_bound(hulls)
    candidate = np.flatnonzero((hulls.point_count >= vf.min_points) & (top >= vf.min_top_m)
                               & (top <= vf.max_top_m) & (bottom <= vf.max_bottom_m)
                               & (ext <= vf.max_length_m * math.sqrt(2.0)))
    start, xy = _subset_hulls(hulls.start, hulls.xy, candidate)
    chosen = Hulls(start, xy, hulls.z_min[candidate], hulls.z_max[candidate],
                   hulls.point_count[candidate])
    fit = fit_boxes(start, xy, config.boxfit, origin=config.origin_xy)
    t3 = clock()
    keep = filter_vehicles(fit, chosen, bottom[candidate], top[candidate], vf)
    idx = np.flatnonzero(keep)
    distance = np.hypot(fit.cx[idx] - config.origin_xy[0], fit.cy[idx] - config.origin_xy[1])
    idx = idx[np.argsort(distance, kind="stable")]
    result = {
        "object_index": np.arange(idx.size, dtype=np.int32),
        "cx": fit.cx[idx], "cy": fit.cy[idx], "yaw": fit.yaw[idx],
        "length": fit.length[idx], "width": fit.width[idx],
        "z_min": chosen.z_min[idx], "z_max": chosen.z_max[idx],
        "point_count": chosen.point_count[idx].astype(np.int32),
        "final_loss": fit.loss[idx], "iterations": fit.iterations[idx].astype(np.int32),
    }
    t4 = clock()
    if timings is not None:
        for key, dt in (("ground", t1 - t0), ("cluster", t2 - t1), ("boxfit", t3 - t2),
                        ("filter", t4 - t3)):
            timings[key] = timings.get(key, 0.0) + dt
    return result


def _hull_diameter_bound(hulls: Hulls) -> np.ndarray:
    """Bounding-box diagonal of each hull, m (an upper bound of its diameter)."""
    k = hulls.start.size - 1
    lo, hi = _cluster_extremes(np.repeat(np.arange(k), np.diff(hulls.start)),
                               hulls.xy[:, 0], k)
    lo_y, hi_y = _cluster_extremes(np.repeat(np.arange(k), np.diff(hulls.start)),
                                   hulls.xy[:, 1], k)
    return np.hypot(hi - lo, hi_y - lo_y)


def detect(point_clouds: pa.Table | pl.DataFrame, config: DetectionConfig = DEFAULT) -> pa.Table:
    """Detect every frame of a point-cloud table (columns scenario, frame, x, y, z at least).

    Returns an OBJECT_LISTS table sorted by scenario, frame, object_index; frames without
    detections contribute no rows.
    """
    frame = point_clouds if isinstance(point_clouds, pl.DataFrame) else pl.from_arrow(point_clouds)
    missing = {"scenario", "frame", "x", "y", "z"} - set(frame.columns)
    if missing:
        raise ValueError(f"detect: point_clouds lacks columns {sorted(missing)}")
    frame = frame.select("scenario", "frame", "x", "y", "z").sort(["scenario", "frame"],
                                                                 maintain_order=True)
    xyz = frame.select("x", "y", "z").to_numpy().astype(np.float64)
    keys = frame.select("scenario", "frame")
    bounds = keys.with_row_index("row").group_by(["scenario", "frame"], maintain_order=True).agg(
        pl.col("row").min().alias("lo"), pl.col("row").max().alias("hi"))
    parts: dict[str, list[np.ndarray]] = {name: [] for name in OBJECT_LISTS.names}
    for scenario, frame_number, lo, hi in bounds.iter_rows():
        objects = detect_frame(xyz[lo: hi + 1], config)
        n = objects["object_index"].size
        parts["scenario"].append(np.full(n, scenario, dtype=object))
        parts["frame"].append(np.full(n, frame_number, dtype=np.int32))
        for name in OBJECT_COLUMNS:
            parts[name].append(objects[name])
    columns = []
    for name in OBJECT_LISTS.names:
        values = np.concatenate(parts[name]) if parts[name] else np.empty(0)
        columns.append(pa.array(values, type=OBJECT_LISTS.field(name).type))
    return pa.Table.from_arrays(columns, schema=OBJECT_LISTS)
