"""Vehicles in a row: a cluster holding several parked cars is cut between their cabins (issue 12).

Cars parked bumper to bumper along a kerb, or side by side in a car park, are closer than the
clustering tolerance at bumper and mirror height, so Euclidean clustering joins them into one
cluster longer (or wider) than any car and lower than a van, which the vehicle filter then drops
as a hedge or a wall. At cabin height they stay apart: a car's glasshouse spans only the middle
of its length, its bonnet and boot are lower, so between the cabins of two cars in a row lie at
least a bonnet (about 0.9-1.2 m from the windscreen base to the front) and the bumper gap.

:func:`split_rows` takes each low cluster that a sensor sees from above (its top below the
sensor), clusters its *cabin band* again in bird's-eye view (``SplitConfig.cabin_tolerance_m``,
shorter than a bonnet), keeps the *roofs* among those groups (enough returns, a roof's length and
width, a car's roof height) and groups roofs closer than a parking bay's width. With two or more
groups every point of the cluster goes to the nearest roof return and the cluster becomes one
cluster per group; the rules and the classifier then judge each part as they judge any cluster.
Trucks and buses reach ``max_top_m`` or the clustering ceiling and are never cut, a van's or an
SUV's roof is one group, and a cluster whose band holds a group longer than a car (a wall's top
edge, a bus's roof) is left whole.

What it was measured on. PandaSet (roof Pandar64, kerbside parking): within 30 m 75 -> 77 of 88
vehicles found, false positives unchanged (5); the other recorded sources unchanged. The
simulator leaves 1-4 m between parked cars (:mod:`r3_ops.sim.roads`), so its clusters hold no
rows: on its urban street cast from the nine roof rigs of
:data:`r3_ops.sim.vehicle_training.TRAINING_RIGS` (seed 0, every fifth frame, within 30 m) no
vehicle is gained and 4 of 1,130 false positives are added (wall and hedge pieces). Why only clusters seen from above: a low sensor sees a wall's or a hedge's upper
band as ring stripes that enter and leave the band along its length, so that band falls apart
into roof-sized pieces; without the restriction the `small` preset (three VLP-16 0.6 m high)
gained no vehicle and 9 false positives within 30 m (980 -> 989), with it its detections are
the same as without the step. The price: a row of cars parked bumper to bumper stays one
cluster for the project's rig, which the filter drops (``tests/test_split.py``).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from r3_ops.config.perception import SplitConfig
from r3_ops.perception.clustering import Hulls, cluster_hulls, euclidean_clusters


def _extent(xy: np.ndarray, labels: np.ndarray, k: int) -> np.ndarray:
    """Bounding-box diagonal of each of the ``k`` point groups ``labels`` of ``xy`` (M, 2), m."""
    lo = np.full((k, 2), np.inf)
    hi = np.full((k, 2), -np.inf)
    np.minimum.at(lo, labels, xy)
    np.maximum.at(hi, labels, xy)
    return np.hypot(*(hi - lo).T)


def _thickness(xy: np.ndarray, labels: np.ndarray, k: int, centre: np.ndarray) -> np.ndarray:
    """Extent of each of the ``k`` point groups (centres ``centre``, (k, 2)) across its principal
    axis (bird's-eye view), m: a roof seen from above is a patch, a wall's top or a rail a line."""
    d = xy - centre[labels]
    sxx, syy, sxy = (np.bincount(labels, weights=w, minlength=k)
                     for w in (d[:, 0] ** 2, d[:, 1] ** 2, d[:, 0] * d[:, 1]))
    angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # of the principal axis
    across = -d[:, 0] * np.sin(angle[labels]) + d[:, 1] * np.cos(angle[labels])
    lo = np.full(k, np.inf)
    hi = np.full(k, -np.inf)
    np.minimum.at(lo, labels, across)
    np.maximum.at(hi, labels, across)
    return hi - lo


def split_rows(points: np.ndarray, height: np.ndarray, labels: np.ndarray, hulls: Hulls,
               top_m: np.ndarray, extent_m: np.ndarray, sensor_height_m: np.ndarray,
               ceiling_m: float, config: SplitConfig = SplitConfig()) -> tuple[np.ndarray, Hulls]:
    """Cluster labels and hulls with each cluster holding two or more separate roofs cut into one
    cluster per roof group (module docstring).

    ``points`` (N, 3) are a frame's obstacle points, m, ``height`` (N,) their heights above the
    local ground, m, ``labels`` (N,) their clusters 0..K-1 and ``hulls`` those clusters' hulls.
    Per cluster: ``top_m`` its highest point above the ground, ``extent_m`` its hull's extent
    (bounding-box diagonal) and ``sensor_height_m`` the sensor's height above its ground, m;
    ``ceiling_m`` is the clustering ceiling (``GroundConfig.max_height_m``). A cut cluster keeps
    its label for its first part, the others get new labels K, K+1, ... Returns the inputs
    themselves (``labels is`` the given array) when nothing is cut.
    """
    k = top_m.size
    tested = ((extent_m > config.min_extent_m) & (top_m < min(config.max_top_m, ceiling_m - 0.05))
              & (sensor_height_m > top_m))
    if not tested.any():
        return labels, hulls
    floor = np.maximum(config.cabin_floor_m, top_m - config.cabin_depth_m)
    band = np.flatnonzero(tested[labels] & (height >= floor[labels]))
    if band.size < 2 * config.min_cabin_points:
        return labels, hulls
    # in bird's-eye view; groups never span two clusters, which are farther apart than this
    group = euclidean_clusters(np.column_stack([points[band, :2], np.zeros(band.size)]),
                               config.cabin_tolerance_m)
    n = int(group.max()) + 1
    size = np.bincount(group, minlength=n)
    span = _extent(points[band, :2], group, n)
    centre = np.column_stack([np.bincount(group, weights=points[band, a], minlength=n)
                              for a in (0, 1)]) / size[:, None]
    thickness = _thickness(points[band, :2], group, n, centre)
    group_top = np.full(n, -np.inf)
    np.maximum.at(group_top, group, height[band])
    roof = (size >= config.min_cabin_points) & (span >= config.min_cabin_extent_m) \
        & (thickness >= config.min_roof_width_m) & (group_top >= config.min_roof_m)
    owner = labels[band[np.unique(group, return_index=True)[1]]]
    too_long = np.bincount(owner[span > config.max_cabin_extent_m], minlength=k) > 0
    vehicle = np.full(n, -1)
    cut = []
    for cluster in np.flatnonzero((np.bincount(owner[roof], minlength=k) >= 2) & ~too_long):
        roofs = np.flatnonzero((owner == cluster) & roof)
        vehicle[roofs] = _spaced_groups(centre[roofs], config.min_cabin_spacing_m)
        if vehicle[roofs].max() >= 1:
            cut.append(cluster)
    if not cut:
        return labels, hulls
    labels = _cut(points, labels, k, cut, band, vehicle[group])
    return labels, cluster_hulls(points, labels)


def _spaced_groups(centre: np.ndarray, spacing_m: float) -> np.ndarray:
    """Group 0..G-1 of each of the roofs with centres ``centre`` (R, 2): single linkage of the
    roofs less than ``spacing_m`` apart."""
    n = len(centre)
    near = np.hypot(*(centre[:, None, :] - centre[None, :, :]).transpose(2, 0, 1)) < spacing_m
    group = np.arange(n)
    for _ in range(n):  # R is a handful: the smallest index reachable spreads in R steps
        group = np.min(np.where(near, group[None, :], n), axis=1)
    return np.unique(group, return_inverse=True)[1]


def _cut(points: np.ndarray, labels: np.ndarray, k: int, cut: list[int], band: np.ndarray,
         vehicle: np.ndarray) -> np.ndarray:
    """``labels`` with the points of each cluster in ``cut`` relabelled by the group of their
    nearest roof return (bird's-eye view); ``vehicle`` is the roof group of each band point
    (-1: not on a roof). Group 0 keeps the cluster's label, the others get K, K+1, ..."""
    labels = labels.copy()
    next_label = k
    for cluster in cut:
        mine = np.flatnonzero(labels == cluster)
        anchor = (labels[band] == cluster) & (vehicle >= 0)
        _, nearest = cKDTree(points[band[anchor], :2]).query(points[mine, :2])
        part = vehicle[anchor][nearest]
        parts = int(part.max()) + 1
        labels[mine] = np.concatenate([[cluster], np.arange(next_label, next_label + parts - 1)])[part]
        next_label += parts - 1
    return labels


__all__ = ["SplitConfig", "split_rows"]
