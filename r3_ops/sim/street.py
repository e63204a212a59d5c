"""Street furniture, pedestrians and cyclists: the non-vehicles a detector must not report.

Static objects (bollards, bike racks, construction barriers, signs, garden walls with gates,
hedges and shrubs made of leaf clumps that rays pass between) become
Scene geometry of the road network and, as envelope boxes, labelled ground truth
(:meth:`~r3_ops.sim.roads.RoadNetwork.add_props`, classes
:data:`r3_ops.core.categories.NON_VEHICLE_CLASSES`), so false positives on them can be counted by
class. Pedestrians and cyclists (:class:`Walkers`) move along sidewalks at constant speed; the
frames' sweeps see them where they are at each ray's firing time.

Sizes are those of common street furniture and people (each constant names its source); positions
are drawn from the network's own random generator, so a seed gives the same street.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from r3_ops.sim.scene import Material

BOLLARD_RADIUS_M, BOLLARD_HEIGHT_M = 0.10, 0.95
"""Steel traffic bollard: 0.2 m diameter, 0.9-1.0 m above the pavement (common street bollards)."""
STAND_LENGTH_M, STAND_HEIGHT_M, STAND_SPACING_M = 0.75, 0.80, 1.0
"""Sheffield bike stand: a tube loop 0.75 m long and 0.8 m high, stands 1 m apart (the usual design
guidance for cycle parking)."""
BARRIER_SIZE_M = (2.0, 0.5, 0.8)
"""Water-filled plastic road barrier: 2.0 m long, 0.5 m wide at the base, 0.8 m high."""
SIGN_POST_HEIGHT_M, SIGN_PLATE_M = 2.0, 0.6
"""Traffic sign: plate bottom 2.0 m above the pavement, a 0.6 m plate (regulatory signs, 0.6 m class)."""
PEDESTRIAN_HEIGHT_M = (1.70, 0.07)
"""Mean and standard deviation of adult stature (Korean adults, about 1.63 m women / 1.74 m men)."""
PEDESTRIAN_RADIUS_M = 0.25
"""Half the shoulder width of an adult (0.45-0.5 m)."""
WALKING_SPEED_MPS = (1.34, 0.20)
"""Mean and standard deviation of free walking speed on sidewalks (about 1.3-1.4 m/s in field counts)."""
CYCLIST_SIZE_M = (1.75, 0.60, 1.75)
"""Bicycle with rider: a 1.75 m long bicycle, 0.6 m handlebar, rider's head 1.75 m above the road."""
CYCLING_SPEED_MPS = (4.2, 0.8)
"""Mean and standard deviation of urban cycling speed (about 15 km/h)."""


def _place(path, s: np.ndarray, d: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s = np.asarray(s, dtype=np.float64)
    x, y = path.point(s, np.broadcast_to(d, s.shape))
    return x, y, path.pose(s)[2]


def add_bollards(net, path, s: np.ndarray, d: float, count: int = 5, spacing_m: float = 1.5) -> None:
    """Rows of ``count`` bollards ``spacing_m`` apart, centred at arc lengths ``s``, offset ``d`` (m)."""
    along = (np.arange(count) - (count - 1) / 2) * spacing_m
    x, y, _ = _place(path, (np.asarray(s)[:, None] + along[None, :]).ravel(), d)
    n = len(x)
    net.add_cylinders(np.column_stack([x, y, np.zeros(n), np.full(n, BOLLARD_RADIUS_M),
                                       np.full(n, BOLLARD_HEIGHT_M)]), int(Material.METAL))
    size = 2 * BOLLARD_RADIUS_M
    net.add_props("bollard", np.column_stack([x, y, np.zeros(n), np.full(n, size), np.full(n, size),
                                              np.full(n, BOLLARD_HEIGHT_M), np.zeros(n)]))


def add_bike_racks(net, path, s: np.ndarray, d: float, stands: int = 4) -> None:
    """Racks of ``stands`` Sheffield stands across the sidewalk, centred at arc lengths ``s``."""
    along = (np.arange(stands) - (stands - 1) / 2) * STAND_SPACING_M
    x, y, yaw = _place(path, (np.asarray(s)[:, None] + along[None, :]).ravel(), d)
    n = len(x)
    net.add_boxes(np.column_stack([x, y, np.zeros(n), np.full(n, STAND_LENGTH_M), np.full(n, 0.05),
                                   np.full(n, STAND_HEIGHT_M), yaw + math.pi / 2]), int(Material.METAL))
    cx, cy, cyaw = _place(path, np.asarray(s, dtype=np.float64), d)
    k = len(cx)
    net.add_props("bike_rack", np.column_stack([cx, cy, np.zeros(k), np.full(k, stands * STAND_SPACING_M),
                                                np.full(k, STAND_LENGTH_M), np.full(k, STAND_HEIGHT_M), cyaw]))


def add_barriers(net, path, s0: np.ndarray, d: float, count: int = 4) -> None:
    """Lines of ``count`` barriers end to end from arc lengths ``s0`` on, offset ``d`` (m)."""
    length, width, height = BARRIER_SIZE_M
    s = (np.asarray(s0)[:, None] + (np.arange(count) + 0.5)[None, :] * length).ravel()
    x, y, yaw = _place(path, s, d)
    n = len(x)
    boxes = np.column_stack([x, y, np.zeros(n), np.full(n, length * 0.98), np.full(n, width),
                             np.full(n, height), yaw])
    net.add_boxes(boxes, int(Material.PLASTIC))
    net.add_props("barrier", boxes)


def add_signs(net, path, s: np.ndarray, d: float) -> None:
    """Signs on posts at arc lengths ``s``, offset ``d`` (m), their plates facing the traffic."""
    x, y, yaw = _place(path, s, d)
    n = len(x)
    net.add_cylinders(np.column_stack([x, y, np.zeros(n), np.full(n, 0.04), np.full(n, SIGN_POST_HEIGHT_M
                                                                                      + SIGN_PLATE_M)]),
                      int(Material.METAL))
    net.add_boxes(np.column_stack([x, y, np.full(n, SIGN_POST_HEIGHT_M), np.full(n, 0.03),
                                   np.full(n, SIGN_PLATE_M), np.full(n, SIGN_PLATE_M), yaw]), int(Material.SIGN))
    net.add_props("sign", np.column_stack([x, y, np.zeros(n), np.full(n, 0.1), np.full(n, SIGN_PLATE_M),
                                           np.full(n, SIGN_POST_HEIGHT_M + SIGN_PLATE_M), yaw]))


def add_garden_wall(net, path, d: float, s_from: float, s_to: float, rng: np.random.Generator,
                    gate_share: float = 0.2) -> None:
    """A wall 0.25 m thick and 1.5-2.2 m high along ``path`` at offset ``d``, in 2 m panels of which
    ``gate_share`` are left out (gates and gaps)."""
    s = np.arange(s_from + 1.0, s_to - 1.0, 2.0)
    s = s[rng.random(len(s)) >= gate_share]
    if not len(s):
        return
    x, y, yaw = _place(path, s, d)
    n = len(x)
    boxes = np.column_stack([x, y, np.zeros(n), np.full(n, 2.0), np.full(n, 0.25),
                             np.full(n, rng.uniform(1.5, 2.2)), yaw])
    net.add_boxes(boxes, int(Material.CONCRETE))
    net.add_props("wall", boxes)


FOLIAGE_CLUMP_M = 0.5
"""Edge of the cells a shrub's or hedge's foliage is drawn in, m: leaf clumps of privet, box or
laurel hedging are 0.3-0.6 m across, with gaps between them that a laser beam passes."""
FOLIAGE_FILL = 0.45
"""Share of a shrub's cells that hold a clump: trimmed hedges and garden shrubs let a LiDAR see
0.3-1 m into them (returns spread through the crown, not on one surface)."""
HEDGE_SIZE_M = ((3.0, 15.0), (0.6, 1.2), (0.8, 1.8))
"""Length, depth and height ranges of a garden hedge, m (clipped hedges along front gardens and
car parks are about 1-1.8 m high and 0.5-1 m deep)."""
SHRUB_SIZE_M = ((1.0, 2.6), (0.6, 1.9))
"""Diameter and height ranges of a free-standing garden shrub, m."""


def _foliage(net, cx: float, cy: float, yaw: float, length: float, width: float, height: float,
             rng: np.random.Generator, round_plan: bool) -> None:
    """Leaf clumps filling a box (or, ``round_plan``, the ellipse inside it) at a share
    :data:`FOLIAGE_FILL` of its cells, as FOLIAGE boxes; one prop envelope ``shrub``."""
    c = FOLIAGE_CLUMP_M
    nu, nv, nw = (max(1, int(round(v / c))) for v in (length, width, height))
    u = (np.arange(nu) + 0.5) / nu - 0.5
    v = (np.arange(nv) + 0.5) / nv - 0.5
    w = (np.arange(nw) + 0.5) / nw
    uu, vv, ww = (a.ravel() for a in np.meshgrid(u, v, w, indexing="ij"))
    inside = (uu ** 2 + vv ** 2 <= 0.25) if round_plan else np.ones(uu.size, bool)
    take = inside & (rng.random(uu.size) < FOLIAGE_FILL)
    k = int(take.sum())
    if k == 0:
        return
    size = rng.uniform(0.6, 1.0, (k, 3)) * np.array([length / nu, width / nv, height / nw])
    du, dv = uu[take] * length, vv[take] * width
    cos, sin = math.cos(yaw), math.sin(yaw)
    boxes = np.column_stack([cx + cos * du - sin * dv, cy + sin * du + cos * dv,
                             ww[take] * height - size[:, 2] / 2, size, np.full(k, yaw)])
    boxes[:, 2] = np.maximum(boxes[:, 2], 0.0)
    net.add_boxes(boxes, int(Material.FOLIAGE))
    net.add_props("shrub", np.array([[cx, cy, 0.0, length, width, height, yaw]]))


def add_hedge(net, path, s: float, d: float, rng: np.random.Generator) -> None:
    """A clipped hedge along ``path`` starting at arc length ``s``, centred at offset ``d`` (m)."""
    length, depth, height = (rng.uniform(*r) for r in HEDGE_SIZE_M)
    x, y, yaw = _place(path, np.array([s + length / 2]), d)
    _foliage(net, float(x[0]), float(y[0]), float(yaw[0]), length, depth, height, rng, round_plan=False)


def add_shrubs(net, path, s: np.ndarray, d: np.ndarray, rng: np.random.Generator) -> None:
    """Free-standing shrubs at arc lengths ``s`` and offsets ``d`` (m) along ``path``."""
    x, y, yaw = _place(path, s, d)
    for i in range(len(x)):
        diameter, height = (rng.uniform(*r) for r in SHRUB_SIZE_M)
        _foliage(net, float(x[i]), float(y[i]), float(yaw[i]), diameter, diameter, height, rng,
                 round_plan=True)


@dataclass
class Walkers:
    """Pedestrians and cyclists moving at constant speed along paths (s wraps on every path)."""

    paths: list = field(default_factory=list)
    path_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    s0: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Arc length at scenario time 0, m."""
    d: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Lateral offset from the path, m (positive left)."""
    speed: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Signed speed along the path, m/s (negative: against the path's direction)."""
    cyclist: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    size: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(K, 3) envelope length, width, height, m."""

    def add(self, path, s0: np.ndarray, d: np.ndarray, speed: np.ndarray, cyclist: bool,
            size: np.ndarray) -> None:
        """Append walkers on ``path`` (arrays of one length)."""
        if path not in self.paths:
            self.paths.append(path)
        k = len(s0)
        self.path_index = np.concatenate([self.path_index, np.full(k, self.paths.index(path), np.int64)])
        self.s0 = np.concatenate([self.s0, s0])
        self.d = np.concatenate([self.d, d])
        self.speed = np.concatenate([self.speed, speed])
        self.cyclist = np.concatenate([self.cyclist, np.full(k, cyclist)])
        self.size = np.vstack([self.size, size])

    def __len__(self) -> int:
        return len(self.s0)

    def boxes_at(self, t: float, index: np.ndarray | None = None) -> np.ndarray:
        """(K, 7) envelopes (cx, cy, z_bottom 0, l, w, h, yaw) at scenario time ``t`` (s) of the
        walkers ``index`` (default: all)."""
        index = np.arange(len(self)) if index is None else np.asarray(index, dtype=np.int64)
        out = np.zeros((len(index), 7))
        on = self.path_index[index]
        for i in np.unique(on):
            m = on == i
            k = index[m]
            path = self.paths[int(i)]
            s = np.mod(self.s0[k] + self.speed[k] * t, path.length)
            x, y, yaw = _place(path, s, self.d[k])
            out[m, 0], out[m, 1] = x, y
            out[m, 6] = np.where(self.speed[k] < 0, yaw + math.pi, yaw)
        out[:, 3:6] = self.size[index]
        return out


def walker_scene(boxes: np.ndarray, cyclist: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scene geometry of walkers with envelopes ``boxes`` (z_bottom on the ground): pedestrians as
    cylinders of clothing, cyclists as a thin metal bicycle (to 0.95 m) and a rider above it.
    Returns boxes, their materials, cylinders, their materials."""
    ped, cyc = boxes[~cyclist], boxes[cyclist]
    cylinders = np.column_stack([ped[:, 0], ped[:, 1], ped[:, 2], 0.5 * ped[:, 4], ped[:, 5]])
    bike = cyc.copy()
    bike[:, 4], bike[:, 5] = 0.08, 0.95
    rider = cyc.copy()
    rider[:, 2] += 0.95
    rider[:, 3], rider[:, 4], rider[:, 5] = 0.5, 0.45, cyc[:, 5] - 0.95
    parts = np.vstack([bike, rider])
    materials = np.concatenate([np.full(len(cyc), int(Material.METAL), np.uint8),
                                np.full(len(cyc), int(Material.CLOTH), np.uint8)])
    return parts, materials, cylinders, np.full(len(ped), int(Material.CLOTH), np.uint8)


def add_walkers(net, path, d_band: tuple[float, float], per_km: float, cyclists_per_km: float,
                rng: np.random.Generator) -> None:
    """Pedestrians (``per_km``) and cyclists (``cyclists_per_km``) on both sidewalks of ``path``,
    at lateral offsets |d| in ``d_band`` (m), walking either way."""
    for side in (-1, 1):
        for cyclist, density in ((False, per_km), (True, cyclists_per_km)):
            k = int(rng.poisson(density * path.length / 1000.0))
            if not k:
                continue
            mean, sd = CYCLING_SPEED_MPS if cyclist else WALKING_SPEED_MPS
            speed = np.maximum(rng.normal(mean, sd, k), 0.3) * rng.choice([-1.0, 1.0], k)
            if cyclist:
                size = np.tile(CYCLIST_SIZE_M, (k, 1))
            else:
                size = np.column_stack([np.full(k, 2 * PEDESTRIAN_RADIUS_M), np.full(k, 2 * PEDESTRIAN_RADIUS_M),
                                        rng.normal(*PEDESTRIAN_HEIGHT_M, k)])
            net.walkers.add(path, rng.uniform(0, path.length, k), side * rng.uniform(*d_band, k), speed,
                            cyclist, size)
