"""Vehicle detection per frame: point clouds -> object lists (REFERENCE §5, issue 4).

Pipeline, each step a function of its own module, its parameters one nested frozen config:

1. :func:`r3_ops.perception.ground.segment_ground` removes ground returns (polar grid, slope-gated);
2. :func:`r3_ops.perception.clustering.euclidean_clusters` clusters the rest exactly (voxel grid, 3-D);
3. :func:`r3_ops.perception.clustering.cluster_hulls` gives each cluster's 2-D hull and height range;
4. :func:`r3_ops.perception.clustering.merge_hulls` joins clusters whose hulls are closer than a threshold (GJK);
5. :func:`r3_ops.perception.split.split_rows` cuts a cluster of cars parked in a row (bumper to
   bumper, or side by side) between their roofs, where a sensor sees the roofs from above;
6. :func:`r3_ops.perception.boxfit.fit_boxes` fits a box per merged cluster (batched gradient descent);
7. :func:`filter_vehicles` keeps the boxes that look like vehicles;
8. :mod:`r3_ops.perception.vehicle_classifier` drops those of them a tree ensemble, trained on
   simulated streets seen by several rigs, gives a low vehicle probability (bushes, tree bases,
   wall corners the rules cannot tell from a car).

**Non-vehicle filter** (step 7, :class:`VehicleFilter`). A merged cluster is reported when all of
these hold (heights are above the local ground estimate of step 1, so slopes do not matter):

- at least ``min_points`` points (a handful of stray returns is not an object);
- its top between ``min_top_m`` and ``max_top_m`` (kerb stones and low bushes are lower than a car
  seen by a low sensor at 30 m; trees and buildings are taller than trucks); its bottom at most
  ``bottom_margin_m`` above the lowest height a laser can see at the cluster's range (guard rails,
  tree crowns and signs float above the road). That height comes from the beam layout: at range
  r the lowest return kept on an object is ``H + r tan(e)`` for the lowest laser elevation e
  whose ray is still above the ground-removal threshold there (``H``: sensor height above the
  local ground); for a low
  VLP-16 it grows to about 0.5 m at 25 m, so a fixed bottom limit would drop far vehicles. Nearer
  obstacles raise it further: behind a 0.9 m median barrier or a parked car only the upper part
  of a vehicle is seen. For each of the cluster's returns, the steepest line from the sensor over
  the obstacle points of its ``shadow_bin_deg`` azimuth bin at least ``shadow_gap_m`` nearer than
  that return gives the shadow height at the return's own range; the cluster's shadow is the
  lowest over its returns. Each return counts at its own range, not the cluster's nearest: a
  median barrier 2 m in front of an oncoming car crosses the rays to the car's far end beyond
  the car's nearest range and still hides its lower part there. (The cluster's own nearer
  returns shadow its farther ones too, but never its nearest, so the lowest is what its near
  side shows.) The cluster's expected bottom is then where the lowest laser ray passing
  over that shadow hits it (the rings of a low VLP-16 are 0.5 m apart at 21 m, so the first
  return above a 0.7 m barrier's shadow can be 0.3-0.5 m higher than the shadow). Points more than
  ``GroundConfig.max_height_m`` above the ground never reach clustering: for the project's rig
  that is 1.95 m, below the lowest tree crowns, so a crown does not join the trunk and cars
  under it; trucks keep their lower part (their ``z_max`` is then the cut height). A cluster is
  *tall* when it reaches that ceiling or when at least ``tall_fraction`` of its points lie in
  ``tall_cell_m`` bird's-eye-view cells that also hold returns above the ceiling (the sparse rings
  of a far wall may stop below the ceiling). Its top then includes those returns: higher than
  ``max_top_m`` means a wall, a building or a tree, not a truck. A tall cluster (a truck, or a
  building whose top the highest laser cannot reach) is fitted with truck priors
  (``DetectionConfig.tall_boxfit``) and kept only when it looks like a truck: two faces seen, at
  least ``min_truck_length_m`` of it observed, a box no longer than ``max_truck_length_m`` and at
  least ``min_truck_width_m`` wide. Measured on the ``small`` preset (within 30 m), tall single
  faces were facades 40 times for 2 trucks, and tall L shapes shorter than 5.5 m facade corners
  41 times for no truck, so both are dropped: a truck seen only from behind or only side-on is
  missed, the price of not reporting facades;
- the hull's own longer extent at least ``min_observed_m`` (poles and trunks are thinner);
- the fitted box within vehicle sizes: length ``min_length_m``..``max_length_m`` (cars to
  articulated trucks), width ``min_width_m``..``max_width_m``;
- the observed hull extent (before completion with the size prior) not longer than
  ``max_length_m``: walls and guard rails seen over tens of metres are not vehicles; a long thin
  hull (one face seen, thinner than ``thin_m``) longer than ``max_low_side_m`` must reach
  ``min_long_side_top_m`` (a truck's side, not a guard rail or a low wall);
- fit quality: the valid hull vertices lie within ``max_rms_m`` (RMS) of the box outline (a bush
  or a pole cluster hull does not look like a rectangle);
- its upper part (the returns within ``upper_band_m`` of its ``upper_top_rank``-th highest) at
  least ``min_upper_extent_m`` long, along or across its box: a car's roof and window line span
  most of what is seen of it, a cyclist's, a rider's or a pedestrian's upper part is one person's
  shoulders, however long the bicycle or scooter below.

Non-finite points are dropped before step 1 (documented repair; the ingest already removes them).

**Rigs and real data (issue 12).** One configuration serves every rig: :func:`rig_config` takes
the ground height, sensor height, beam layout and ego body box from a :class:`r3_ops.perception.rigs.Rig`
(returns inside the body box are dropped first). Changes measured on the recorded sources
(``r3 evaluate-lidar``): returns above the ceiling make a cluster tall only when they continue
its surface (within ``tall_gap_m`` plus the ring spacing), so a crown over a parked car does not;
reaching the ceiling makes it tall only where no laser could see above it; a tall cluster with a
laser passing over its top (so the top seen is its top) and no higher than ``max_top_m`` is
judged by the vehicle sizes (a van, truck or bus), not the facade rules; hulls longer than a car
(``max_car_length_m``) must be as high as a van; bushes are told by their interior returns, where
the sensor does not look down into the cluster (``interior_max_depression_deg``: a roof sensor
sees a nearby car's seats through its windows).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import polars as pl
import pyarrow as pa
from numba import njit

from r3_ops.perception import vehicle_classifier
from r3_ops.perception.boxfit import BoxFit, fit_boxes
from r3_ops.perception.clustering import Hulls, cluster_points
from r3_ops.perception.ground import azimuth_bin, segment_ground
from r3_ops.perception.split import split_rows
from r3_ops.core.schemas import OBJECT_LISTS
from r3_ops.core.tables import frame_starts, sorted_by_frame
from r3_ops.config.perception import DEFAULT_DETECTION as DEFAULT
from r3_ops.config.perception import VLP16_ELEVATIONS_DEG, DetectionConfig, VehicleFilter

OBJECT_COLUMNS: tuple[str, ...] = tuple(name for name in OBJECT_LISTS.names
                                        if name not in ("scenario", "frame"))
"""Columns of :func:`detect_frame`'s result (OBJECT_LISTS minus scenario and frame)."""


HDL64E_ELEVATIONS_DEG: tuple[float, ...] = tuple(
    float(e) for e in np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.33, 32)]))
"""Velodyne HDL-64E laser elevations, deg (upper block 1/3 degree apart, lower block 1/2)."""


def rig_config(rig, config: DetectionConfig = DEFAULT) -> DetectionConfig:
    """``config`` for the sensors of ``rig`` (:class:`r3_ops.perception.rigs.Rig`): where the ground is under
    the origin, the sensor height and the beam layout; every other parameter is the same for
    every rig."""
    return replace(config, ground=replace(config.ground, ground_z_m=rig.ground_z_m),
                   sensor_z_m=rig.sensor_z_m, elevations_deg=rig.elevations_deg,
                   ego_body=rig.body)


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


def lowest_visible_height(range_m: np.ndarray, sensor_height_m: np.ndarray,
                          elevations_deg: tuple[float, ...], above_m: float | np.ndarray = 0.0
                          ) -> np.ndarray:
    """Lowest height above the ground, m, at which a laser ray can hit an object ``range_m`` away
    and leave a return higher than ``above_m`` (the ground-removal threshold, or per object the
    shadow of a nearer obstacle: the lowest ray passing over it); inf where no ray does.

    ``sensor_height_m``: the sensor above the local ground there, m. Lower rays have hit the
    ground before reaching the range, or hit the object below ``above_m``.
    """
    r = np.asarray(range_m, dtype=np.float64)[:, None]
    heights = np.asarray(sensor_height_m, dtype=np.float64)[:, None] \
        + r * np.tan(np.radians(np.asarray(elevations_deg, dtype=np.float64)))[None, :]
    above = np.broadcast_to(np.asarray(above_m, dtype=np.float64), r.shape[:1])[:, None]
    return np.where(heights >= above, heights, np.inf).min(axis=1)


def filter_vehicles(fit: BoxFit, hulls: Hulls, bottom_m: np.ndarray, top_m: np.ndarray,
                    lowest_visible_m: np.ndarray, tall: np.ndarray, config: VehicleFilter) -> np.ndarray:
    """Boolean mask (K,) of the fitted boxes that pass the vehicle filter (module docstring).

    ``hulls`` are the fitted clusters' hulls; ``bottom_m`` / ``top_m`` their lowest and highest
    point above the local ground, m; ``lowest_visible_m`` the lowest visible height at their
    range (:func:`lowest_visible_height`), m; ``tall`` whether they reach the clustering ceiling.
    """
    along, across = _observed_extents(hulls.start, hulls.xy, fit.yaw)
    observed_long = np.maximum(along, across)
    single_face = np.minimum(along, across) < config.thin_m
    truck_like = (~single_face & (observed_long >= config.min_truck_length_m)
                  & (fit.length <= config.max_truck_length_m) & (fit.width >= config.min_truck_width_m))
    return ((hulls.point_count >= config.min_points)
            & (~tall | truck_like)
            & ~((observed_long > config.max_car_length_m) & (top_m < config.min_long_vehicle_top_m))
            & (observed_long >= config.min_observed_m)
            & (top_m >= config.min_top_m) & (top_m <= config.max_top_m)
            & (bottom_m <= lowest_visible_m + config.bottom_margin_m)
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
                 timings: dict[str, float] | None = None,
                 diagnostics: dict[str, np.ndarray] | None = None,
                 capture_dt_s: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Detected vehicles of one frame (points N x 3, m) as OBJECT_LISTS columns minus scenario/frame.

    Objects are numbered by increasing distance from ``config.origin_xy``. ``timings``, when
    given, accumulates seconds per step (keys ground, cluster, boxfit, filter). ``diagnostics``,
    when given, receives per fitted cluster (before the vehicle filter) its box, heights,
    observed extents, tall flag and ``kept`` (for tuning and inspection). ``capture_dt_s`` (N,),
    each point's capture time in s after the frame time (POINT_CLOUDS ``capture_dt_us`` / 1e6),
    gives every object the mean capture time of its cluster's points: where a moving vehicle's box
    is, it was then (0 without it).
    """
    clock = time.perf_counter
    t0 = clock()
    n_input = len(xyz)
    xyz, rows = _usable_points(xyz, config)
    if capture_dt_s is not None:
        capture_dt_s = np.asarray(capture_dt_s, dtype=np.float64)
        if capture_dt_s.shape != (n_input,):
            raise ValueError(f"detect_frame: capture_dt_s has shape {capture_dt_s.shape}, "
                             f"the points {(n_input, 3)}")
        capture_dt_s = capture_dt_s if rows is None else capture_dt_s[rows]
    ground = segment_ground(xyz, config.ground)
    obstacles = xyz[ground.keep]
    height = ground.height_above_ground_m[ground.keep]
    t1 = clock()
    labels, hulls = cluster_points(obstacles, config.cluster)
    k = hulls.point_count.size
    if k == 0:
        _add_timings(timings, ground=t1 - t0, cluster=clock() - t1, boxfit=0.0, filter=0.0)
        return _empty_objects()
    labels, hulls, bottom, top, ground_z, ext = _split_clusters(obstacles, height, labels, hulls, config)
    k = hulls.point_count.size
    t2 = clock()
    tall, top, ranges = _tall_clusters(xyz, ground, obstacles, height, labels, top, ground_z, config)
    vf = config.vehicle
    candidate = np.flatnonzero((hulls.point_count >= vf.min_points) & (top >= vf.min_top_m)
                               & (top <= vf.max_top_m)
                               & (ext <= vf.max_length_m * math.sqrt(2.0)))
    start, xy = _subset_hulls(hulls.start, hulls.xy, candidate)
    chosen = Hulls(start, xy, hulls.z_min[candidate], hulls.z_max[candidate],
                   hulls.point_count[candidate])
    tall_chosen = tall[candidate]
    fit = _fit_candidate_boxes(start, xy, tall_chosen, config)
    t3 = clock()
    near = _nearest_range(start, xy, config.origin_xy)
    lowest = _lowest_visible(obstacles, height, ranges, labels, candidate, near,
                             config.sensor_z_m - ground_z[candidate], config)
    keep = filter_vehicles(fit, chosen, bottom[candidate], top[candidate], lowest, tall_chosen, vf)
    below = height < vf.interior_below_m
    interior = _interior_fraction(obstacles[below], labels[below], k, candidate, fit, vf.interior_depth_m)
    looking_down = _depression_deg(config.sensor_z_m - ground_z[candidate], top[candidate], near)
    keep &= (interior <= vf.max_interior_fraction) | (looking_down > vf.interior_max_depression_deg)
    upper = _upper_extent(obstacles, height, labels, k, candidate, fit.cx, fit.cy, fit.yaw,
                          vf.upper_top_rank, vf.upper_band_m)
    keep &= upper >= vf.min_upper_extent_m
    along, across = _observed_extents(start, xy, fit.yaw)
    measured = dict(
        cx=fit.cx, cy=fit.cy, yaw=fit.yaw, length=fit.length, width=fit.width, rms_m=fit.rms_m,
        point_count=chosen.point_count, bottom_m=bottom[candidate], top_m=top[candidate],
        lowest_visible_m=lowest, range_m=near, observed_along_m=along,
        observed_across_m=across, tall=tall_chosen, interior_fraction=interior,
        upper_extent_m=upper)
    probability = _vehicle_probability(measured, keep, config)
    keep &= probability >= _probability_threshold(vf)
    if diagnostics is not None:
        diagnostics.update(**measured, vehicle_probability=probability, kept=keep)
    when = np.zeros(candidate.size) if capture_dt_s is None else \
        _mean_by_cluster(labels, capture_dt_s[ground.keep], k)[candidate]
    result = _objects(fit, chosen, keep, config.origin_xy, when)
    _add_timings(timings, ground=t1 - t0, cluster=t2 - t1, boxfit=t3 - t2, filter=clock() - t3)
    return result


def _split_clusters(obstacles: np.ndarray, height: np.ndarray, labels: np.ndarray, hulls: Hulls,
                    config: DetectionConfig) -> tuple:
    """The clusters after :func:`r3_ops.perception.split.split_rows` (parked cars in a row cut
    between their roofs) with their measures (:func:`_measures`): ``labels, hulls, bottom, top,
    ground_z, extent``."""
    measures = _measures(obstacles, height, labels, hulls)
    _, top, ground_z, extent = measures
    cut, hulls = split_rows(obstacles, height, labels, hulls, top, extent,
                            config.sensor_z_m - ground_z, config.ground.max_height_m, config.split)
    if cut is not labels:
        labels, measures = cut, _measures(obstacles, height, cut, hulls)
    return labels, hulls, *measures


def _measures(obstacles: np.ndarray, height: np.ndarray, labels: np.ndarray, hulls: Hulls) -> tuple:
    """Per cluster: lowest and highest point above the ground, lowest local ground height (z) and
    the hull's extent (bounding-box diagonal), m."""
    k = hulls.point_count.size
    bottom, top = _cluster_extremes(labels, height, k)
    ground_z, _ = _cluster_extremes(labels, obstacles[:, 2] - height, k)
    return bottom, top, ground_z, _hull_diameter_bound(hulls)


def _lowest_visible(obstacles: np.ndarray, height: np.ndarray, ranges: np.ndarray,
                    labels: np.ndarray, candidate: np.ndarray, near: np.ndarray,
                    sensor_height_m: np.ndarray, config: DetectionConfig) -> np.ndarray:
    """Per candidate, the lowest height above its ground a return on it can have, m: the lowest
    ray over the ground-removal threshold and, behind a nearer obstacle, the lowest ray over that
    obstacle's shadow (module docstring)."""
    threshold = config.ground.height_threshold_m
    lowest = lowest_visible_height(near, sensor_height_m, config.elevations_deg, threshold)
    if candidate.size == 0:
        return lowest
    shadow = _occluder_shadow(obstacles, height, ranges, labels, candidate, config)
    over = lowest_visible_height(near, sensor_height_m, config.elevations_deg,
                                 np.maximum(threshold, shadow))
    return np.maximum(lowest, np.where(np.isfinite(over), over, shadow))


def _mean_by_cluster(labels: np.ndarray, values: np.ndarray, k: int) -> np.ndarray:
    """Mean of ``values`` over each of the ``k`` clusters' points (0 for an empty one)."""
    return np.bincount(labels, weights=values, minlength=k) / np.maximum(
        np.bincount(labels, minlength=k), 1)


def _depression_deg(sensor_height_m: np.ndarray, top_m: np.ndarray, range_m: np.ndarray) -> np.ndarray:
    """Angle below the horizontal of the line from the sensor to a cluster's top at its nearest
    range, deg (negative when the top is above the sensor)."""
    return np.degrees(np.arctan2(sensor_height_m - top_m, np.maximum(range_m, 0.1)))


def _vehicle_probability(measured: dict[str, np.ndarray], keep: np.ndarray,
                         config: DetectionConfig) -> np.ndarray:
    """The classifier's vehicle probability of the candidates the rules ``keep`` (1 for the
    others, and for all when the classifier is off)."""
    probability = np.ones(keep.size)
    if config.vehicle.min_vehicle_probability == 0 or not keep.any():
        return probability
    rows = np.flatnonzero(keep)
    features = vehicle_classifier.candidate_features(
        {name: np.asarray(values)[rows] for name, values in measured.items()},
        config.sensor_z_m - config.ground.ground_z_m)
    probability[rows] = vehicle_classifier.load(config.vehicle.classifier_file).probability(features)
    return probability


def _probability_threshold(config: VehicleFilter) -> float:
    """``config.min_vehicle_probability``, or the trees' own threshold when it is None."""
    if config.min_vehicle_probability is None:
        return vehicle_classifier.load(config.classifier_file).min_probability
    return config.min_vehicle_probability


def _add_timings(timings: dict[str, float] | None, **seconds: float) -> None:
    if timings is not None:
        for key, dt in seconds.items():
            timings[key] = timings.get(key, 0.0) + dt


def _usable_points(xyz: np.ndarray, config: DetectionConfig) -> tuple[np.ndarray, np.ndarray | None]:
    """The frame's finite points outside the ego body box, float64 (N, 3), and the input rows
    they came from (None when every row is kept)."""
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"detect_frame: expected an (N, 3) array of points, got shape {xyz.shape}")
    if xyz.dtype not in (np.float32, np.float64):
        xyz = xyz.astype(np.float64)
    body = np.asarray(config.ego_body if config.ego_body is not None else _NO_BODY, dtype=np.float64)
    out, rows = _usable_copy(xyz, body)
    if rows.size == xyz.shape[0]:
        return out, None
    return out, rows


_NO_BODY = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
"""An empty ego body box (no point lies strictly inside it)."""


@njit(cache=True)
def _usable_copy(xyz, body):
    """The rows of ``xyz`` that are finite and not strictly inside the box ``body`` = (x0, x1, y0,
    y1, z0, z1), as a float64 copy, and their row numbers (one pass: the conversion, the test
    and the compaction)."""
    n = xyz.shape[0]
    out = np.empty((n, 3))
    rows = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        x, y, z = np.float64(xyz[i, 0]), np.float64(xyz[i, 1]), np.float64(xyz[i, 2])
        inside = (body[0] < x < body[1]) and (body[2] < y < body[3]) and (body[4] < z < body[5])
        if math.isfinite(x) and math.isfinite(y) and math.isfinite(z) and not inside:
            out[m, 0], out[m, 1], out[m, 2] = x, y, z
            rows[m] = i
            m += 1
    return out[:m], rows[:m]


def _tall_clusters(xyz: np.ndarray, ground, obstacles: np.ndarray, height: np.ndarray,
                   labels: np.ndarray, top: np.ndarray, ground_z: np.ndarray,
                   config: DetectionConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which clusters are taller than the clustering ceiling, their tops raised to the returns
    above it that continue their surface (``ground_z``: each cluster's lowest local ground
    height, m), and every obstacle point's horizontal range from the origin, m."""
    ceiling = config.ground.max_height_m
    tangents = np.tan(np.radians(np.sort(np.asarray(config.elevations_deg, dtype=np.float64))))
    covered, high_top, near_all, ranges = _above_ceiling(
        obstacles, height, labels, top.size, xyz, ground.height_above_ground_m,
        ~ground.keep & ~ground.is_ground, config.vehicle.tall_cell_m, config.sensor_z_m,
        float(config.origin_xy[0]), float(config.origin_xy[1]), ceiling, config.vehicle.tall_gap_m,
        tangents)
    # at the ceiling with no laser able to see above it there: tall (a truck at close range)
    sensor_k = config.sensor_z_m - ground_z
    highest_ray = sensor_k + near_all * math.tan(math.radians(max(config.elevations_deg)))
    blind_above = highest_ray <= ceiling + config.vehicle.tall_gap_m
    tall = ((top >= ceiling - 0.05) & blind_above) | (covered >= config.vehicle.tall_fraction)
    top = np.where(tall, np.maximum(top, high_top), top)
    # a tall cluster with a laser passing over its top (the top seen is its top, not the highest
    # ring's reach) and no higher than a vehicle (max_top_m) has a known height: a truck, bus or
    # van, judged by the vehicle sizes
    known_top = highest_ray >= top + config.vehicle.tall_gap_m
    tall = tall & ~(known_top & (top <= config.vehicle.max_top_m))
    return tall, top, ranges


def _fit_candidate_boxes(start: np.ndarray, xy: np.ndarray, tall: np.ndarray,
                         config: DetectionConfig) -> BoxFit:
    """Boxes of the candidate hulls: the car-sized prior, the truck prior for tall ones."""
    fit = fit_boxes(start, xy, config.boxfit, origin=config.origin_xy)
    if tall.any():
        rows = np.flatnonzero(tall)
        tall_start, tall_xy = _subset_hulls(start, xy, rows)
        tall_fit = fit_boxes(tall_start, tall_xy, config.tall_boxfit, origin=config.origin_xy)
        fit = BoxFit(*[_put(a, rows, b) for a, b in zip(fit, tall_fit)])
    return fit


def _objects(fit: BoxFit, chosen: Hulls, keep: np.ndarray, origin_xy,
             capture_dt_s: np.ndarray) -> dict[str, np.ndarray]:
    """OBJECT_LISTS columns of the kept boxes, nearest first (``capture_dt_s`` per candidate)."""
    idx = np.flatnonzero(keep)
    distance = np.hypot(fit.cx[idx] - origin_xy[0], fit.cy[idx] - origin_xy[1])
    idx = idx[np.argsort(distance, kind="stable")]
    return {
        "object_index": np.arange(idx.size, dtype=np.int32),
        "cx": fit.cx[idx], "cy": fit.cy[idx], "yaw": fit.yaw[idx],
        "length": fit.length[idx], "width": fit.width[idx],
        "z_min": chosen.z_min[idx], "z_max": chosen.z_max[idx], "capture_dt_s": capture_dt_s[idx],
        "point_count": chosen.point_count[idx].astype(np.int32),
        "final_loss": fit.loss[idx], "iterations": fit.iterations[idx].astype(np.int32),
    }


def _interior_fraction(points: np.ndarray, labels: np.ndarray, k: int, candidate: np.ndarray,
                       fit: BoxFit, depth_m: float) -> np.ndarray:
    """Per candidate: the fraction of its points farther than ``depth_m`` inside its box from the
    box outline (bird's-eye view). A vehicle's returns lie on its body panels; a laser ray goes
    deep into foliage, so a bush or a hedge fills its box."""
    position = np.full(k, -1, np.int64)
    position[candidate] = np.arange(candidate.size)
    q = position[labels]
    mine = q >= 0
    q = q[mine]
    dx = points[mine, 0] - fit.cx[q]
    dy = points[mine, 1] - fit.cy[q]
    c, s = np.cos(fit.yaw[q]), np.sin(fit.yaw[q])
    u = np.abs(c * dx + s * dy)
    v = np.abs(-s * dx + c * dy)
    depth = np.minimum(fit.length[q] / 2 - u, fit.width[q] / 2 - v)
    deep = np.bincount(q, weights=depth > depth_m, minlength=candidate.size)
    return deep / np.maximum(np.bincount(q, minlength=candidate.size), 1)


@njit(cache=True)
def _upper_extent(points, height, labels, k, candidate, cx, cy, yaw, rank, band_m):
    """Per candidate: the longer extent (along or across its box) of its returns within
    ``band_m`` of its ``rank``-th highest return, m (module docstring, ``min_upper_extent_m``)."""
    position = np.full(k, -1, np.int64)
    for c in range(candidate.size):
        position[candidate[c]] = c
    n = candidate.size
    top = np.full((n, rank), -np.inf)
    for i in range(labels.size):
        c = position[labels[i]]
        if c < 0:
            continue
        row = top[c]
        h = height[i]
        if h > row[rank - 1]:  # keep each candidate's ``rank`` highest, descending
            j = rank - 1
            while j > 0 and row[j - 1] < h:
                row[j] = row[j - 1]
                j -= 1
            row[j] = h
    lo = np.full((n, 2), np.inf)
    hi = np.full((n, 2), -np.inf)
    cut = np.empty(n)
    cosine = np.cos(yaw)
    sine = np.sin(yaw)
    for c in range(n):
        cut[c] = (top[c, rank - 1] if np.isfinite(top[c, rank - 1]) else top[c, 0]) - band_m
    for i in range(labels.size):
        c = position[labels[i]]
        if c < 0 or height[i] < cut[c]:
            continue
        dx = points[i, 0] - cx[c]
        dy = points[i, 1] - cy[c]
        co, si = cosine[c], sine[c]
        u = co * dx + si * dy
        v = -si * dx + co * dy
        lo[c, 0] = min(lo[c, 0], u)
        hi[c, 0] = max(hi[c, 0], u)
        lo[c, 1] = min(lo[c, 1], v)
        hi[c, 1] = max(hi[c, 1], v)
    out = np.zeros(n)
    for c in range(n):
        if hi[c, 0] >= lo[c, 0]:
            out[c] = max(hi[c, 0] - lo[c, 0], hi[c, 1] - lo[c, 1])
    return out


def _put(values: np.ndarray, rows: np.ndarray, replacement: np.ndarray) -> np.ndarray:
    out = values.copy()
    out[rows] = replacement
    return out


def _occluder_shadow(points: np.ndarray, height: np.ndarray, ranges: np.ndarray,
                     labels: np.ndarray, candidate: np.ndarray,
                     config: DetectionConfig) -> np.ndarray:
    """Lowest height each candidate can be seen at above nearer obstacles (median barriers, cars
    in front), m above ground (``ranges``: each point's horizontal range from the origin, m)."""
    n_bins = int(round(360.0 / config.vehicle.shadow_bin_deg))
    bins, sensor_h, slopes, key = _shadow_inputs(
        points, height, ranges, float(config.origin_xy[0]), float(config.origin_xy[1]),
        config.sensor_z_m, n_bins)
    order = np.argsort(key)  # by bin, then range
    return _shadow_heights(order, bins, ranges, slopes, labels, sensor_h, candidate, n_bins,
                           config.vehicle.shadow_gap_m)


@njit(cache=True)
def _shadow_inputs(points, height, ranges, ox, oy, sensor_z, n_bins):
    """Per obstacle point (horizontal ``ranges`` given, m): azimuth bin, sensor height above the
    local ground (m), slope of the line from the sensor to the point, and a sort key (bin,
    range)."""
    n = points.shape[0]
    bins = np.empty(n, np.int64)
    sensor_h = np.empty(n)
    slopes = np.empty(n)
    key = np.empty(n)
    for i in range(n):
        dx = points[i, 0] - ox
        dy = points[i, 1] - oy
        bins[i] = azimuth_bin(dx, dy, n_bins)
        sensor_h[i] = sensor_z - (points[i, 2] - height[i])
        slopes[i] = (height[i] - sensor_h[i]) / max(ranges[i], 0.1)
        key[i] = bins[i] * 1.0e4 + min(ranges[i], 9.0e3)
    return bins, sensor_h, slopes, key


@njit(cache=True)
def _cell_key(x, y, cell_m):
    return ((np.int64(math.floor(x / cell_m)) + (1 << 20)) * (1 << 21)
            + np.int64(math.floor(y / cell_m)) + (1 << 20))


@njit(cache=True)
def _ring_spacing(range_m, rise_m, tangents):
    """Vertical distance between the two laser rings (elevation ``tangents``, sorted) bracketing
    a height ``rise_m`` above the sensor at horizontal range ``range_m``, m (the largest gap a
    surface's returns can show)."""
    if tangents.size < 2:
        return 0.0
    r = max(range_m, 0.1)
    i = min(max(np.searchsorted(tangents, rise_m / r), 1), tangents.size - 1)
    return r * (tangents[i] - tangents[i - 1])


@njit(cache=True)
def _above_ceiling(points, point_height, labels, k, xyz, xyz_height, high_mask, cell_m, sensor_z,
                   ox, oy, ceiling, tall_gap, tangents):
    """Per cluster: the fraction of its points whose bird's-eye-view cell (``cell_m``) also holds
    points above the clustering ceiling (the finite rows of ``xyz`` in ``high_mask``, heights
    ``xyz_height``) that start at most a gap above the cell's highest obstacle point (a surface
    continuing upwards, not a crown floating over a roof), the highest of those points (m above
    ground, -inf if none), the cluster's nearest horizontal range from (``ox``, ``oy``), m,
    and every point's horizontal range from there, m. The gap is ``tall_gap`` plus the ring
    spacing at the point (:func:`_ring_spacing`)."""
    n = points.shape[0]
    high = np.empty(xyz.shape[0], np.int64)
    m = 0
    for i in range(xyz.shape[0]):
        if high_mask[i] and math.isfinite(xyz_height[i]):
            high[m] = i
            m += 1
    near = np.full(k, np.inf)
    ranges = np.empty(n)
    for i in range(n):
        ranges[i] = math.hypot(points[i, 0] - ox, points[i, 1] - oy)
        if ranges[i] < near[labels[i]]:
            near[labels[i]] = ranges[i]
    fraction = np.zeros(k)
    high_top = np.full(k, -np.inf)
    if m == 0 or k == 0:
        return fraction, high_top, near, ranges
    # cells holding high returns, with their lowest and highest return
    keys = np.empty(m, np.int64)
    for t in range(m):
        keys[t] = _cell_key(xyz[high[t], 0], xyz[high[t], 1], cell_m)
    order = np.argsort(keys)
    cell_key = np.empty(m, np.int64)
    cell_top = np.empty(m)
    cell_bottom = np.empty(m)
    cells = 0
    for t in range(m):
        i = order[t]
        h = xyz_height[high[i]]
        if cells == 0 or keys[i] != cell_key[cells - 1]:
            cell_key[cells] = keys[i]
            cell_top[cells] = h
            cell_bottom[cells] = h
            cells += 1
        else:
            cell_top[cells - 1] = max(cell_top[cells - 1], h)
            cell_bottom[cells - 1] = min(cell_bottom[cells - 1], h)
    cell_key = cell_key[:cells]
    # the highest obstacle point of each such cell
    cell_of = np.full(n, -1, np.int64)
    obstacle_top = np.full(cells, -np.inf)
    for i in range(n):
        key = _cell_key(points[i, 0], points[i, 1], cell_m)
        j = np.searchsorted(cell_key, key)
        if j < cells and cell_key[j] == key:
            cell_of[i] = j
            obstacle_top[j] = max(obstacle_top[j], point_height[i])
    count = np.zeros(k)
    for i in range(n):
        count[labels[i]] += 1.0
        j = cell_of[i]
        if j < 0:
            continue
        sensor_h = sensor_z - (points[i, 2] - point_height[i])
        gap = tall_gap + _ring_spacing(ranges[i], ceiling - sensor_h, tangents)
        if cell_bottom[j] - obstacle_top[j] <= gap:
            fraction[labels[i]] += 1.0
            high_top[labels[i]] = max(high_top[labels[i]], cell_top[j])
    for c in range(k):
        fraction[c] /= max(count[c], 1.0)
    return fraction, high_top, near, ranges


@njit(cache=True)
def _shadow_heights(order, bins, ranges, slopes, labels, point_sensor_h, chosen, n_bins, gap):
    """Per chosen cluster: the lowest height above ground it can be seen at behind the obstacle
    points nearer to the sensor (their shadow), m: for each of its points, the line over the
    steepest obstacle of its azimuth bin at least ``gap`` nearer than the point, evaluated at the
    point's range; the minimum over its points."""
    n = order.size
    start = np.zeros(n_bins + 1, np.int64)
    for t in range(n):
        start[bins[order[t]] + 1] += 1
    for b in range(n_bins):
        start[b + 1] += start[b]
    sorted_r = np.empty(n)
    prefix = np.empty(n)
    for b in range(n_bins):
        best = -np.inf
        for t in range(start[b], start[b + 1]):
            i = order[t]
            sorted_r[t] = ranges[i]
            if slopes[i] > best:
                best = slopes[i]
            prefix[t] = best
    position = np.full(labels.max() + 1 if labels.size else 0, -1, np.int64)
    for q in range(chosen.size):
        position[chosen[q]] = q
    out = np.full(chosen.size, np.inf)
    for i in range(labels.size):
        q = position[labels[i]]
        if q < 0:
            continue
        b = bins[i]
        limit = ranges[i] - gap
        lo = start[b]
        hi = start[b + 1]
        # last occluder nearer than the limit
        a, c = lo, hi
        while a < c:
            m = (a + c) // 2
            if sorted_r[m] < limit:
                a = m + 1
            else:
                c = m
        shadow = 0.0
        if a > lo:
            shadow = max(0.0, point_sensor_h[i] + ranges[i] * prefix[a - 1])
        if shadow < out[q]:
            out[q] = shadow
    return out


def _nearest_range(start: np.ndarray, xy: np.ndarray, origin: tuple[float, float]) -> np.ndarray:
    """Horizontal distance from the origin to each hull's nearest vertex, m."""
    k = start.size - 1
    r = np.hypot(xy[:, 0] - origin[0], xy[:, 1] - origin[1])
    return _cluster_extremes(np.repeat(np.arange(k), np.diff(start)), r, k)[0]


def _hull_diameter_bound(hulls: Hulls) -> np.ndarray:
    """Bounding-box diagonal of each hull, m (an upper bound of its diameter)."""
    k = hulls.start.size - 1
    lo, hi = _cluster_extremes(np.repeat(np.arange(k), np.diff(hulls.start)),
                               hulls.xy[:, 0], k)
    lo_y, hi_y = _cluster_extremes(np.repeat(np.arange(k), np.diff(hulls.start)),
                                   hulls.xy[:, 1], k)
    return np.hypot(hi - lo, hi_y - lo_y)


def detect(point_clouds: pa.Table | pl.DataFrame, config: DetectionConfig = DEFAULT) -> pa.Table:
    """Detect every frame of a point-cloud table (columns scenario, frame, x, y, z at least; with
    ``capture_dt_us`` each object carries its points' mean capture time, ``capture_dt_s``).

    Returns an OBJECT_LISTS table sorted by scenario, frame, object_index; frames without
    detections contribute no rows.
    """
    frame = point_clouds if isinstance(point_clouds, pl.DataFrame) else pl.from_arrow(point_clouds)
    missing = {"scenario", "frame", "x", "y", "z"} - set(frame.columns)
    if missing:
        raise ValueError(f"detect: point_clouds lacks columns {sorted(missing)}")
    timed = "capture_dt_us" in frame.columns
    frame = sorted_by_frame(frame.select("scenario", "frame", "x", "y", "z",
                                         *(["capture_dt_us"] if timed else [])))
    xyz = frame.select("x", "y", "z").to_numpy().astype(np.float64)
    when = frame["capture_dt_us"].to_numpy().astype(np.float64) * 1e-6 if timed else None
    starts = frame_starts(frame)
    scenarios = frame["scenario"].gather(starts[:-1]).to_list()
    numbers = frame["frame"].to_numpy()[starts[:-1]]
    parts: dict[str, list[np.ndarray]] = {name: [] for name in OBJECT_LISTS.names}
    for scenario, frame_number, lo, hi in zip(scenarios, numbers, starts[:-1], starts[1:]):
        objects = detect_frame(xyz[lo:hi], config,
                               capture_dt_s=None if when is None else when[lo:hi])
        n = objects["object_index"].size
        parts["scenario"].append(np.full(n, scenario, dtype=object))
        parts["frame"].append(np.full(n, frame_number, dtype=np.int32))
        for name in OBJECT_COLUMNS:
            parts[name].append(objects[name])
    columns = []
    for name in OBJECT_LISTS.names:
        kind = OBJECT_LISTS.field(name).type
        columns.append(pa.array(np.concatenate(parts[name]), type=kind) if parts[name]
                       else pa.array([], type=kind))
    return pa.Table.from_arrays(columns, schema=OBJECT_LISTS)
