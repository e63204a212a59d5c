"""Euclidean clustering over a voxel grid, convex hulls per cluster, GJK hull merging.

Issue 4 steps 2-4 (REFERENCE §5, detection 1-3).

**Exact Euclidean clustering.** The clusters are the connected components of the graph linking
two points when their 3-D distance is at most ``tolerance_m`` (what
``scipy.spatial.cKDTree.query_pairs`` + connected components gives). The voxel edge is
``tolerance_m / sqrt(3)`` (slightly less), so all points of one voxel are within the tolerance of
each other and a union-find runs over voxels, not points. Two voxels can only hold linked points
when their indices differ by at most 2 on every axis; for each such pair not yet in the same
component the points are compared until the first linked pair. Cost: a sort of the N points plus
about 62 neighbour look-ups per occupied voxel.

**Hulls.** A 2-D convex hull (bird's-eye view, Andrew's monotone chain, counter-clockwise, no
collinear vertices) per cluster, with the cluster's z range and point count. Hulls are stored
flat: vertices ``xy[start[k]:start[k + 1]]`` belong to cluster ``k``.

**Hull merging.** A second clustering: clusters whose hulls are closer than ``merge_distance_m``
(GJK distance, :mod:`r3_ops.perception.gjk`) are joined (connected components again), which mends vehicles
split by occlusion or by the sparse rings of a far vehicle. Candidate pairs come from a sweep over
the hulls' bounding boxes grown by the threshold.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from r3_ops.perception.gjk import _polygon_distance
from r3_ops.config.perception import ClusterConfig

_AXIS = np.int64(1 << 20)
_OFFSET = np.int64(1 << 19)


class Hulls(NamedTuple):
    """Convex hulls of K clusters in bird's-eye view."""

    start: np.ndarray
    """(K + 1,) int64 offsets into ``xy``."""
    xy: np.ndarray
    """(H, 2) float64 hull vertices, counter-clockwise per cluster, m."""
    z_min: np.ndarray
    """(K,) float64, lowest point of the cluster, m."""
    z_max: np.ndarray
    """(K,) float64, highest point, m."""
    point_count: np.ndarray
    """(K,) int64, points in the cluster."""


@njit(cache=True)
def _find(parent, i):
    root = i
    while parent[root] != root:
        root = parent[root]
    while parent[i] != root:
        nxt = parent[i]
        parent[i] = root
        i = nxt
    return root


@njit(cache=True)
def _union(parent, a, b):
    ra = _find(parent, a)
    rb = _find(parent, b)
    if ra == rb:
        return
    if ra < rb:
        parent[rb] = ra
    else:
        parent[ra] = rb


@njit(cache=True)
def _relabel(parent, n):
    """Component labels 0..K-1 numbered by their smallest member."""
    labels = np.empty(n, np.int64)
    mapping = np.full(n, -1, np.int64)
    k = 0
    for i in range(n):
        r = _find(parent, i)
        if mapping[r] < 0:
            mapping[r] = k
            k += 1
        labels[i] = mapping[r]
    return labels, k


@njit(cache=True)
def _euclidean_kernel(pts, order, sorted_keys, tolerance):
    """Union-find over voxels; ``pts`` sorted by voxel key (``order`` maps back)."""
    n = pts.shape[0]
    # voxels: runs of equal keys
    vstart_buf = np.empty(n + 1, np.int64)
    nv = 0
    for i in range(n):
        if i == 0 or sorted_keys[i] != sorted_keys[i - 1]:
            vstart_buf[nv] = i
            nv += 1
    vstart_buf[nv] = n
    vstart = vstart_buf[: nv + 1]
    vkey = np.empty(nv, np.int64)
    for v in range(nv):
        vkey[v] = sorted_keys[vstart[v]]
    # columns (ix, iy): runs of equal key // _AXIS among voxels
    ccol_buf = np.empty(nv + 1, np.int64)
    ckey_buf = np.empty(nv, np.int64)
    nc = 0
    for v in range(nv):
        col = vkey[v] // _AXIS
        if v == 0 or col != ckey_buf[nc - 1]:
            ckey_buf[nc] = col
            ccol_buf[nc] = v
            nc += 1
    ccol_buf[nc] = nv
    ckey = ckey_buf[:nc]
    cstart = ccol_buf[: nc + 1]
    tol2 = tolerance * tolerance
    parent = np.arange(nv)
    c = 0
    for v in range(nv):
        while cstart[c + 1] <= v:
            c += 1
        col = ckey[c]
        iz = vkey[v] % _AXIS
        for dx in range(0, 3):
            for dy in range(-2, 3):
                if dx == 0 and dy < 0:
                    continue
                ncol = col + dx * _AXIS + dy
                if dx == 0 and dy == 0:
                    lo_v = v + 1
                    hi_v = cstart[c + 1]
                else:
                    j = np.searchsorted(ckey, ncol)
                    if j >= nc or ckey[j] != ncol:
                        continue
                    lo_v = cstart[j]
                    hi_v = cstart[j + 1]
                for u in range(lo_v, hi_v):
                    uz = vkey[u] % _AXIS
                    if uz < iz - 2:
                        continue
                    if uz > iz + 2:
                        break
                    if _find(parent, u) == _find(parent, v):
                        continue
                    linked = False
                    for a in range(vstart[v], vstart[v + 1]):
                        for b in range(vstart[u], vstart[u + 1]):
                            dxp = pts[a, 0] - pts[b, 0]
                            dyp = pts[a, 1] - pts[b, 1]
                            dzp = pts[a, 2] - pts[b, 2]
                            if dxp * dxp + dyp * dyp + dzp * dzp <= tol2:
                                linked = True
                                break
                        if linked:
                            break
                    if linked:
                        _union(parent, u, v)
    # per-point parent: voxel root, then relabel by original point order
    point_parent = np.empty(n, np.int64)
    first_point = np.full(nv, -1, np.int64)
    for v in range(nv):
        r = _find(parent, v)
        for a in range(vstart[v], vstart[v + 1]):
            p = order[a]
            if first_point[r] < 0 or p < first_point[r]:
                first_point[r] = p
    for v in range(nv):
        r = _find(parent, v)
        for a in range(vstart[v], vstart[v + 1]):
            point_parent[order[a]] = first_point[r]
    return _relabel(point_parent, n)


@njit(cache=True)
def _voxel_keys(xyz, size):
    """Key of each point's voxel (edge ``size``): (ix * _AXIS + iy) * _AXIS + iz."""
    keys = np.empty(xyz.shape[0], np.int64)
    for i in range(xyz.shape[0]):
        ix = np.int64(math.floor(xyz[i, 0] / size)) + _OFFSET
        iy = np.int64(math.floor(xyz[i, 1] / size)) + _OFFSET
        iz = np.int64(math.floor(xyz[i, 2] / size)) + _OFFSET
        keys[i] = (ix * _AXIS + iy) * _AXIS + iz
    return keys


def euclidean_clusters(xyz: np.ndarray, tolerance_m: float) -> np.ndarray:
    """Cluster labels (N,) int64, 0..K-1, of exact Euclidean clustering at ``tolerance_m``.

    Labels are numbered in the order of each cluster's first point, so equal partitions give equal
    label arrays.
    """
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"euclidean_clusters: expected an (N, 3) array, got shape {xyz.shape}")
    if not tolerance_m > 0:
        raise ValueError(f"euclidean_clusters: tolerance_m must be positive, got {tolerance_m}")
    if xyz.shape[0] == 0:
        return np.empty(0, np.int64)
    keys = _voxel_keys(xyz, tolerance_m / math.sqrt(3.0) * (1.0 - 1e-9))
    order = np.argsort(keys, kind="stable")
    labels, _ = _euclidean_kernel(np.ascontiguousarray(xyz[order]), order, keys[order],
                                  float(tolerance_m))
    return labels


@njit(cache=True)
def _cross(ox, oy, ax, ay, bx, by):
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


@njit(cache=True)
def _group_sorted(xyz, labels, by_x, k):
    """Points grouped by cluster (counting sort), each group in (x, y) order; ``by_x`` sorts x."""
    n = labels.size
    start = np.zeros(k + 1, np.int64)
    for i in range(n):
        start[labels[i] + 1] += 1
    for j in range(k):
        start[j + 1] += start[j]
    fill = start[:-1].copy()
    px = np.empty(n)
    py = np.empty(n)
    pz = np.empty(n)
    for t in range(n):
        i = by_x[t]
        j = labels[i]
        q = fill[j]
        fill[j] += 1
        px[q] = xyz[i, 0]
        py[q] = xyz[i, 1]
        pz[q] = xyz[i, 2]
    # equal x: order by y (insertion sort within each cluster; runs are short)
    for j in range(k):
        for t in range(start[j] + 1, start[j + 1]):
            q = t
            while q > start[j] and px[q - 1] == px[q] and py[q - 1] > py[q]:
                px[q - 1], px[q] = px[q], px[q - 1]
                py[q - 1], py[q] = py[q], py[q - 1]
                pz[q - 1], pz[q] = pz[q], pz[q - 1]
                q -= 1
    return px, py, pz, start


@njit(cache=True)
def _hull_kernel(px, py, pz, start):
    """Hulls of clusters whose points are contiguous (``start`` offsets), sorted by x then y."""
    k = start.size - 1
    n = px.size
    z_min = np.full(k, np.inf)
    z_max = np.full(k, -np.inf)
    count = np.zeros(k, np.int64)
    out = np.empty((n + k, 2))
    hstart = np.zeros(k + 1, np.int64)
    hx = np.empty(2 * n + 2)
    hy = np.empty(2 * n + 2)
    ux = np.empty(n)
    uy = np.empty(n)
    h = 0
    for j in range(k):
        a = start[j]
        b = start[j + 1]
        count[j] = b - a
        u = 0
        for t in range(a, b):
            z = pz[t]
            if z < z_min[j]:
                z_min[j] = z
            if z > z_max[j]:
                z_max[j] = z
            if u == 0 or px[t] != ux[u - 1] or py[t] != uy[u - 1]:
                ux[u] = px[t]
                uy[u] = py[t]
                u += 1
        hstart[j] = h
        if u <= 2:
            for t in range(u):
                out[h, 0] = ux[t]
                out[h, 1] = uy[t]
                h += 1
            continue
        s = 0
        for t in range(u):  # lower chain
            while s >= 2 and _cross(hx[s - 2], hy[s - 2], hx[s - 1], hy[s - 1], ux[t], uy[t]) <= 0:
                s -= 1
            hx[s] = ux[t]
            hy[s] = uy[t]
            s += 1
        lower = s + 1
        for t in range(u - 2, -1, -1):  # upper chain
            while s >= lower and _cross(hx[s - 2], hy[s - 2], hx[s - 1], hy[s - 1], ux[t], uy[t]) <= 0:
                s -= 1
            hx[s] = ux[t]
            hy[s] = uy[t]
            s += 1
        s -= 1  # the last point repeats the first
        for t in range(s):
            out[h, 0] = hx[t]
            out[h, 1] = hy[t]
            h += 1
    hstart[k] = h
    return hstart, out[:h].copy(), z_min, z_max, count


def cluster_hulls(xyz: np.ndarray, labels: np.ndarray) -> Hulls:
    """Bird's-eye-view convex hull, z range and size of every cluster ``0..labels.max()``.

    A cluster of one or two distinct (x, y) positions keeps them as a degenerate hull.
    """
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    labels = np.ascontiguousarray(labels, dtype=np.int64)
    if labels.shape != (xyz.shape[0],):
        raise ValueError(f"cluster_hulls: {labels.shape[0]} labels for {xyz.shape[0]} points")
    k = int(labels.max()) + 1 if labels.size else 0
    px, py, pz, start = _group_sorted(xyz, labels, np.argsort(xyz[:, 0]), k)
    return Hulls(*_hull_kernel(px, py, pz, start))


@njit(cache=True)
def _merge_kernel(start, xy, threshold):
    k = start.size - 1
    lo = np.empty((k, 2))
    hi = np.empty((k, 2))
    for j in range(k):
        lo[j, 0] = np.inf
        lo[j, 1] = np.inf
        hi[j, 0] = -np.inf
        hi[j, 1] = -np.inf
        for t in range(start[j], start[j + 1]):
            for a in range(2):
                if xy[t, a] < lo[j, a]:
                    lo[j, a] = xy[t, a]
                if xy[t, a] > hi[j, a]:
                    hi[j, a] = xy[t, a]
    order = np.argsort(lo[:, 0])
    parent = np.arange(k)
    for ii in range(k):
        a = order[ii]
        for jj in range(ii + 1, k):
            b = order[jj]
            if lo[b, 0] > hi[a, 0] + threshold:
                break
            if lo[b, 1] > hi[a, 1] + threshold or lo[a, 1] > hi[b, 1] + threshold:
                continue
            if _find(parent, a) == _find(parent, b):
                continue
            d = _polygon_distance(xy[start[a]: start[a + 1]], xy[start[b]: start[b + 1]])
            if d < threshold:
                _union(parent, a, b)
    return _relabel(parent, k)


def merge_hulls(hulls: Hulls, merge_distance_m: float) -> np.ndarray:
    """Merged-cluster label (K,) for each hull: components of "GJK distance < merge_distance_m"."""
    labels, _ = _merge_kernel(hulls.start, hulls.xy, float(merge_distance_m))
    return labels


def cluster_points(xyz: np.ndarray, config: ClusterConfig) -> tuple[np.ndarray, Hulls]:
    """Both clustering steps on one frame's obstacle points.

    Returns the merged-cluster label of every point and the merged clusters' hulls.
    """
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    labels = euclidean_clusters(xyz, config.tolerance_m)
    if labels.size == 0:
        return labels, cluster_hulls(xyz, labels)
    first = cluster_hulls(xyz, labels)
    merged = merge_hulls(first, config.merge_distance_m)
    point_labels = merged[labels]
    # the hull of a union is the hull of the members' hull vertices
    k = int(merged.max()) + 1
    owner = merged[np.repeat(np.arange(first.point_count.size), np.diff(first.start))]
    vertices = np.column_stack([first.xy, np.zeros(len(first.xy))])
    hull = cluster_hulls(vertices, owner)
    z_min = np.full(k, np.inf)
    z_max = np.full(k, -np.inf)
    np.minimum.at(z_min, merged, first.z_min)
    np.maximum.at(z_max, merged, first.z_max)
    count = np.bincount(merged, weights=first.point_count, minlength=k).astype(np.int64)
    return point_labels, Hulls(hull.start, hull.xy, z_min, z_max, count)
