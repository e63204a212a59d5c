"""Gilbert-Johnson-Keerthi distance between convex polygons (issue 4 step 4).

GJK works on the Minkowski difference ``A - B`` without building it: its support point in a
direction ``d`` is ``support_A(d) - support_B(-d)``. Starting from any point of ``A - B``, each
iteration adds the support point in the direction of the origin to a simplex (point, segment,
triangle), replaces the simplex by the smallest sub-simplex holding its point closest to the
origin, and stops when the support point brings no progress (van den Bergen's criterion
``|v|^2 - v.w <= eps |v|^2``, ``eps = 1e-12``) or when the triangle contains the origin
(the polygons overlap: distance 0). For polygons this ends after finitely many steps with the
exact closest feature pair, so the result equals an exact polygon distance to rounding.

Inputs are the vertices of each polygon in any order (only their convex hull matters); a point or
a segment is a valid polygon.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_EPS_REL = 1e-12
_EPS_ZERO = 1e-30


@njit(cache=True)
def _support(p, dx, dy):
    best = -np.inf
    bi = 0
    for i in range(p.shape[0]):
        d = p[i, 0] * dx + p[i, 1] * dy
        if d > best:
            best = d
            bi = i
    return p[bi, 0], p[bi, 1]


@njit(cache=True)
def _segment_closest(ax, ay, bx, by):
    """Closest point to the origin on segment ab and its parameter t in [0, 1]."""
    ex = bx - ax
    ey = by - ay
    ee = ex * ex + ey * ey
    if ee <= 0.0:
        return ax, ay, 0.0
    t = -(ax * ex + ay * ey) / ee
    if t <= 0.0:
        return ax, ay, 0.0
    if t >= 1.0:
        return bx, by, 1.0
    return ax + t * ex, ay + t * ey, t


@njit(cache=True)
def _reduce(sx, sy, m):
    """Replace the simplex by the sub-simplex closest to the origin; return (m, vx, vy)."""
    if m == 1:
        return 1, sx[0], sy[0]
    if m == 2:
        vx, vy, t = _segment_closest(sx[0], sy[0], sx[1], sy[1])
        if t <= 0.0:
            return 1, sx[0], sy[0]
        if t >= 1.0:
            sx[0] = sx[1]
            sy[0] = sy[1]
            return 1, sx[0], sy[0]
        return 2, vx, vy
    # triangle
    ax, ay, bx, by, cx, cy = sx[0], sy[0], sx[1], sy[1], sx[2], sy[2]
    area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    scale = max(abs(bx - ax) + abs(by - ay), abs(cx - ax) + abs(cy - ay))
    if abs(area) > 1e-14 * scale * scale:
        c1 = ax * by - ay * bx
        c2 = bx * cy - by * cx
        c3 = cx * ay - cy * ax
        if (c1 >= 0 and c2 >= 0 and c3 >= 0) or (c1 <= 0 and c2 <= 0 and c3 <= 0):
            return 3, 0.0, 0.0
    best = np.inf
    bi = 0
    bt = 0.0
    bvx = 0.0
    bvy = 0.0
    for e in range(3):
        i = e
        j = (e + 1) % 3
        vx, vy, t = _segment_closest(sx[i], sy[i], sx[j], sy[j])
        d = vx * vx + vy * vy
        if d < best:
            best = d
            bi = e
            bt = t
            bvx = vx
            bvy = vy
    i = bi
    j = (bi + 1) % 3
    px, py, qx, qy = sx[i], sy[i], sx[j], sy[j]
    if bt <= 0.0:
        sx[0], sy[0] = px, py
        return 1, bvx, bvy
    if bt >= 1.0:
        sx[0], sy[0] = qx, qy
        return 1, bvx, bvy
    sx[0], sy[0], sx[1], sy[1] = px, py, qx, qy
    return 2, bvx, bvy


@njit(cache=True)
def _polygon_distance(a, b):
    sx = np.empty(3)
    sy = np.empty(3)
    vx = a[0, 0] - b[0, 0]
    vy = a[0, 1] - b[0, 1]
    sx[0] = vx
    sy[0] = vy
    m = 1
    for _ in range(4 * (a.shape[0] + b.shape[0]) + 16):
        vv = vx * vx + vy * vy
        if vv <= _EPS_ZERO:
            return 0.0
        ax, ay = _support(a, -vx, -vy)
        bx, by = _support(b, vx, vy)
        wx = ax - bx
        wy = ay - by
        if vv - (vx * wx + vy * wy) <= _EPS_REL * vv:
            break
        duplicate = False
        for t in range(m):
            if sx[t] == wx and sy[t] == wy:
                duplicate = True
        if duplicate:
            break
        sx[m] = wx
        sy[m] = wy
        m += 1
        m, vx, vy = _reduce(sx, sy, m)
        if m == 3:
            return 0.0
    return math.sqrt(vx * vx + vy * vy)


def gjk_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Distance, m, between the convex hulls of vertex sets ``a`` (n x 2) and ``b`` (m x 2).

    0 when they touch or overlap.
    """
    a = np.ascontiguousarray(a, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or b.ndim != 2 or b.shape[1] != 2 or not len(a) or not len(b):
        raise ValueError(f"gjk_distance: expected two non-empty (n, 2) vertex arrays, got shapes "
                         f"{a.shape} and {b.shape}")
    return float(_polygon_distance(a, b))


@njit(cache=True)
def _pair_kernel(start, xy, pairs):
    out = np.empty(pairs.shape[0])
    for p in range(pairs.shape[0]):
        i = pairs[p, 0]
        j = pairs[p, 1]
        out[p] = _polygon_distance(xy[start[i]: start[i + 1]], xy[start[j]: start[j + 1]])
    return out


def gjk_distances(start: np.ndarray, xy: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Distances (P,) between polygon pairs ``pairs`` (P x 2 indices) of a flat polygon set.

    Polygon ``k`` has vertices ``xy[start[k]:start[k + 1]]`` (the layout of
    :class:`r3_ops.perception.clustering.Hulls`).
    """
    return _pair_kernel(np.ascontiguousarray(start, dtype=np.int64),
                        np.ascontiguousarray(xy, dtype=np.float64),
                        np.ascontiguousarray(pairs, dtype=np.int64).reshape(-1, 2))
