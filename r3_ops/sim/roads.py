"""Road networks of the simulator: FMTC-like test track, urban grid, highway (REFERENCE §4).

World frame: local metres, x east, y north, z up. A road network holds

- *paths*: polylines sampled every ``step_m`` (built from straight and arc segments), with
  interpolated poses and a projection of world points to path coordinates (s along, d left);
- *routes*: a path plus the lateral offsets of its lane centres (d, m, ascending = right to left),
  the paths vehicles drive along;
- *carriageways*: paved surfaces around a path (half width, painted lines) that shape the ground:
  road crown inside, curb and sidewalk or embankment outside, a gentle terrain slope everywhere;
- static clutter (guard rails, walls, poles, trees) as Scene boxes and cylinders, and parked cars;
- intersections with traffic lights (a fixed-time cycle per intersection).

The ground is produced on demand as a local :class:`~r3_ops.sim.scene.Heightmap` window around the
ego (:meth:`RoadNetwork.ground_window`), so long highway scenarios stay bounded in memory.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq
from scipy.spatial import cKDTree

from r3_ops.sim.scene import Heightmap, Material
from r3_ops.sim.street import (Walkers, add_barriers, add_bike_racks, add_bollards, add_garden_wall, add_hedge,
                               add_shrubs, add_signs,
                               add_walkers)
from r3_ops.core.categories import VEHICLE_CLASSES
from r3_ops.sim.vehicles import draw_size, vehicle_parts
from r3_ops.config.sim import ROADS, RoadConfig

GREEN, AMBER, RED = 0, 1, 2
"""Traffic light states returned by :meth:`RoadNetwork.light_state`."""


class Path:
    """A polyline sampled every ~``step`` metres, with cumulative arc length ``s``.

    Closed paths wrap ``s`` modulo their length.
    """

    def __init__(self, xy: np.ndarray, closed: bool = False) -> None:
        xy = np.asarray(xy, dtype=np.float64)
        if closed and np.hypot(*(xy[-1] - xy[0])) < 1e-6:
            xy = xy[:-1]
        self.xy = xy
        self.closed = closed
        seg = np.diff(np.vstack([xy, xy[:1]]) if closed else xy, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.s = np.concatenate([[0.0], np.cumsum(seg_len)])[: len(xy)]
        self.length = float(np.sum(seg_len)) if closed else float(self.s[-1])
        # tangent per sample (central differences)
        if closed:
            tangent = np.roll(xy, -1, axis=0) - np.roll(xy, 1, axis=0)
        else:
            tangent = np.gradient(xy, axis=0)
        self.heading = np.arctan2(tangent[:, 1], tangent[:, 0])
        self.cos = np.cos(self.heading)
        self.sin = np.sin(self.heading)
        unwrapped = np.unwrap(self.heading)
        ds = np.gradient(self.s) if not closed else np.full(len(xy), self.length / len(xy))
        self.curvature = np.gradient(unwrapped) / np.maximum(ds, 1e-9)
        self._s_ext = np.append(self.s, self.length) if closed else self.s
        tables = {"x": xy[:, 0], "y": xy[:, 1], "cos": self.cos, "sin": self.sin, "curvature": self.curvature}
        self._tables = {k: (np.append(v, v[0]) if closed else v) for k, v in tables.items()}
        self._tree: cKDTree | None = None

    @property
    def tree(self) -> cKDTree:
        """KD-tree over the samples (built on first use)."""
        if self._tree is None:
            self._tree = cKDTree(self.xy)
        return self._tree

    def _interp(self, s: np.ndarray, table: str) -> np.ndarray:
        if self.closed:
            s = np.mod(s, self.length)
        return np.interp(s, self._s_ext, self._tables[table])

    def pose(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World x, y (m) and heading (rad, ccw from +x) at arc length ``s``; open paths extend
        straight past their ends."""
        s = np.asarray(s, dtype=np.float64)
        c = self._interp(s, "cos")
        si = self._interp(s, "sin")
        heading = np.arctan2(si, c)
        x = self._interp(s, "x")
        y = self._interp(s, "y")
        if not self.closed:
            before = np.minimum(s, 0.0)
            after = np.maximum(s - self.length, 0.0)
            x = x + before * self.cos[0] + after * self.cos[-1]
            y = y + before * self.sin[0] + after * self.sin[-1]
        return x, y, heading

    def curvature_at(self, s: np.ndarray | float) -> np.ndarray:
        """Signed curvature (1/m, positive turning left) at ``s``."""
        return self._interp(np.asarray(s, dtype=np.float64), "curvature")

    def point(self, s: np.ndarray | float, d: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """World point at arc length ``s`` and lateral offset ``d`` (m, positive left)."""
        x, y, h = self.pose(s)
        return x - np.asarray(d) * np.sin(h), y + np.asarray(d) * np.cos(h)

    def project(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Path coordinates of world points: (s, d, distance to the nearest sample)."""
        pts = np.column_stack([np.ravel(x), np.ravel(y)])
        dist, idx = self.tree.query(pts)
        return self._refine(pts, idx) + (dist.reshape(np.shape(x)),)

    def project_near(self, x: float, y: float, s_hint: float, window_m: float = 30.0) -> tuple[float, float]:
        """Path coordinates (s, d) of one world point, searching only ``s_hint`` +- ``window_m``."""
        n = len(self.s)
        step = self.length / max(n - 1, 1)
        i0 = int(round(np.mod(s_hint, self.length) / step)) if self.closed else int(
            np.searchsorted(self.s, s_hint))
        half = int(window_m / step) + 1
        idx = np.arange(i0 - half, i0 + half + 1)
        idx = np.mod(idx, n) if self.closed else np.clip(idx, 0, n - 1)
        d2 = (self.xy[idx, 0] - x) ** 2 + (self.xy[idx, 1] - y) ** 2
        best = idx[int(np.argmin(d2))]
        s, d = self._refine(np.array([[x, y]]), np.array([best]))
        s_val = float(s[0])
        if self.closed:  # keep s continuous with the hint (laps)
            s_val += self.length * round((s_hint - s_val) / self.length)
        return s_val, float(d[0])

    def _refine(self, pts: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dx = pts[:, 0] - self.xy[idx, 0]
        dy = pts[:, 1] - self.xy[idx, 1]
        along = dx * self.cos[idx] + dy * self.sin[idx]
        d = -dx * self.sin[idx] + dy * self.cos[idx]
        return self.s[idx] + along, d


def path_from_segments(x0: float, y0: float, heading0: float,
                       segments: Sequence[tuple[float, float]], step_m: float = ROADS.step_m,
                       closed: bool = False) -> Path:
    """A path from (length m, curvature 1/m) segments (straights and arcs), starting at (x0, y0)
    with ``heading0`` (rad, ccw from +x)."""
    pts = [(x0, y0)]
    x, y, h = x0, y0, heading0
    for length, kappa in segments:
        n = max(1, int(math.ceil(length / step_m)))
        t = np.arange(1, n + 1) * (length / n)
        if abs(kappa) < 1e-12:
            xs, ys = x + t * math.cos(h), y + t * math.sin(h)
            hs = np.full(n, h)
        else:
            hs = h + kappa * t
            xs = x + (np.sin(hs) - math.sin(h)) / kappa
            ys = y - (np.cos(hs) - math.cos(h)) / kappa
        pts.extend(zip(xs, ys))
        x, y, h = float(xs[-1]), float(ys[-1]), float(hs[-1])
    return Path(np.array(pts), closed=closed)


def _segments_end(x0, y0, h0, segments) -> tuple[float, float, float]:
    x, y, h = x0, y0, h0
    for length, kappa in segments:
        if abs(kappa) < 1e-12:
            x, y = x + length * math.cos(h), y + length * math.sin(h)
        else:
            h1 = h + kappa * length
            x, y = x + (math.sin(h1) - math.sin(h)) / kappa, y - (math.cos(h1) - math.cos(h)) / kappa
            h = h1
    return x, y, h


class Route:
    """A path vehicles drive along, with lane centre offsets (m, ascending: right to left)."""

    def __init__(self, name: str, path: Path, lane_centres: Sequence[float], lane_width_m: float,
                 speed_limit_mps: float) -> None:
        self.name = name
        self.path = path
        self.lane_centres = np.asarray(sorted(lane_centres), dtype=np.float64)
        self.lane_width_m = lane_width_m
        self.speed_limit_mps = speed_limit_mps
        self.stop_lines: list[tuple[float, int, int]] = []
        """(s of the stop line, intersection index, axis 0 = east-west / 1 = north-south)."""

    def lane_boundaries(self, d: float) -> tuple[float, float]:
        """Right and left boundary offsets (m) of the lane containing lateral offset ``d``; lanes
        repeat with the lane width beyond the route's own lanes."""
        w = self.lane_width_m
        base = self.lane_centres[0] - w / 2
        k = math.floor((d - base) / w)
        right = base + k * w
        return right, right + w

    def nearest_lane(self, d: float) -> int:
        """Index of the route's lane whose centre is nearest to ``d``."""
        return int(np.argmin(np.abs(self.lane_centres - d)))


@dataclass(frozen=True)
class Carriageway:
    """A paved surface around a path."""

    path: Path
    half_width_m: float
    """Paved half width around the path, m."""
    lines: tuple[tuple[float, bool], ...]
    """Painted lines: (lateral offset m, dashed)."""
    curb: bool
    """True: curb step and sidewalk outside; False: embankment falling away (highway)."""


class RoadNetwork:
    """Roads, routes, intersections, lights and static clutter of one scenario's world."""

    def __init__(self, kind: str, config: RoadConfig, terrain: tuple[float, float, float, float]) -> None:
        self.kind = kind
        self.config = config
        self.terrain = terrain
        """(grade_x, amplitude m, wavelength m, phase rad) of the terrain height."""
        self.carriageways: list[Carriageway] = []
        self.routes: dict[str, Route] = {}
        self.intersections = np.zeros((0, 3))
        """(K, 3): centre x, centre y, half size of the junction box (m)."""
        self.light_phase_s = np.zeros(0)
        box_parts: list[np.ndarray] = []
        self._box_parts = box_parts
        self._box_mat: list[np.ndarray] = []
        self._cyl_parts: list[np.ndarray] = []
        self._cyl_mat: list[np.ndarray] = []
        self.parked = np.zeros((0, 7))
        """(P, 7) parked vehicles' envelopes: cx, cy, z_bottom, length, width, height, yaw (their parts
        join the static boxes in :meth:`finish`)."""
        self.parked_class: list[str] = []
        self.props = np.zeros((0, 7))
        """(Q, 7) envelopes of labelled static non-vehicles (street furniture, walls, poles, trees)."""
        self.props_class: list[str] = []
        """Ground-truth class of each prop (:data:`r3_ops.core.categories.NON_VEHICLE_CLASSES`)."""
        self.walkers = Walkers()
        """Pedestrians and cyclists."""
        self._parked_placed = self._props_placed = 0
        self.boxes = np.zeros((0, 7))
        self.box_material = np.zeros(0, np.uint8)
        self.box_group = np.zeros(0, np.int64)
        """Per static box, the row of :attr:`parked` whose envelope holds it (a parked vehicle's part), or -1."""
        self.cylinders = np.zeros((0, 5))
        self.cylinder_material = np.zeros(0, np.uint8)
        self._cw_bounds = np.zeros((0, 4))
        self._height_cache: Heightmap | None = None

    # ---- terrain and ground -------------------------------------------------------------
    def terrain_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Terrain height (m) before road shaping: a grade plus gentle undulation."""
        grade, amp, wavelength, phase = self.terrain
        k = 2 * math.pi / wavelength
        return grade * x + amp * np.sin(k * x + phase) * np.cos(0.7 * k * y)

    def surface(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ground height (m) and material code at world points (vectorised)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        shape = x.shape
        px, py = x.ravel(), y.ravel()
        cfg = self.config
        best_e = np.full(px.shape, 60.0)
        best_d = np.zeros(px.shape)
        best_s = np.zeros(px.shape)
        best_cw = np.full(px.shape, -1)
        lo_x, hi_x, lo_y, hi_y = px.min(), px.max(), py.min(), py.max()
        pts = np.column_stack([px, py])
        for ci, cw in enumerate(self.carriageways):
            bx0, bx1, by0, by1 = self._cw_bounds[ci]
            reach = cw.half_width_m + 40.0
            if bx0 - reach > hi_x or bx1 + reach < lo_x or by0 - reach > hi_y or by1 + reach < lo_y:
                continue
            dist, idx = cw.path.tree.query(pts, distance_upper_bound=reach)
            ok = np.isfinite(dist)
            if not ok.any():
                continue
            sel = np.nonzero(ok)[0]
            s, d = cw.path._refine(pts[sel], idx[sel])
            e = np.abs(d) - cw.half_width_m
            if not cw.path.closed:
                over = np.maximum(-s, s - cw.path.length)
                e = np.where(over > 0, np.maximum(e, over), e)
            better = e < best_e[sel]
            tgt = sel[better]
            best_e[tgt] = e[better]
            best_d[tgt] = d[better]
            best_s[tgt] = s[better]
            best_cw[tgt] = ci
        base = self.terrain_height(px, py)
        height = np.empty(px.shape)
        material = np.full(px.shape, int(Material.GRASS), dtype=np.uint8)
        inside = best_e <= 0
        height[inside] = base[inside] - cfg.crown_slope * np.abs(best_d[inside])
        material[inside] = int(Material.ASPHALT)
        # painted lines (not inside junction boxes)
        half_cell = cfg.window_resolution_m / 2
        for ci, cw in enumerate(self.carriageways):
            m = inside & (best_cw == ci)
            if not m.any():
                continue
            for offset, dashed in cw.lines:
                paint = m & (np.abs(best_d - offset) <= half_cell)
                if dashed:
                    paint &= np.mod(best_s, 12.0) < 4.0
                material[paint] = int(Material.LANE_PAINT)
        if len(self.intersections):
            for cx, cy, half in self.intersections:
                junction = inside & (np.abs(px - cx) < half) & (np.abs(py - cy) < half)
                material[junction] = int(Material.ASPHALT)
        out = ~inside
        edge = np.zeros(px.shape)
        curb = np.zeros(px.shape, dtype=bool)
        for ci, cw in enumerate(self.carriageways):
            m = best_cw == ci
            edge[m] = cw.half_width_m
            curb[m] = cw.curb
        edge[best_cw < 0] = 7.0
        curb[best_cw < 0] = self.kind != "highway"
        e = best_e
        edge_height = base - cfg.crown_slope * edge
        sidewalk = out & curb & (e <= cfg.sidewalk_m)
        verge_up = out & curb & (e > cfg.sidewalk_m)
        embankment = out & ~curb
        height[sidewalk] = edge_height[sidewalk] + cfg.curb_height_m
        material[sidewalk] = int(Material.CONCRETE)
        height[verge_up] = (edge_height[verge_up] + cfg.curb_height_m
                            + 0.08 * np.minimum(e[verge_up] - cfg.sidewalk_m, 10.0))
        height[embankment] = edge_height[embankment] - 0.25 * np.minimum(e[embankment], 8.0)
        return height.reshape(shape), material.reshape(shape)

    def ground_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height (m) at world points: bilinear in a cached 2 m grid (rebuilt around the
        points when they leave it), exact :meth:`surface` for point sets too spread for one grid."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if x.size == 0:
            return np.zeros(x.shape)
        hm = self._height_cache
        half = 200.0
        lo_x, hi_x, lo_y, hi_y = x.min(), x.max(), y.min(), y.max()
        if hi_x - lo_x > 2 * half - 20 or hi_y - lo_y > 2 * half - 20:
            return self.surface(x, y)[0]
        if hm is None or lo_x < hm.x0 or lo_y < hm.y0 or hi_x > hm.x0 + (hm.shape[1] - 1) * hm.resolution_m \
                or hi_y > hm.y0 + (hm.shape[0] - 1) * hm.resolution_m:
            hm = self.ground_window(0.5 * (lo_x + hi_x), 0.5 * (lo_y + hi_y), half, 2.0)
            self._height_cache = hm
        return hm.height_at(x, y)

    def ground_window(self, cx: float, cy: float, half_size_m: float | None = None,
                      resolution_m: float | None = None, previous: Heightmap | None = None) -> Heightmap:
        """The ground as a square heightmap window centred near (cx, cy) (snapped to the grid).

        ``previous``: an earlier window of the same size and resolution; the cells it shares with
        the new one are copied, not recomputed (the surface is a function of the point alone and
        both grids hold the same world points exactly when ``resolution_m`` is a power of two, as in
        every preset; otherwise every cell is computed), so the result equals a fresh window.
        """
        half = self.config.window_half_size_m if half_size_m is None else half_size_m
        res = self.config.window_resolution_m if resolution_m is None else resolution_m
        n = int(round(2 * half / res)) + 1
        x0 = math.floor((cx - half) / res) * res
        y0 = math.floor((cy - half) / res) * res
        xs = x0 + res * np.arange(n)
        ys = y0 + res * np.arange(n)
        gx, gy = np.meshgrid(xs, ys)
        height = np.empty((n, n))
        material = np.empty((n, n), np.uint8)
        need = np.ones((n, n), dtype=bool)
        exact = math.frexp(res)[0] == 0.5  # a power of two: x0 + res * k holds every grid point exactly
        if exact and previous is not None and previous.resolution_m == res and previous.shape == (n, n):
            di, dj = int(round((x0 - previous.x0) / res)), int(round((y0 - previous.y0) / res))
            if previous.x0 + di * res == x0 and previous.y0 + dj * res == y0:
                new_i, new_j = slice(max(0, -di), min(n, n - di)), slice(max(0, -dj), min(n, n - dj))
                old_i, old_j = slice(max(0, di), min(n, n + di)), slice(max(0, dj), min(n, n + dj))
                height[new_j, new_i] = previous.height_m[old_j, old_i]
                material[new_j, new_i] = previous.material[old_j, old_i]
                need[new_j, new_i] = False
        if need.any():
            height[need], material[need] = self.surface(gx[need], gy[need])
        return Heightmap(float(x0), float(y0), float(res), height.astype(np.float32), material)

    # ---- clutter ------------------------------------------------------------------------
    def add_boxes(self, boxes: np.ndarray, material: int) -> None:
        """Static boxes (cx, cy, z_bottom relative to the ground, l, w, h, yaw); placed on the ground
        by :meth:`finish`."""
        self._box_parts.append(np.asarray(boxes, dtype=np.float64).reshape(-1, 7).copy())
        self._box_mat.append(np.full(len(self._box_parts[-1]), material, np.uint8))

    def add_cylinders(self, cylinders: np.ndarray, material: int) -> None:
        """Static vertical cylinders (cx, cy, z_bottom relative to the ground, radius, height); placed
        on the ground by :meth:`finish`."""
        self._cyl_parts.append(np.asarray(cylinders, dtype=np.float64).reshape(-1, 5).copy())
        self._cyl_mat.append(np.full(len(self._cyl_parts[-1]), material, np.uint8))

    def add_props(self, name: str, envelopes: np.ndarray) -> None:
        """Label static non-vehicles for ground truth: (Q, 7) envelopes (cx, cy, z_bottom relative to
        the ground, l, w, h, yaw) of class ``name``; their geometry is added separately. Placed on the
        ground by :meth:`finish`."""
        envelopes = np.asarray(envelopes, dtype=np.float64).reshape(-1, 7)
        self.props = np.vstack([self.props, envelopes])
        self.props_class.extend([name] * len(envelopes))

    def add_carriageway(self, cw: Carriageway) -> None:
        """Add a paved surface (invalidates the cached ground)."""
        self._height_cache = None
        self.carriageways.append(cw)
        xy = cw.path.xy
        self._cw_bounds = np.vstack([self._cw_bounds, [xy[:, 0].min(), xy[:, 0].max(),
                                                       xy[:, 1].min(), xy[:, 1].max()]])

    def finish(self) -> None:
        """Place the clutter added since the last call on the ground and freeze it (parked vehicles'
        parts included); compute stop lines of every route. May be called again after more clutter
        is added (a behaviour's own obstacles)."""
        if len(self.parked) > self._parked_placed:
            new = slice(self._parked_placed, None)
            parts, materials, owner = vehicle_parts(self.parked[new], np.array([VEHICLE_CLASSES.index(c)
                                                                                for c in self.parked_class[new]]))
            owner = owner + self._parked_placed
            self._parked_placed = len(self.parked)
        else:
            parts, materials, owner = np.zeros((0, 7)), np.zeros(0, np.uint8), np.zeros(0, np.int64)
        if self._box_parts or len(parts):
            placed = np.vstack([np.zeros((0, 7)), *self._box_parts])
            placed[:, 2] += self.surface(placed[:, 0], placed[:, 1])[0] if len(placed) else 0.0
            self.boxes = np.vstack([self.boxes, placed, parts])
            self.box_material = np.concatenate([self.box_material, *self._box_mat, materials])
            self.box_group = np.concatenate([self.box_group, np.full(len(placed), -1, np.int64), owner])
        if self._cyl_parts:
            placed = np.vstack(self._cyl_parts)
            placed[:, 2] += self.surface(placed[:, 0], placed[:, 1])[0]
            self.cylinders = np.vstack([self.cylinders, placed])
            self.cylinder_material = np.concatenate([self.cylinder_material, *self._cyl_mat])
        if len(self.props) > self._props_placed:
            props = self.props.copy()
            new = props[self._props_placed:]
            new[:, 2] += self.surface(new[:, 0], new[:, 1])[0]
            self.props, self._props_placed = props, len(props)
        self._box_parts.clear(), self._box_mat.clear(), self._cyl_parts.clear(), self._cyl_mat.clear()
        for route in self.routes.values():
            route.stop_lines = self._stop_lines(route)

    def clutter_near(self, x: float, y: float, radius_m: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Static boxes, their materials, cylinders, their materials within ``radius_m`` of (x, y),
        and the boxes' :attr:`box_group` (rows of :attr:`parked`, or -1)."""
        b = self.boxes
        reach = radius_m + 0.5 * np.hypot(b[:, 3], b[:, 4])
        bm = (b[:, 0] - x) ** 2 + (b[:, 1] - y) ** 2 <= reach ** 2
        c = self.cylinders
        cm = (c[:, 0] - x) ** 2 + (c[:, 1] - y) ** 2 <= (radius_m + c[:, 3]) ** 2
        return b[bm], self.box_material[bm], c[cm], self.cylinder_material[cm], self.box_group[bm]

    # ---- intersections ------------------------------------------------------------------
    def _stop_lines(self, route: Route) -> list[tuple[float, int, int]]:
        lines = []
        xy, path = route.path.xy, route.path
        for k, (cx, cy, half) in enumerate(self.intersections):
            inside = (np.abs(xy[:, 0] - cx) < half) & (np.abs(xy[:, 1] - cy) < half)
            prev = np.roll(inside, 1) if path.closed else np.concatenate([[inside[0]], inside[:-1]])
            for i in np.nonzero(inside & ~prev)[0]:
                axis = 0 if abs(path.cos[i]) >= abs(path.sin[i]) else 1
                lines.append((float(path.s[i]) - 1.0, k, axis))
        return sorted(lines)

    def light_state(self, intersection: int, axis: int, t: float) -> int:
        """GREEN, AMBER or RED for the approach ``axis`` (0 east-west, 1 north-south) at time t (s)."""
        cfg = self.config
        half = cfg.light_cycle_s / 2
        local = (t + self.light_phase_s[intersection]) % cfg.light_cycle_s
        if axis == 1:
            local = (local + half) % cfg.light_cycle_s
        green = half - cfg.amber_s - cfg.all_red_s
        if local < green:
            return GREEN
        if local < green + cfg.amber_s:
            return AMBER
        return RED

    def time_to_green(self, intersection: int, axis: int, t: float) -> float:
        """Seconds until the approach ``axis`` turns green (0 if green now)."""
        cfg = self.config
        local = (t + self.light_phase_s[intersection]) % cfg.light_cycle_s
        if axis == 1:
            local = (local + cfg.light_cycle_s / 2) % cfg.light_cycle_s
        green = cfg.light_cycle_s / 2 - cfg.amber_s - cfg.all_red_s
        return 0.0 if local < green else cfg.light_cycle_s - local


# ---- builders ---------------------------------------------------------------------------

PARKED_MIX: dict[str, float] = {"car": 0.55, "suv": 0.30, "van": 0.08, "pickup": 0.07}
"""Classes of parked vehicles (passenger cars as in the traffic's mix, light commercial vehicles)."""


def _straight(x0, y0, x1, y1, step=ROADS.step_m) -> Path:
    n = max(2, int(math.ceil(math.hypot(x1 - x0, y1 - y0) / step)) + 1)
    return Path(np.column_stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)]))


def _reverse(path: Path) -> Path:
    return Path(path.xy[::-1].copy(), closed=path.closed)


def _offset(path: Path, d: float) -> Path:
    return Path(np.column_stack(path.point(path.s, d)), closed=path.closed)


def _chain_boxes(path: Path, d: float, seg_m: float, width: float, height: float, z0: float,
                 s_from: float = 0.0, s_to: float | None = None) -> np.ndarray:
    """Thin boxes of length ``seg_m`` following ``path`` at lateral offset ``d`` (rails, walls)."""
    s_to = path.length if s_to is None else s_to
    s = np.arange(s_from + seg_m / 2, s_to - seg_m / 2 + 1e-9, seg_m)
    x, y = path.point(s, d)
    _, _, h = path.pose(s)
    return np.column_stack([x, y, np.full_like(s, z0), np.full_like(s, seg_m * 1.02),
                            np.full_like(s, width), np.full_like(s, height), h])


def _parked_cars(net: RoadNetwork, path: Path, d: float, s_from: float, s_to: float,
                 rng: np.random.Generator, avoid: np.ndarray, density: float) -> None:
    s = s_from + rng.uniform(2.0, 6.0)
    boxes, classes = [], []
    while s < s_to - 5:
        cls = str(rng.choice(list(PARKED_MIX), p=list(PARKED_MIX.values())))
        l, w, h = draw_size(cls, rng)
        if rng.random() < density:
            x, y = path.point(s + l / 2, d)
            if not len(avoid) or np.min(np.hypot(avoid[:, 0] - x, avoid[:, 1] - y)) > 30.0:
                _, _, yaw = path.pose(s + l / 2)
                boxes.append([float(x), float(y), 0.0, l, w, h, float(yaw) + rng.normal(0, 0.03)])
                classes.append(cls)
        s += l + rng.uniform(1.0, 4.0)
    if boxes:
        b = np.array(boxes)
        b[:, 2] = net.surface(b[:, 0], b[:, 1])[0]
        net.parked = np.vstack([net.parked, b])
        net.parked_class.extend(classes)


def _trees_and_poles(net: RoadNetwork, path: Path, d_poles: Sequence[float], pole_every: float,
                     tree_band: tuple[float, float], tree_every: float, rng: np.random.Generator,
                     s_from: float = 0.0, s_to: float | None = None,
                     crown_radius_m: tuple[float, float] = (1.2, 2.5)) -> None:
    """Street lights every ``pole_every`` m at offsets ``d_poles``; trees both sides in ``tree_band``
    (|d|, m) about every ``tree_every`` m, crowns of radius ``crown_radius_m`` on 2-3 m trunks; both
    labelled as props (a tree's envelope is its crown's bounding box down to the ground)."""
    s_to = path.length if s_to is None else s_to
    poles = []
    for d in d_poles:
        s = np.arange(s_from + pole_every / 2, s_to, pole_every)
        x, y = path.point(s, d)
        poles.append(np.column_stack([x, y, np.zeros_like(s), np.full_like(s, 0.12), np.full_like(s, 8.0)]))
    poles = np.vstack(poles)
    net.add_cylinders(poles, int(Material.METAL))
    net.add_props("pole", np.column_stack([poles[:, 0], poles[:, 1], poles[:, 2], 2 * poles[:, 3], 2 * poles[:, 3],
                                           poles[:, 4], np.zeros(len(poles))]))
    trunks, crowns = [], []
    for side in (-1, 1):
        s = np.arange(s_from, s_to, tree_every) + rng.uniform(0, tree_every, int(np.ceil((s_to - s_from) / tree_every)))[: len(np.arange(s_from, s_to, tree_every))]
        d = side * rng.uniform(*tree_band, len(s))
        x, y = path.point(s, d)
        r = rng.uniform(0.15, 0.3, len(s))
        trunk_h = rng.uniform(2.0, 3.0, len(s))
        trunks.append(np.column_stack([x, y, np.zeros_like(s), r, trunk_h]))
        crowns.append(np.column_stack([x, y, trunk_h, rng.uniform(*crown_radius_m, len(s)),
                                       rng.uniform(2.0, 4.0, len(s))]))
    net.add_cylinders(np.vstack(trunks), int(Material.WOOD))
    crowns = np.vstack(crowns)
    net.add_cylinders(crowns, int(Material.FOLIAGE))
    net.add_props("tree", np.column_stack([crowns[:, 0], crowns[:, 1], np.zeros(len(crowns)), 2 * crowns[:, 3],
                                           2 * crowns[:, 3], crowns[:, 2] + crowns[:, 4], np.zeros(len(crowns))]))


def _racket(config: RoadConfig, r1: float, r2: float, shift: float) -> tuple[float, list[tuple[float, float]]]:
    """Turnaround through a roundabout: right arc theta, left arc pi + 2 theta, right arc theta,
    with ``theta`` solved so the path comes back shifted ``shift`` m to the left, heading reversed."""
    def lateral(theta):
        segs = [(r1 * theta, -1 / r1), (r2 * (math.pi + 2 * theta), 1 / r2), (r1 * theta, -1 / r1)]
        return _segments_end(0.0, 0.0, 0.0, segs)[1] - shift
    theta = brentq(lateral, 1e-3, math.pi / 2 - 1e-3)
    segs = [(r1 * theta, -1 / r1), (r2 * (math.pi + 2 * theta), 1 / r2), (r1 * theta, -1 / r1)]
    return theta, segs


def build_fmtc(rng: np.random.Generator, config: RoadConfig = ROADS) -> RoadNetwork:
    """FMTC-like test track: a straight road with two lanes each way (x axis, centre line y = 0),
    a signalised crossroad at x = 0 with a north-south road of two lanes each way, and a
    roundabout at each end through which the closed ``loop`` route turns back.

    Routes: ``main_east``, ``main_west``, ``cross_north``, ``cross_south`` (lanes at d = -1.5 w,
    -0.5 w from the centre line), ``loop`` (outer-lane centre line round the track, lanes d = 0,
    +w), and the crossroad turns ``turn_left`` (east -> north) and ``turn_right`` (east -> south).
    """
    w = config.lane_width_m
    L = config.fmtc_half_length_m
    net = RoadNetwork("fmtc", config, (0.004, 0.6, 500.0, float(rng.uniform(0, 2 * math.pi))))
    lines = ((-2 * w, False), (-w, True), (0.0, False), (w, True), (2 * w, False))
    ex, _, _ = _segments_end(0.0, 0.0, 0.0, _racket(config, 14.0, 22.0, 3 * w)[1])
    main = _straight(-L - max(ex, 0.0), 0.0, L + max(ex, 0.0), 0.0)
    cross = _straight(0.0, -260.0, 0.0, 260.0)
    net.add_carriageway(Carriageway(main, 2 * w + 0.3, lines, True))
    net.add_carriageway(Carriageway(cross, 2 * w + 0.3, lines, True))
    net.intersections = np.array([[0.0, 0.0, 2 * w + 2.0]])
    net.light_phase_s = np.array([float(rng.uniform(0, config.light_cycle_s))])
    limit = 50 / 3.6
    lanes = (-1.5 * w, -0.5 * w)
    net.routes["main_east"] = Route("main_east", main, lanes, w, limit)
    net.routes["main_west"] = Route("main_west", _reverse(main), lanes, w, limit)
    net.routes["cross_north"] = Route("cross_north", cross, lanes, w, limit)
    net.routes["cross_south"] = Route("cross_south", _reverse(cross), lanes, w, limit)
    # closed loop: east along the outer eastbound lane, racket turn, west, racket turn
    r1, r2 = 14.0, 22.0
    _, racket = _racket(config, r1, r2, 3 * w)
    ex, _, _ = _segments_end(0.0, 0.0, 0.0, racket)  # forward reach of the racket from its entry
    x_exit = L + ex
    segments = [(2 * L, 0.0), *racket, (L + x_exit, 0.0), *racket]
    end_x, end_y, _ = _segments_end(-L, -1.5 * w, 0.0, segments)
    segments.append((-L - end_x, 0.0))
    loop = path_from_segments(-L, -1.5 * w, 0.0, segments, config.step_m, closed=True)
    net.routes["loop"] = Route("loop", loop, (0.0, w), w, limit)
    # roundabout rings and the racket links as carriageways
    racket_east = path_from_segments(L, -1.5 * w, 0.0, racket, config.step_m)
    racket_west = path_from_segments(-L, 1.5 * w, math.pi, racket, config.step_m)
    for rk in (racket_east, racket_west):
        net.add_carriageway(Carriageway(_offset(rk, 0.5 * w), w + 0.3, ((-w, False), (0.0, True), (w, False)), True))
        # ring island: the centre of the big arc
        i_mid = len(rk.xy) // 2
        k = rk.curvature[i_mid]
        cx, cy = rk.xy[i_mid, 0] - math.sin(rk.heading[i_mid]) / k, rk.xy[i_mid, 1] + math.cos(rk.heading[i_mid]) / k
        ring = path_from_segments(cx + r2 - 0.5 * w, cy, math.pi / 2, [(2 * math.pi * (r2 - 0.5 * w), 1 / (r2 - 0.5 * w))],
                                  config.step_m, closed=True)
        net.add_carriageway(Carriageway(ring, w + 0.3, ((-w, False), (0.0, True), (w, False)), True))
        net.add_cylinders(np.array([[cx, cy, 0.0, 0.5, 3.0], [cx, cy, 3.0, 3.0, 3.0],
                                    [cx + 6, cy + 3, 0.0, 0.1, 2.5]]), int(Material.WOOD))
    # crossroad turns from the eastbound approach
    rl = 11.0
    turn_left = path_from_segments(-160.0, -0.5 * w, 0.0, [(160.0 + 0.5 * w - rl, 0.0), (rl * math.pi / 2, 1 / rl), (200.0, 0.0)])
    rr = 6.5
    turn_right = path_from_segments(-160.0, -1.5 * w, 0.0, [(160.0 - 1.5 * w - rr, 0.0), (rr * math.pi / 2, -1 / rr), (200.0, 0.0)])
    net.routes["turn_left"] = Route("turn_left", turn_left, (0.0,), w, limit)
    net.routes["turn_right"] = Route("turn_right", turn_right, (0.0,), w, limit)
    # clutter: street lights, trees, a parking lot, a wall (building) by the crossroad
    edge = 2 * w + 0.3 + config.sidewalk_m
    _trees_and_poles(net, main, (-(edge - 0.8), edge - 0.8), 40.0, (edge + 4, edge + 20), 12.0, rng, 15.0, 2 * L - 15)
    _trees_and_poles(net, cross, (-(edge - 0.8), edge - 0.8), 40.0, (edge + 4, edge + 20), 14.0, rng, 0.0, 250.0)
    _trees_and_poles(net, cross, (-(edge - 0.8), edge - 0.8), 40.0, (edge + 4, edge + 20), 14.0, rng, 270.0, 520.0)
    net.add_boxes(np.array([[60.0, 40.0, 0.0, 50.0, 15.0, 8.0, 0.0], [-70.0, -45.0, 0.0, 40.0, 20.0, 6.0, 0.0],
                            [180.0, -30.0, 0.0, 60.0, 12.0, 5.0, 0.0]]), int(Material.CONCRETE))
    lot = _straight(25.0, 19.0, 110.0, 19.0)
    _parked_cars(net, lot, 0.0, 0.0, lot.length, rng, np.zeros((0, 2)), 0.7)
    net.add_boxes(_chain_boxes(main, -(edge + 1.5), 6.0, 0.1, 0.35, 0.45, 220.0, 700.0), int(Material.METAL))
    # street furniture: signs along the main road, bollards and a bike rack by the parking lot,
    # a line of barriers and a gated wall east of the crossroad; a few people on the sidewalks
    for side in (-1, 1):
        add_signs(net, main, np.arange(60.0, main.length - 40.0, 80.0), side * (edge - 0.5))
    add_bollards(net, lot, np.array([6.0, 40.0, 78.0]), -3.5)
    add_bike_racks(net, lot, np.array([60.0]), -3.0, stands=5)
    add_barriers(net, main, np.array([main.length / 2 + 30.0]), edge - 1.0, count=5)
    add_garden_wall(net, main, edge + 2.5, main.length / 2 + 60.0, main.length / 2 + 160.0, rng)
    add_walkers(net, main, (2 * w + 1.0, edge - 0.5), 6.0, 1.5, rng)
    add_walkers(net, cross, (2 * w + 1.0, edge - 0.5), 6.0, 1.5, rng)
    net.finish()
    return net


def build_urban(rng: np.random.Generator, config: RoadConfig = ROADS) -> RoadNetwork:
    """Urban grid: streets of two lanes each way plus parking strips every ``urban_block_m``,
    signalised intersections, parked cars, buildings, poles and trees.

    Routes: ``loop`` (clockwise round the block [0, B] x [0, B]: right turns at every corner from the
    right lane, d = -1.5 w from the street centre line) and, per street, both directions
    (``x<k>_north`` / ``x<k>_south`` along x = k B, ``y<k>_east`` / ``y<k>_west`` along y = k B).
    """
    w = config.lane_width_m
    B = config.urban_block_m
    ks = (-1, 0, 1, 2)
    lo, hi = -1.6 * B, 2.6 * B
    net = RoadNetwork("urban", config, (0.01, 1.5, 700.0, float(rng.uniform(0, 2 * math.pi))))
    half = 2 * w + 2.5
    lines = ((-2 * w, False), (-w, True), (0.0, False), (w, True), (2 * w, False))
    limit = 50 / 3.6
    lanes = (-1.5 * w, -0.5 * w)
    inter = []
    for k in ks:
        vx = _straight(k * B, lo, k * B, hi)
        hy = _straight(lo, k * B, hi, k * B)
        net.add_carriageway(Carriageway(vx, half, lines, True))
        net.add_carriageway(Carriageway(hy, half, lines, True))
        net.routes[f"x{k}_north"] = Route(f"x{k}_north", vx, lanes, w, limit)
        net.routes[f"x{k}_south"] = Route(f"x{k}_south", _reverse(vx), lanes, w, limit)
        net.routes[f"y{k}_east"] = Route(f"y{k}_east", hy, lanes, w, limit)
        net.routes[f"y{k}_west"] = Route(f"y{k}_west", _reverse(hy), lanes, w, limit)
        inter.extend((k * B, j * B, half + 1.5) for j in ks)
    net.intersections = np.array(inter)
    net.light_phase_s = rng.uniform(0, config.light_cycle_s, len(inter))
    rc = 16.0
    straight = B - 2 * rc
    segs = [(straight, 0.0), (rc * math.pi / 2, -1 / rc)] * 4
    loop = path_from_segments(0.0, rc, math.pi / 2, segs, config.step_m, closed=True)
    # right turns at every corner are taken from the right lane only
    net.routes["loop"] = Route("loop", loop, (-1.5 * w,), w, limit)
    centres = net.intersections[:, :2]
    setback = half + config.sidewalk_m + 1.0
    buildings: list[list[float]] = []
    for k in ks:
        for vertical in (True, False):
            path = net.routes[f"x{k}_north" if vertical else f"y{k}_east"].path
            for side in (-1, 1):
                _parked_cars(net, path, side * (2 * w + 1.25), 0.0, path.length, rng, centres, 0.55)
            # buildings per block side, poles, trees
            for j in ks[:-1]:
                for side in (-1, 1):
                    s_start = (j * B - lo) + half + 6.0
                    s_end = ((j + 1) * B - lo) - half - 6.0
                    s = s_start
                    while s < s_end - 8:
                        length = min(rng.uniform(12, 35), s_end - s)
                        depth = rng.uniform(8, 14)
                        x, y = path.point(s + length / 2, side * (setback + depth / 2))
                        _, _, yaw = path.pose(s + length / 2)
                        buildings.append([float(x), float(y), 0.0, length, depth, rng.uniform(6, 20), float(yaw)])
                        s += length + rng.uniform(2, 10)
            # street trees at the kerb whose crowns overhang the parked cars
            _trees_and_poles(net, path, (-(half + 0.6), half + 0.6), 32.0, (half + 0.8, half + 1.4), 16.0, rng,
                             crown_radius_m=(2.0, 3.5))
            _urban_furniture(net, path, ks, lo, B, half, setback, rng)
    net.add_boxes(np.array(buildings), int(Material.CONCRETE))
    net.finish()
    return net


def _urban_furniture(net: RoadNetwork, path: Path, ks: Sequence[int], lo: float, block_m: float, half: float,
                     setback: float, rng: np.random.Generator) -> None:
    """Per block side of one street: bollards at the corners, a sign, sometimes a bike rack, a line of
    barriers or a garden wall before the buildings; pedestrians and cyclists on both sidewalks."""
    sidewalk = net.config.sidewalk_m
    for j in ks[:-1]:
        s_start = (j * block_m - lo) + half + 3.0
        s_end = ((j + 1) * block_m - lo) - half - 3.0
        for side in (-1, 1):
            for s_corner in (s_start, s_end):
                if rng.random() < 0.5:
                    add_bollards(net, path, np.array([s_corner]), side * (half + 0.4))
            add_signs(net, path, np.array([s_start + 4.0]), side * (half + 0.5))
            if rng.random() < 0.3:
                add_bike_racks(net, path, np.array([rng.uniform(s_start + 10, s_end - 10)]), side * (half + 2.0))
            if rng.random() < 0.15:
                add_barriers(net, path, np.array([rng.uniform(s_start + 10, s_end - 20)]), side * (half + 1.0))
            if rng.random() < 0.4:
                add_garden_wall(net, path, side * (setback - 0.6), s_start + 3.0, s_end - 3.0, rng)
            elif rng.random() < 0.6:
                add_hedge(net, path, rng.uniform(s_start + 3.0, s_end - 18.0), side * (setback - 0.5), rng)
            n_shrubs = int(rng.integers(0, 4))
            add_shrubs(net, path, rng.uniform(s_start + 3.0, s_end - 3.0, n_shrubs),
                       np.full(n_shrubs, side * (setback - 0.5)), rng)
    add_walkers(net, path, (half + 0.7, half + sidewalk - 0.5), 40.0, 4.0, rng)


def build_highway(rng: np.random.Generator, length_m: float, config: RoadConfig = ROADS) -> RoadNetwork:
    """Highway: three lanes each way (``highway_lane_width_m``), a median barrier, shoulders with
    guard rails, gentle curves (radius 1,200-3,000 m), 80-100 km/h traffic, ``length_m`` long.

    Routes: ``east`` (along the reference line, lanes on its right) and ``west`` (reversed).
    """
    w = config.highway_lane_width_m
    net = RoadNetwork("highway", config, (0.0, 4.0, 1500.0, float(rng.uniform(0, 2 * math.pi))))
    segs, total = [], 0.0
    segs.append((300.0, 0.0))
    total = 300.0
    while total < length_m + 600:
        radius = rng.uniform(1200.0, 3000.0) * rng.choice([-1, 1])
        arc = rng.uniform(250.0, 600.0)
        straight = rng.uniform(200.0, 600.0)
        segs += [(arc, 1 / radius), (straight, 0.0)]
        total += arc + straight
    ref = path_from_segments(-300.0, 0.0, 0.0, segs, 1.0)
    median = 0.6
    half = median + 3 * w + 3.0
    lines = tuple((sgn * (median + k * w), k in (1, 2)) for sgn in (-1, 1) for k in range(4))
    net.add_carriageway(Carriageway(ref, half, lines, False))
    lanes = tuple(-(median + (k + 0.5) * w) for k in range(3))
    limit = 100 / 3.6
    net.routes["east"] = Route("east", ref, lanes, w, limit)
    net.routes["west"] = Route("west", _reverse(ref), lanes, w, limit)
    net.add_boxes(_chain_boxes(ref, 0.0, 6.0, 0.6, 0.9, 0.0), int(Material.CONCRETE))
    for side in (-1, 1):
        net.add_boxes(_chain_boxes(ref, side * (half + 0.3), 6.0, 0.12, 0.32, 0.45), int(Material.METAL))
        s = np.arange(2.0, ref.length, 8.0)
        x, y = ref.point(s, side * (half + 0.4))
        net.add_cylinders(np.column_stack([x, y, np.zeros_like(s), np.full_like(s, 0.06), np.full_like(s, 0.75)]),
                          int(Material.METAL))
    _trees_and_poles(net, ref, (0.0,), 60.0, (half + 12, half + 35), 25.0, rng)
    for side in (-1, 1):
        add_signs(net, ref, np.arange(250.0, ref.length - 100.0, 500.0), side * (half + 1.5))
    net.finish()
    return net


def build_network(kind: str, rng: np.random.Generator, length_m: float = 3000.0,
                  config: RoadConfig = ROADS) -> RoadNetwork:
    """The network of ``kind`` (``fmtc``, ``urban``, ``highway``); ``length_m`` sizes the highway."""
    if kind == "fmtc":
        return build_fmtc(rng, config)
    if kind == "urban":
        return build_urban(rng, config)
    if kind == "highway":
        return build_highway(rng, length_m, config)
    raise ValueError(f"road kind {kind!r}: expected 'fmtc', 'urban' or 'highway'")
