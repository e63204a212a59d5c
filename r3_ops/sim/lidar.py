"""VLP-16 Hi-Res ray caster: one full 360-degree sweep against a :class:`~r3_ops.sim.scene.Scene`.

Model (REFERENCE §4):

- 16 lasers at the listed elevations, fired in that order (the order is the ``ring`` index), 2.304 us
  apart; ``azimuth_steps`` firing cycles per revolution at ``rate_hz``. The head spins clockwise seen
  from above (as a Velodyne does), starting at ``start_azimuth_deg`` (sensor frame, ccw from +x); a
  point's ``time`` is its firing time since the sweep start, and each laser's azimuth includes its
  in-cycle firing offset.
- Each ray returns the nearest of: the ground heightmap (bilinear surface between cell centres,
  solved exactly per cell after a coarse-tile / block traversal that skips tiles whose ground
  stays below the ray (tilted bounding planes), so curbs' steep steps show), oriented boxes (slab
  test), vertical cylinders (side and caps). ``occluders`` block rays and return nothing (the ego
  body). A hit closer than ``min_range_m`` or farther than ``max_range_m`` gives no return.
- Range noise (Gaussian, ``range_noise_m``), quantisation (``range_quantum_m``), random dropout, and
  surfaces that reflect only some rays and let the others pass on to what lies behind (glass:
  ``scene.RETURN_PROBABILITY``; one uniform draw per ray decides, so a ray that passes one window
  passes the car's other windows too).
- Intensity: ``255 * reflectivity(material) * (ambient + (1 - ambient) * cos(incidence))`` rounded
  to an integer 0..255, as the VLP-16 reports calibrated reflectivity in 8 bits (user manual,
  "Calibrated Reflectivity"); integers also compress (zstd) to about 0.8 of the bytes of
  continuous values.
- Motion within the sweep (issue 12: the ego and the traffic move during the 100 ms of a turn):
  :func:`cast_sweep` takes the sensor pose and the scene at ``motion.reference_s`` after the sweep
  start, the sensor's velocity and yaw rate, and every object's velocity (``Scene`` velocities);
  each ray is cast from the sensor pose at its own firing time against the objects where they are
  then (constant velocities over the sweep: at 100 ms the neglected acceleration moves a car by
  under 1 cm, its yaw rate turns it by under 0.03 rad). ``occluders`` (the ego body) move rigidly
  with the sensor.

Objects are culled once per sweep per azimuth bin (sensor-frame azimuth intervals of their bounding
corners at the reference time, widened by how far they can move relative to the sensor and by the
sensor's turn during the sweep), so a ray only tests the few objects in its direction. All per-ray
work runs in one numba kernel.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from types import MappingProxyType

import numpy as np
from numba import njit

from r3_ops.logformat.contract import POINT_DTYPE
from r3_ops.sim.scene import REFLECTIVITY, RETURN_PROBABILITY, Scene
from r3_ops.config.sim import VLP16_HIRES, LidarConfig


OCCLUDER_MATERIAL = 255
"""Internal material code of boxes that block rays without returning (never in a :class:`Scene`)."""

_LASER_FIRING_S = 2.304e-6
"""VLP-16 time between two consecutive lasers of one firing cycle, s."""


def mount_pose(x: float, y: float, z: float, yaw_deg: float) -> np.ndarray:
    """Read-only 4x4 pose at (x, y, z), m, turned ``yaw_deg`` about z (a sensor mount)."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    pose[:3, 3] = (x, y, z)
    pose.setflags(write=False)
    return pose


@dataclass(frozen=True)
class SweepMotion:
    """How the sensor moves during one sweep: constant velocity and yaw rate (world frame) about
    the pose given at ``reference_s`` after the sweep start."""

    velocity_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Sensor origin velocity, world x, y, z, m/s."""
    yaw_rate_rps: float = 0.0
    """Turn rate about the world z axis, rad/s (ccw positive)."""
    reference_s: float = 0.0
    """Time after the sweep start at which the sensor pose, the scene and the occluders hold, s."""

    def __post_init__(self) -> None:
        values = (*self.velocity_mps, self.yaw_rate_rps, self.reference_s)
        if len(self.velocity_mps) != 3 or not all(np.isfinite(values)):
            raise ValueError(f"SweepMotion: need a finite 3-vector velocity, yaw rate and reference time, got {self}")

    @classmethod
    def between(cls, first: np.ndarray, last: np.ndarray, sweep_s: float, reference_s: float) -> SweepMotion:
        """The constant velocity and yaw rate that take the sensor from pose ``first`` (4x4, world
        <- sensor, at the sweep start) to ``last`` (``sweep_s`` later)."""
        turn = np.arctan2(last[1, 0], last[0, 0]) - np.arctan2(first[1, 0], first[0, 0])
        return cls(tuple(float(v) for v in (last[:3, 3] - first[:3, 3]) / sweep_s),
                   float((turn + np.pi) % (2 * np.pi) - np.pi) / sweep_s, reference_s)


STATIC = SweepMotion()
"""A sensor at rest for the whole sweep."""


@dataclass(frozen=True)
class SensorRig:
    """The ego car's body envelope and LiDAR mounts, in base_link.

    base_link: x forward, y left, z up, origin on the ground under the rear-axle centre.
    """

    body: tuple[float, float, float, float, float, float]
    """x_min, x_max, y_min, y_max, z_min, z_max of the ego body box, m (z_min below the ground so
    nothing under the car can be seen)."""
    mounts: Mapping[str, np.ndarray] = field(default_factory=dict)
    """Sensor name -> 4x4 ``base_link <- sensor`` transform (sensor x forward, y left, z up)."""

    def __post_init__(self) -> None:
        x0, x1, y0, y1, _, _ = self.body
        for name, pose in self.mounts.items():
            px, py, _ = np.asarray(pose)[:3, 3]
            if x0 < px < x1 and y0 < py < y1:
                raise ValueError(f"SensorRig: mount {name!r} at ({px:.2f}, {py:.2f}) is inside the body box")


# Hyundai Ioniq: length 4.47 m, width 1.82 m, height 1.45 m, wheelbase 2.70 m, rear overhang 0.80 m.
# The three VLP-16 sit just outside the body's corners (front) and rear face, 0.55-0.65 m high,
# yawed outwards: each front sensor sees about 270 degrees, the rear one about 180.
DEFAULT_RIG = SensorRig(
    body=(-0.80, 3.67, -0.91, 0.91, -0.20, 1.45),
    mounts=MappingProxyType({
        "front_left": mount_pose(3.72, 0.96, 0.62, 45.0),
        "front_right": mount_pose(3.72, -0.96, 0.62, -45.0),
        "rear": mount_pose(-0.86, 0.0, 0.58, 180.0),
    }),
)


def ego_body_box(world_from_base: np.ndarray, rig: SensorRig) -> np.ndarray:
    """The ego body as a (1, 7) occluder box in the world (cx, cy, z_bottom, length, width, height, yaw).

    Boxes only carry yaw; under pitch or roll the box's vertical extent is widened to enclose the
    tilted body (its footprint is kept, so the sensors stay outside).
    """
    x0, x1, y0, y1, z0, z1 = rig.body
    pose = np.asarray(world_from_base, dtype=np.float64)
    corners = np.array([[x, y, z, 1.0] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)])
    world = corners @ pose.T
    centre = pose @ np.array([(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2, 1.0])
    yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
    z_bottom, z_top = float(world[:, 2].min()), float(world[:, 2].max())
    return np.array([[centre[0], centre[1], z_bottom, x1 - x0, y1 - y0, z_top - z_bottom, yaw]])


@lru_cache(maxsize=8)
def _ray_table(config: LidarConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sensor-frame unit directions (n, 3), azimuths (n,), rings (n,), times (n,), azimuth bins (n,)."""
    steps, lasers = config.azimuth_steps, len(config.elevations_deg)
    cycle_s = 1.0 / (config.rate_hz * steps)
    step_rad = 2.0 * np.pi / steps
    ring = np.tile(np.arange(lasers, dtype=np.uint16), steps)
    cycle = np.repeat(np.arange(steps, dtype=np.float64), lasers)
    time = cycle * cycle_s + ring * _LASER_FIRING_S
    azimuth = np.radians(config.start_azimuth_deg) - step_rad * (time / cycle_s)
    azimuth = np.mod(azimuth + np.pi, 2.0 * np.pi) - np.pi
    elevation = np.radians(np.asarray(config.elevations_deg, dtype=np.float64))[ring]
    direction = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                          np.sin(elevation)], axis=1)
    bins = _azimuth_bin(azimuth, config.azimuth_bins)
    for array in (direction, azimuth, ring, time, bins):
        array.setflags(write=False)
    return direction, azimuth, ring, time.astype(np.float32), bins


def _azimuth_bin(azimuth: np.ndarray, n_bins: int) -> np.ndarray:
    return np.minimum(((azimuth + np.pi) * (n_bins / (2.0 * np.pi))).astype(np.int64), n_bins - 1)


@njit(cache=True, error_model="numpy")
def _tile_planes(height: np.ndarray, cells: int) -> np.ndarray:
    """Upper bounding planes of square tiles of ``cells`` x ``cells`` bilinear cells: (nty, ntx, 3)
    (c0, cu, cv) with ``height <= c0 + cu * u + cv * v`` over the whole tile, u and v in cell units
    (corner column and row indices). Tile (tj, ti) spans corner rows tj * cells .. (tj + 1) * cells
    (the last one shared, clamped to the grid).

    The plane is the least-squares plane of the tile's corner heights raised by their largest
    residual (plus 1e-6 m for rounding): a bilinear cell minus a plane is bilinear and takes its
    maximum at a corner, so the bound holds between the corners too. On a grade or a road's crown a
    tilted bound is far tighter than the tile's maximum height, so a grazing ray dips under it only
    near where it meets the ground.
    """
    ny, nx = height.shape
    nty = (ny - 2) // cells + 1
    ntx = (nx - 2) // cells + 1
    out = np.empty((nty, ntx, 3))
    for tj in range(nty):
        j0, j1 = tj * cells, min((tj + 1) * cells, ny - 1)
        for ti in range(ntx):
            i0, i1 = ti * cells, min((ti + 1) * cells, nx - 1)
            count = (j1 - j0 + 1) * (i1 - i0 + 1)
            mu, mv = 0.5 * (i0 + i1), 0.5 * (j0 + j1)
            mean, su, sv, suu, svv = 0.0, 0.0, 0.0, 0.0, 0.0
            for j in range(j0, j1 + 1):
                for i in range(i0, i1 + 1):
                    h = np.float64(height[j, i])
                    mean += h
                    su += (i - mu) * h
                    sv += (j - mv) * h
                    suu += (i - mu) * (i - mu)
                    svv += (j - mv) * (j - mv)
            mean /= count
            cu = su / suu if suu > 0.0 else 0.0  # the corner grid is a full rectangle: u, v uncorrelated
            cv = sv / svv if svv > 0.0 else 0.0
            c0 = mean - cu * mu - cv * mv
            top = -np.inf
            for j in range(j0, j1 + 1):
                for i in range(i0, i1 + 1):
                    top = max(top, height[j, i] - (c0 + cu * i + cv * j))
            out[tj, ti, 0] = c0 + top + 1e-6
            out[tj, ti, 1] = cu
            out[tj, ti, 2] = cv
    return out


_COARSE = 8
"""Blocks per side of a coarse ground tile."""

_GROUND_CACHE: list = [None, 0, None]
"""Last read-only height array, its block size and its :func:`_ground_tiles` (sensors share a ground)."""


def _ground_tiles(height: np.ndarray, block: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """Bounding planes of blocks, of coarse tiles and of the whole grid (:func:`_tile_planes`; the
    last as (c0, cu, cv)), min and max of ``height``; cached for the last read-only array (a
    Heightmap's arrays are read-only views; writable ones are recomputed every call)."""
    if not height.flags.writeable and _GROUND_CACHE[0] is height and _GROUND_CACHE[1] == block:
        return _GROUND_CACHE[2]
    tiles = (_tile_planes(height, block), _tile_planes(height, block * _COARSE),
             _tile_planes(height, max(height.shape))[0, 0].copy(), float(height.min()), float(height.max()))
    if not height.flags.writeable:
        _GROUND_CACHE[:] = [height, block, tiles]
    return tiles


@njit(cache=True, error_model="numpy")
def _cull(boxes: np.ndarray, box_velocity: np.ndarray, box_group: np.ndarray, groups: np.ndarray,
          group_velocity: np.ndarray, cylinders: np.ndarray, cylinder_velocity: np.ndarray,
          sensor_from_world: np.ndarray, sensor_velocity: np.ndarray, yaw_rate: float, half_span: float,
          max_range: float, n_bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSR lists of object indices per azimuth bin (boxes first, then cylinders offset by N) for a
    whole sweep, and each object's nearest possible hit (m along any ray of the sweep).

    An object is listed in every bin its corners span at the reference time (``sensor_from_world``),
    widened by the angle its largest displacement relative to the sensor within ``half_span`` s of
    it subtends, and by the sensor's turn in that time (plus 10 % for a tilted sensor axis); an
    object that may come within that displacement of the sensor's vertical axis is listed in every
    bin. Each bin lists its objects nearest first (a box in a group by its group's envelope, so a
    vehicle's parts stay consecutive), so a ray can stop at the first whose nearest possible hit
    lies beyond its best hit so far."""
    n_box = boxes.shape[0]
    n_obj = n_box + cylinders.shape[0]
    lo = np.zeros(n_obj, dtype=np.int64)
    count = np.zeros(n_obj, dtype=np.int64)  # bins covered, 0 = culled
    near = np.zeros(n_obj)
    corners = np.empty((8, 3))
    turn = 1.1 * abs(yaw_rate) * half_span + 1e-4
    R = sensor_from_world
    group_near = np.empty(groups.shape[0])
    for g in range(groups.shape[0]):
        gx, gy, gzb, gl, gw, gh, _ = groups[g]
        gz = gzb + 0.5 * gh
        px = R[0, 0] * gx + R[0, 1] * gy + R[0, 2] * gz + R[0, 3]
        py = R[1, 0] * gx + R[1, 1] * gy + R[1, 2] * gz + R[1, 3]
        pz = R[2, 0] * gx + R[2, 1] * gy + R[2, 2] * gz + R[2, 3]
        rvx, rvy = group_velocity[g, 0] - sensor_velocity[0], group_velocity[g, 1] - sensor_velocity[1]
        rvz = -sensor_velocity[2]
        group_near[g] = max(0.0, np.sqrt(px * px + py * py + pz * pz)
                            - np.sqrt(0.25 * (gl * gl + gw * gw + gh * gh))
                            - np.sqrt(rvx * rvx + rvy * rvy + rvz * rvz) * half_span)
    for k in range(n_obj):
        if k < n_box:
            cx, cy, zb, length, width, height, yaw = boxes[k]
            vx, vy = box_velocity[k, 0], box_velocity[k, 1]
            c, s = np.cos(yaw), np.sin(yaw)
            hl, hw = 0.5 * length, 0.5 * width
            m = 0
            for a in (-1.0, 1.0):
                for b in (-1.0, 1.0):
                    for zz in (zb, zb + height):
                        corners[m, 0] = cx + c * a * hl - s * b * hw
                        corners[m, 1] = cy + s * a * hl + c * b * hw
                        corners[m, 2] = zz
                        m += 1
            radius = np.sqrt(hl * hl + hw * hw + 0.25 * height * height)
            cz = zb + 0.5 * height
        else:
            cx, cy, zb, r, height = cylinders[k - n_box]
            vx, vy = cylinder_velocity[k - n_box, 0], cylinder_velocity[k - n_box, 1]
            m = 0
            for a in (-1.0, 1.0):
                for b in (-1.0, 1.0):
                    for zz in (zb, zb + height):
                        corners[m, 0] = cx + a * r
                        corners[m, 1] = cy + b * r
                        corners[m, 2] = zz
                        m += 1
            radius = np.sqrt(2.0 * r * r + 0.25 * height * height)
            cz = zb + 0.5 * height
        rvx, rvy, rvz = vx - sensor_velocity[0], vy - sensor_velocity[1], -sensor_velocity[2]
        moved = np.sqrt(rvx * rvx + rvy * rvy + rvz * rvz) * half_span
        scx = R[0, 0] * cx + R[0, 1] * cy + R[0, 2] * cz + R[0, 3]
        scy = R[1, 0] * cx + R[1, 1] * cy + R[1, 2] * cz + R[1, 3]
        scz = R[2, 0] * cx + R[2, 1] * cy + R[2, 2] * cz + R[2, 3]
        near[k] = max(0.0, np.sqrt(scx * scx + scy * scy + scz * scz) - radius - moved)
        if near[k] > max_range:
            continue
        if k < n_box and box_group[k] >= 0:
            near[k] = min(near[k], group_near[box_group[k]])
        r_xy = np.sqrt(scx * scx + scy * scy)
        if r_xy <= radius + moved + 1e-9:
            lo[k] = 0
            count[k] = n_bins
            continue
        widen = np.arcsin(min(1.0, moved / (r_xy - radius))) + turn
        phi_c = np.arctan2(scy, scx)
        rel_min, rel_max = np.inf, -np.inf
        for m in range(8):
            px = R[0, 0] * corners[m, 0] + R[0, 1] * corners[m, 1] + R[0, 2] * corners[m, 2] + R[0, 3]
            py = R[1, 0] * corners[m, 0] + R[1, 1] * corners[m, 1] + R[1, 2] * corners[m, 2] + R[1, 3]
            rel = np.arctan2(py, px) - phi_c
            if rel > np.pi:
                rel -= 2.0 * np.pi
            elif rel < -np.pi:
                rel += 2.0 * np.pi
            rel_min = min(rel_min, rel)
            rel_max = max(rel_max, rel)
        b_lo = int(np.floor((phi_c + rel_min - widen - 1e-6 + np.pi) * n_bins / (2.0 * np.pi)))
        b_hi = int(np.floor((phi_c + rel_max + widen + 1e-6 + np.pi) * n_bins / (2.0 * np.pi)))
        lo[k] = b_lo
        count[k] = min(b_hi - b_lo + 1, n_bins)
    per_bin = np.zeros(n_bins + 1, dtype=np.int64)
    for k in range(n_obj):
        for q in range(count[k]):
            per_bin[(lo[k] + q) % n_bins + 1] += 1
    for b in range(n_bins):
        per_bin[b + 1] += per_bin[b]
    items = np.empty(per_bin[n_bins], dtype=np.int64)
    fill = per_bin[:n_bins].copy()
    for k in np.argsort(near, kind="mergesort"):  # stable: a group's parts keep their order
        for q in range(count[k]):
            b = (lo[k] + q) % n_bins
            items[fill[b]] = k
            fill[b] += 1
    return per_bin, items, near


@njit(cache=True, error_model="numpy", inline="always")
def _dda_axis(o, d, t0, origin, inv_cell, cell, rd, last):
    """Start of a grid walk along one axis: the ray ``o + d t`` at ``t0`` on cells of size ``cell``
    (``inv_cell`` = 1 / ``cell``) from ``origin``; ``rd`` = 1 / ``d`` (unused when zero).

    Returns (cell index clamped to 0..``last``, t of the next cell boundary, t between
    boundaries, index step, d in cells per unit t).
    """
    u0 = (o + d * t0 - origin) * inv_cell
    du = d * inv_cell
    i = min(max(int(np.floor(u0)), 0), last)
    if du != 0.0:
        next_u = (i + (1 if du > 0 else 0) - u0) * (rd * cell) + t0
        delta_u = abs(rd * cell)
    else:
        next_u = np.inf
        delta_u = np.inf
    return i, next_u, delta_u, 1 if du > 0 else -1, du


@njit(cache=True, error_model="numpy", inline="always")
def _dda_step(s1, t1, i, j, next_u, next_v, delta_u, delta_v, step_i, step_j, last_i, last_j):
    """One step of a grid walk past the boundary at ``s1``: (i, j, next_u, next_v, still on the
    grid and before ``t1``)."""
    if s1 >= t1:
        return i, j, next_u, next_v, False
    if next_u <= next_v:
        i += step_i
        return i, j, next_u + delta_u, next_v, 0 <= i <= last_i
    j += step_j
    return i, j, next_u, next_v + delta_v, 0 <= j <= last_j


@njit(cache=True, error_model="numpy", inline="always")
def _patch_hit(ox, oy, oz, dx, dy, dz, rdx, rdy, t0, t1, x0, y0, inv_res, height, result):
    """First ground crossing of the ray in [t0, t1], walking the bilinear cells it crosses.

    ``rdx``, ``rdy`` are 1 / dx, 1 / dy (unused when zero). Writes (t, cell u, cell v, i, j) into
    ``result`` and returns True on a hit.
    """
    ny, nx = height.shape
    i, next_u, delta_u, step_i, du = _dda_axis(ox, dx, t0, x0, inv_res, 1.0 / inv_res, rdx, nx - 2)
    j, next_v, delta_v, step_j, dv = _dda_axis(oy, dy, t0, y0, inv_res, 1.0 / inv_res, rdy, ny - 2)
    s0 = t0
    while s0 < t1:
        s1 = min(next_u, next_v, t1)
        h00 = height[j, i]
        h10 = height[j, i + 1]
        h01 = height[j + 1, i]
        h11 = height[j + 1, i + 1]
        z0 = oz + dz * s0
        z1 = oz + dz * s1
        top = max(max(h00, h10), max(h01, h11))
        if min(z0, z1) <= top:
            pu = (ox + dx * s0 - x0) * inv_res - i
            pv = (oy + dy * s0 - y0) * inv_res - j
            a = h10 - h00
            b = h01 - h00
            c = h00 - h10 - h01 + h11
            qa = -c * du * dv
            qb = dz - (a * du + b * dv + c * (pu * dv + pv * du))
            qc = z0 - (h00 + a * pu + b * pv + c * pu * pv)
            length = s1 - s0
            tau = -1.0
            if qc <= 0.0:
                tau = 0.0
            elif abs(qa) < 1e-12:
                if qb < 0.0:
                    tau = -qc / qb
            else:
                disc = qb * qb - 4.0 * qa * qc
                if disc >= 0.0:
                    sq = np.sqrt(disc)
                    q = -0.5 * (qb + sq) if qb >= 0.0 else -0.5 * (qb - sq)
                    r1 = q / qa
                    r2 = qc / q if q != 0.0 else np.inf
                    lo_r, hi_r = min(r1, r2), max(r1, r2)
                    tau = lo_r if lo_r >= 0.0 else hi_r
            if 0.0 <= tau <= length:
                result[0] = s0 + tau
                result[1] = min(max(pu + du * tau, 0.0), 1.0)
                result[2] = min(max(pv + dv * tau, 0.0), 1.0)
                result[3] = i
                result[4] = j
                return True
        i, j, next_u, next_v, more = _dda_step(s1, t1, i, j, next_u, next_v, delta_u, delta_v,
                                               step_i, step_j, nx - 2, ny - 2)
        if not more:
            break
        s0 = s1
    return False


@njit(cache=True, error_model="numpy", inline="always")
def _tiles_start(ox, oy, dx, dy, rdx, rdy, t0, x0, y0, inv_res, cells, planes):
    """A walk of the ray from ``t0`` through square tiles of ``cells`` x ``cells`` cells bounded
    by ``planes`` (:func:`_tile_planes`): (state, fixed steps) for :func:`_next_dip`."""
    nty, ntx = planes.shape[0], planes.shape[1]
    bi, next_u, delta_u, step_i, _ = _dda_axis(ox, dx, t0, x0, inv_res / cells, cells / inv_res, rdx,
                                               ntx - 1)
    bj, next_v, delta_v, step_j, _ = _dda_axis(oy, dy, t0, y0, inv_res / cells, cells / inv_res, rdy,
                                               nty - 1)
    return (bi, bj, next_u, next_v, t0, True), (delta_u, delta_v, step_i, step_j, ntx - 1, nty - 1)


@njit(cache=True, error_model="numpy", inline="always")
def _next_dip(state, steps, planes, ray, t1):
    """Advance a tile walk (:func:`_tiles_start`) to the next tile before ``t1`` whose bounding
    plane the ray dips under: (found, s0, s1 of the ray in that tile, the walk's new state).
    ``ray`` = (u, v, z, du, dv, dz): the ray in cell units (u, v) and metres (z) at t = 0 and per
    unit t. Ray height minus plane is linear in t, so its endpoints decide."""
    bi, bj, next_u, next_v, s0, more = state
    delta_u, delta_v, step_i, step_j, last_i, last_j = steps
    ou, ov, oz, du, dv, dz = ray
    while more and s0 < t1:
        s1 = min(next_u, next_v, t1)
        c0, cu, cv = planes[bj, bi, 0], planes[bj, bi, 1], planes[bj, bi, 2]
        gap0 = oz - c0 - cu * ou - cv * ov
        slope = dz - cu * du - cv * dv
        dips = min(gap0 + slope * s0, gap0 + slope * s1) <= 0.0
        bi, bj, next_u, next_v, more = _dda_step(s1, t1, bi, bj, next_u, next_v, delta_u, delta_v,
                                                 step_i, step_j, last_i, last_j)
        if dips:
            return True, s0, s1, (bi, bj, next_u, next_v, s1, more)
        s0 = s1
    return False, s0, s0, (bi, bj, next_u, next_v, s0, False)


@njit(cache=True, error_model="numpy", inline="always")
def _walk_coarse(ox, oy, oz, dx, dy, dz, rdx, rdy, t0, t1, x0, y0, inv_res, height, coarse_planes, cells,
                 fine_planes, fine_cells, result):
    """Walk the ray over [t0, t1] through coarse tiles of ``cells`` x ``cells`` cells bounded by
    ``coarse_planes``; descend into the ``fine_planes`` tiles (``fine_cells`` wide) of those the
    ray dips into, and solve in the cells of the fine tiles it dips into."""
    ray = ((ox - x0) * inv_res, (oy - y0) * inv_res, oz, dx * inv_res, dy * inv_res, dz)
    coarse, coarse_steps = _tiles_start(ox, oy, dx, dy, rdx, rdy, t0, x0, y0, inv_res, cells, coarse_planes)
    while True:
        found, c0, c1, coarse = _next_dip(coarse, coarse_steps, coarse_planes, ray, t1)
        if not found:
            return False
        fine, fine_steps = _tiles_start(ox, oy, dx, dy, rdx, rdy, c0, x0, y0, inv_res, fine_cells,
                                        fine_planes)
        while True:
            found, s0, s1, fine = _next_dip(fine, fine_steps, fine_planes, ray, c1)
            if not found:
                break
            if _patch_hit(ox, oy, oz, dx, dy, dz, rdx, rdy, s0, s1, x0, y0, inv_res, height, result):
                return True


@njit(cache=True, error_model="numpy", inline="always")
def _ground_span(ox, oy, oz, dx, dy, dz, rdx, rdy, t_max, x0, y0, inv_res, nx, ny, g_min, g_max, window_plane):
    """The part [t_lo, t_hi] of the ray over the grid, inside the ground's height band and under
    the whole window's bounding plane (empty when t_lo >= t_hi): only there can it hit the ground.
    A ray that climbs away from the plane (most above the horizon) is done in one test."""
    t_lo, t_hi = 0.0, t_max
    u0, v0 = (ox - x0) * inv_res, (oy - y0) * inv_res
    du, dv = dx * inv_res, dy * inv_res
    if du != 0.0:
        ta, tb = -u0 * (rdx / inv_res), (nx - 1 - u0) * (rdx / inv_res)
        t_lo, t_hi = max(t_lo, min(ta, tb)), min(t_hi, max(ta, tb))
    elif u0 < 0.0 or u0 > nx - 1:
        t_hi = -1.0
    if dv != 0.0:
        ta, tb = -v0 * (rdy / inv_res), (ny - 1 - v0) * (rdy / inv_res)
        t_lo, t_hi = max(t_lo, min(ta, tb)), min(t_hi, max(ta, tb))
    elif v0 < 0.0 or v0 > ny - 1:
        t_hi = -1.0
    if dz < 0.0:
        t_lo = max(t_lo, (g_max - oz) / dz)
        t_hi = min(t_hi, (g_min - oz) / dz + 1e-6)
    elif dz > 0.0:
        t_hi = min(t_hi, (g_max - oz) / dz + 1e-6)
    elif oz > g_max:
        t_hi = -1.0
    gap = oz - window_plane[0] - window_plane[1] * u0 - window_plane[2] * v0  # ray height over the plane
    slope = dz - window_plane[1] * du - window_plane[2] * dv
    if slope > 0.0:
        t_hi = min(t_hi, -gap / slope + 1e-6)
    elif slope < 0.0:
        t_lo = max(t_lo, -gap / slope - 1e-6)
    elif gap > 0.0:
        t_hi = -1.0
    return t_lo, t_hi


@njit(cache=True, error_model="numpy", inline="always")
def _slab_axis(lo, ld, half, ax, t_near, t_far, axis):
    """One axis of :func:`_slab`: the ray's interval inside the slab |x| <= ``half`` intersected
    with (``t_near``, ``t_far``); ``axis`` is the axis whose slab the ray enters last."""
    if abs(ld) < 1e-12:
        if abs(lo) > half:
            return np.inf, -np.inf, axis  # parallel to the slab and outside it: a miss
        return t_near, t_far, axis
    ta = (-half - lo) / ld
    tb = (half - lo) / ld
    if ta > tb:
        ta, tb = tb, ta
    if ta > t_near:
        t_near, axis = ta, ax
    return t_near, min(t_far, tb), axis


@njit(cache=True, error_model="numpy", inline="always")
def _slab(l0, l1, l2, d0, d1, d2, h0, h1, h2):
    """Slab test of the ray ``l + d t`` (in the box's own frame) against the box |x_i| <= ``h_i``:
    (t_near, t_far, axis of t_near); the ray misses when t_near > t_far."""
    t_near, t_far, axis = _slab_axis(l0, d0, h0, 0, -np.inf, np.inf, -1)
    if t_near <= t_far:
        t_near, t_far, axis = _slab_axis(l1, d1, h1, 1, t_near, t_far, axis)
    if t_near <= t_far:
        t_near, t_far, axis = _slab_axis(l2, d2, h2, 2, t_near, t_far, axis)
    return t_near, t_far, axis


@njit(cache=True, error_model="numpy")
def _box_entry(box, c, s, ox, oy, oz, dx, dy, dz):
    """Ray parameter where the ray (origin o, direction d) enters ``box`` (a Scene box row with its
    yaw's cosine ``c`` and sine ``s``): 0 when it starts inside, inf when it misses."""
    hh = 0.5 * box[5]
    px, py, pz = ox - box[0], oy - box[1], oz - (box[2] + hh)
    t_near, t_far, _ = _slab(c * px + s * py, -s * px + c * py, pz, c * dx + s * dy, -s * dx + c * dy, dz,
                             0.5 * box[3], 0.5 * box[4], hh)
    t_near = max(t_near, 0.0)
    return t_near if t_near <= t_far else np.inf


@njit(cache=True, error_model="numpy", inline="always")
def _occluded(occ_origin, occ_axes, occ_half, occ_bins, b, sx, sy, sz):
    """Nearest entry (ray parameter) of the sensor-frame ray from the origin along (sx, sy, sz), in
    azimuth bin ``b``, into the occluders (boxes in the sensor frame: the sensor origin in each box's
    frame, rows = the box's axes, half sizes, the bins each may be hit in); inf when it enters none."""
    t_min = np.inf
    for k in range(occ_origin.shape[0]):
        if not occ_bins[k, b]:
            continue
        a = occ_axes[k]
        t_near, t_far, _ = _slab(occ_origin[k, 0], occ_origin[k, 1], occ_origin[k, 2],
                                 a[0, 0] * sx + a[0, 1] * sy + a[0, 2] * sz, a[1, 0] * sx + a[1, 1] * sy + a[1, 2] * sz,
                                 a[2, 0] * sx + a[2, 1] * sy + a[2, 2] * sz, occ_half[k, 0], occ_half[k, 1],
                                 occ_half[k, 2])
        if 0.0 < t_near <= t_far:
            t_min = min(t_min, t_near)
    return t_min


@njit(cache=True, error_model="numpy")
def _cast(directions, bins, times, noise, uniform, world_from_sensor, sensor_velocity, yaw_rate, reference_s,
          boxes, box_velocity, box_material, box_group, groups, group_velocity, cylinders, cylinder_velocity,
          cylinder_material, occ_origin, occ_axes, occ_half, occ_bins, per_bin, items, near, x0, y0, resolution,
          height, ground_material, block_planes, block, coarse_planes, coarse, g_min, g_max, window_plane,
          reflectivity, return_probability, min_range, max_range, quantum, dropout, ambient,
          out_x, out_y, out_z, out_intensity, keep):
    n = directions.shape[0]
    n_box = boxes.shape[0]
    R = world_from_sensor
    inv_res = 1.0 / resolution
    ny, nx = height.shape
    result = np.empty(5)
    box_c = np.cos(boxes[:, 6])
    box_s = np.sin(boxes[:, 6])
    group_c = np.cos(groups[:, 6])
    group_s = np.sin(groups[:, 6])
    count = 0
    for r in range(n):
        sx, sy, sz = directions[r, 0], directions[r, 1], directions[r, 2]
        tau = times[r] - reference_s  # the ray's firing time relative to the scene's, s
        ox = R[0, 3] + sensor_velocity[0] * tau
        oy = R[1, 3] + sensor_velocity[1] * tau
        oz = R[2, 3] + sensor_velocity[2] * tau
        ex = R[0, 0] * sx + R[0, 1] * sy + R[0, 2] * sz
        ey = R[1, 0] * sx + R[1, 1] * sy + R[1, 2] * sz
        dz = R[2, 0] * sx + R[2, 1] * sy + R[2, 2] * sz
        turn = yaw_rate * tau
        if abs(turn) < 0.05:  # Taylor series, error below 3e-11 (libm's cos and sin cost a tenth of the kernel)
            t2 = turn * turn
            turn_c = 1.0 - t2 * (0.5 - t2 * (1.0 / 24.0))
            turn_s = turn * (1.0 - t2 * (1.0 / 6.0 - t2 * (1.0 / 120.0)))
        else:
            turn_c, turn_s = np.cos(turn), np.sin(turn)
        dx = turn_c * ex - turn_s * ey
        dy = turn_s * ex + turn_c * ey
        t_best = max_range + 1.0
        k_best = 1 << 62  # equal ranges go to the object listed first in the scene: any test order gives the same
        nx_w, ny_w, nz_w = 0.0, 0.0, 1.0
        material = -1
        if occ_origin.shape[0]:
            t_occ = _occluded(occ_origin, occ_axes, occ_half, occ_bins, bins[r], sx, sy, sz)
            if t_occ < t_best:
                t_best, material = t_occ, OCCLUDER_MATERIAL
        b = bins[r]
        last_group, skip_group = -1, False
        for q in range(per_bin[b], per_bin[b + 1]):
            k = items[q]
            if near[k] > t_best:
                break  # nearest first: nothing farther on in this bin can be hit before t_best
            if k < n_box:
                g = box_group[k]
                if g >= 0:
                    if g != last_group:  # a vehicle's parts are consecutive: one envelope test for them
                        last_group = g
                        entry = _box_entry(groups[g], group_c[g], group_s[g], ox - group_velocity[g, 0] * tau,
                                           oy - group_velocity[g, 1] * tau, oz, dx, dy, dz)
                        skip_group = entry > t_best
                    if skip_group:
                        continue
                c, s = box_c[k], box_s[k]
                hl, hw, hh = 0.5 * boxes[k, 3], 0.5 * boxes[k, 4], 0.5 * boxes[k, 5]
                px = ox - boxes[k, 0] - box_velocity[k, 0] * tau
                py = oy - boxes[k, 1] - box_velocity[k, 1] * tau
                pz = oz - (boxes[k, 2] + hh)
                lx, ly = c * dx + s * dy, -s * dx + c * dy
                t_near, t_far, axis = _slab(c * px + s * py, -s * px + c * py, pz, lx, ly, dz, hl, hw, hh)
                hit = t_near <= t_far
                sign = -1.0 if (lx if axis == 0 else ly if axis == 1 else dz) > 0 else 1.0
                # a transmissive surface (glass) reflects this ray only when its draw is in the top
                # return_probability of [0, 1); otherwise the ray passes on to what lies behind
                code = box_material[k]
                reflects = code >= return_probability.shape[0] or uniform[r] >= 1.0 - return_probability[code]
                if hit and 0.0 < t_near and (t_near < t_best or (t_near == t_best and k < k_best)) and reflects:
                    t_best, k_best = t_near, k
                    material = box_material[k]
                    if axis == 0:
                        nx_w, ny_w, nz_w = sign * c, sign * s, 0.0
                    elif axis == 1:
                        nx_w, ny_w, nz_w = -sign * s, sign * c, 0.0
                    else:
                        nx_w, ny_w, nz_w = 0.0, 0.0, sign
            else:
                m = k - n_box
                ccx, ccy, zb, rad, hgt = cylinders[m, 0], cylinders[m, 1], cylinders[m, 2], cylinders[m, 3], \
                    cylinders[m, 4]
                px = ox - ccx - cylinder_velocity[m, 0] * tau
                py = oy - ccy - cylinder_velocity[m, 1] * tau
                qa = dx * dx + dy * dy
                qb = 2.0 * (px * dx + py * dy)
                qc = px * px + py * py - rad * rad
                if qc > 0.0 and qa > 1e-18:
                    disc = qb * qb - 4.0 * qa * qc
                    if disc >= 0.0:
                        t = (-qb - np.sqrt(disc)) / (2.0 * qa)
                        z = oz + dz * t
                        if 0.0 < t and (t < t_best or (t == t_best and k < k_best)) and zb <= z <= zb + hgt:
                            t_best, k_best = t, k
                            material = cylinder_material[m]
                            nx_w, ny_w, nz_w = (px + t * dx) / rad, (py + t * dy) / rad, 0.0
                for cap_z, cap_n in ((zb, -1.0), (zb + hgt, 1.0)):
                    if dz != 0.0 and (oz - cap_z) * cap_n > 0.0:
                        t = (cap_z - oz) / dz
                        if 0.0 < t and (t < t_best or (t == t_best and k < k_best)):
                            qx, qy = px + t * dx, py + t * dy
                            if qx * qx + qy * qy <= rad * rad:
                                t_best, k_best = t, k
                                material = cylinder_material[m]
                                nx_w, ny_w, nz_w = 0.0, 0.0, cap_n
        rdx = 1.0 / dx if dx != 0.0 else 0.0
        rdy = 1.0 / dy if dy != 0.0 else 0.0
        t_lo, t_hi = _ground_span(ox, oy, oz, dx, dy, dz, rdx, rdy, min(t_best, max_range), x0, y0, inv_res,
                                  nx, ny, g_min, g_max, window_plane)
        if t_lo < t_hi and _walk_coarse(ox, oy, oz, dx, dy, dz, rdx, rdy, t_lo, t_hi, x0, y0, inv_res, height,
                                        coarse_planes, block * coarse, block_planes, block, result):
            t_best = result[0]
            fu, fv = result[1], result[2]
            i, j = int(result[3]), int(result[4])
            h00, h10, h01, h11 = height[j, i], height[j, i + 1], height[j + 1, i], height[j + 1, i + 1]
            gx = ((h10 - h00) * (1.0 - fv) + (h11 - h01) * fv) * inv_res
            gy = ((h01 - h00) * (1.0 - fu) + (h11 - h10) * fu) * inv_res
            norm = np.sqrt(gx * gx + gy * gy + 1.0)
            nx_w, ny_w, nz_w = -gx / norm, -gy / norm, 1.0 / norm
            material = ground_material[min(j + int(fv + 0.5), ny - 1), min(i + int(fu + 0.5), nx - 1)]
        if material < 0 or material == OCCLUDER_MATERIAL or t_best < min_range or t_best > max_range:
            continue
        if uniform[r] < dropout:
            continue
        rng_m = t_best + noise[r]
        rng_m = np.floor(rng_m / quantum + 0.5) * quantum
        if rng_m < min_range or rng_m > max_range:
            continue
        cos_inc = abs(dx * nx_w + dy * ny_w + dz * nz_w)
        out_x[count] = rng_m * sx
        out_y[count] = rng_m * sy
        out_z[count] = rng_m * sz
        out_intensity[count] = np.floor(min(255.0, 255.0 * reflectivity[material]
                                            * (ambient + (1.0 - ambient) * cos_inc)) + 0.5)
        keep[count] = r
        count += 1
    return count


def _velocities(velocity: np.ndarray | None, n: int, name: str) -> np.ndarray:
    """A scene's (n, 2) velocities for the kernel (its shape is checked by :class:`Scene`); zeros
    when the scene gives none."""
    if velocity is None:
        return np.zeros((n, 2))
    if not np.all(np.isfinite(velocity)):
        raise ValueError(f"cast_sweep: scene {name} contains non-finite values")
    return np.ascontiguousarray(velocity, dtype=np.float64)


def _checked(scene: Scene) -> tuple:
    """The scene's arrays for the kernel, validated."""
    for name, array in (("scene boxes", scene.boxes), ("scene cylinders", scene.cylinders)):
        if not np.all(np.isfinite(array)):
            raise ValueError(f"cast_sweep: {name} contain non-finite values")
    boxes = np.ascontiguousarray(scene.boxes, dtype=np.float64)
    box_material = np.ascontiguousarray(scene.box_material, dtype=np.uint8)
    if scene.box_group is None:
        box_group, groups = np.full(len(boxes), -1, np.int64), np.zeros((0, 7))
    else:
        box_group = np.ascontiguousarray(scene.box_group, dtype=np.int64)
        groups = np.ascontiguousarray(scene.groups, dtype=np.float64)
    cylinders = np.ascontiguousarray(scene.cylinders, dtype=np.float64)
    cylinder_material = np.ascontiguousarray(scene.cylinder_material, dtype=np.uint8)
    for name, codes in (("box_material", scene.box_material), ("cylinder_material", cylinder_material)):
        if len(codes) and int(np.max(codes)) >= len(REFLECTIVITY):
            raise ValueError(f"cast_sweep: scene {name} has unknown material code {int(np.max(codes))}")
    ground_material = np.ascontiguousarray(scene.ground.material, dtype=np.uint8)
    if int(ground_material.max()) >= len(REFLECTIVITY):
        raise ValueError(f"cast_sweep: ground material has unknown code {int(ground_material.max())}")
    return (boxes, _velocities(scene.box_velocity, len(boxes), "box_velocity"), box_material, box_group, groups,
            _velocities(scene.group_velocity, len(groups), "group_velocity"), cylinders,
            _velocities(scene.cylinder_velocity, len(cylinders), "cylinder_velocity"), cylinder_material,
            ground_material)


def _occluders_in_sensor(occluders: np.ndarray | None, sensor_from_world: np.ndarray, n_bins: int) -> tuple:
    """(K, 7) world boxes as sensor-frame boxes for :func:`_occluded`: the sensor origin in each box's
    own frame (K, 3), the axes (K, 3, 3) (rows: the box's x, y, z axes), half sizes (K, 3), and the
    azimuth bins (of :func:`_azimuth_bin`) each may be hit in (K, ``n_bins``, bool)."""
    if occluders is None or not len(occluders):
        return np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, n_bins), dtype=np.bool_)
    occluders = np.asarray(occluders, dtype=np.float64)
    if occluders.ndim != 2 or occluders.shape[1] != 7:
        raise ValueError(f"cast_sweep: occluders must be (K, 7), got {occluders.shape}")
    if not np.all(np.isfinite(occluders)):
        raise ValueError("cast_sweep: occluders contain non-finite values")
    rotation, shift = sensor_from_world[:3, :3], sensor_from_world[:3, 3]
    cx, cy, zb, length, width, height, yaw = occluders.T
    centres = np.column_stack([cx, cy, zb + 0.5 * height]) @ rotation.T + shift
    c, s, zero, one = np.cos(yaw), np.sin(yaw), np.zeros(len(yaw)), np.ones(len(yaw))
    world_axes = np.stack([np.stack([c, s, zero], 1), np.stack([-s, c, zero], 1), np.stack([zero, zero, one], 1)], 1)
    axes = world_axes @ rotation.T  # each row a box axis, in the sensor frame
    half = 0.5 * np.column_stack([length, width, height])
    origin = -(axes[:, :, 0] * centres[:, None, 0] + axes[:, :, 1] * centres[:, None, 1]
               + axes[:, :, 2] * centres[:, None, 2])  # -(axis . centre), the same sums as a per-ray loop
    corners = centres[:, None, :] + np.einsum("ci,ki,kij->kcj", _CORNER_SIGNS, half, axes)
    bins = np.array([_arc_bins(np.arctan2(k[:, 1], k[:, 0]), n_bins) for k in corners])
    return np.ascontiguousarray(origin), np.ascontiguousarray(axes), np.ascontiguousarray(half), bins


_CORNER_SIGNS = np.array([(i, j, k) for i in (-1.0, 1.0) for j in (-1.0, 1.0) for k in (-1.0, 1.0)])


def _arc_bins(azimuths: np.ndarray, n_bins: int) -> np.ndarray:
    """Azimuth bins (bool, ``n_bins``) that a convex body with these vertex azimuths (rad) covers
    seen from the origin, widened by a bin each side; all when no gap of more than half a turn
    between its vertex directions leaves the origin outside its outline."""
    a = np.sort(np.mod(azimuths, 2.0 * np.pi))
    gaps = np.diff(np.concatenate([a, [a[0] + 2.0 * np.pi]]))
    j = int(np.argmax(gaps))
    if gaps[j] <= np.pi:
        return np.ones(n_bins, dtype=np.bool_)
    start, span = a[(j + 1) % len(a)], 2.0 * np.pi - gaps[j]
    width = 2.0 * np.pi / n_bins
    lo_edge = -np.pi + width * np.arange(n_bins)  # bin b holds azimuths [lo_edge, lo_edge + width)
    rel = np.mod(lo_edge - start, 2.0 * np.pi)  # where each bin starts along the arc
    return (rel <= span + width) | (rel >= 2.0 * np.pi - 2.0 * width)


def _draws(config: LidarConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Range noise and dropout draws of one sweep (two arrays of ``rays_per_sweep`` numbers)."""
    n = config.rays_per_sweep
    noise = rng.standard_normal(n, dtype=np.float32) * np.float32(config.range_noise_m)
    return noise, rng.random(n, dtype=np.float32)


def cast_sweep(scene: Scene, world_from_sensor: np.ndarray, config: LidarConfig, rng: np.random.Generator,
               occluders: np.ndarray | None = None, motion: SweepMotion = STATIC) -> np.ndarray:
    """One full 360-degree sweep of a VLP-16 at ``world_from_sensor`` (4x4, world <- sensor).

    Returns a :data:`POINT_DTYPE` array in the sensor frame (each point in the frame the sensor had
    when it fired the point's laser), in firing order; ``time`` is s since the sweep start.
    ``occluders`` are (K, 7) boxes (layout of ``Scene.boxes``) that block rays and return nothing,
    e.g. :func:`ego_body_box`; they move with the sensor. ``motion``: the sensor's velocity and yaw
    rate during the sweep and the time ``reference_s`` after the sweep start at which
    ``world_from_sensor``, the scene and the occluders hold; moving objects move at the scene's
    velocities (default: all at rest). Draws exactly two arrays of ``config.rays_per_sweep`` numbers
    from ``rng``, so the result is a function of the scene, pose, motion and rng state.
    """
    pose = np.ascontiguousarray(world_from_sensor, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"cast_sweep: world_from_sensor must be a finite 4x4 matrix, got shape {pose.shape}")
    noise, uniform = _draws(config, rng)
    (boxes, box_velocity, box_material, box_group, groups, group_velocity, cylinders, cylinder_velocity,
     cylinder_material, ground_material) = _checked(scene)
    sensor_from_world = np.linalg.inv(pose)
    occ_origin, occ_axes, occ_half, occ_bins = _occluders_in_sensor(occluders, sensor_from_world,
                                                                    config.azimuth_bins)
    ground = scene.ground
    height = np.ascontiguousarray(ground.height_m, dtype=np.float32)
    directions, _, ring, time, bins = _ray_table(config)
    sweep_s = 1.0 / config.rate_hz
    half_span = max(motion.reference_s, sweep_s - motion.reference_s)
    sensor_velocity = np.asarray(motion.velocity_mps, dtype=np.float64)
    per_bin, items, near = _cull(boxes, box_velocity, box_group, groups, group_velocity, cylinders,
                                 cylinder_velocity, sensor_from_world, sensor_velocity, motion.yaw_rate_rps,
                                 half_span, config.max_range_m, config.azimuth_bins)
    block = int(config.ground_block_cells)
    block_planes, coarse_planes, window_plane, g_min, g_max = _ground_tiles(height, block)

    n = len(directions)
    points = np.empty(n, dtype=POINT_DTYPE)
    keep = np.empty(n, dtype=np.int64)
    count = _cast(directions, bins, time, noise, uniform, pose, sensor_velocity, motion.yaw_rate_rps,
                  motion.reference_s, boxes, box_velocity, box_material, box_group, groups, group_velocity,
                  cylinders, cylinder_velocity, cylinder_material, occ_origin, occ_axes, occ_half, occ_bins, per_bin,
                  items, near, float(ground.x0), float(ground.y0), float(ground.resolution_m), height, ground_material,
                  block_planes, block, coarse_planes, _COARSE, g_min, g_max, window_plane, REFLECTIVITY,
                  RETURN_PROBABILITY, config.min_range_m, config.max_range_m, config.range_quantum_m, config.dropout,
                  config.intensity_ambient,
                  points["x"], points["y"], points["z"], points["intensity"], keep)
    points = points[:count]
    kept = keep[:count]
    points["ring"] = ring[kept]
    points["time"] = time[kept]
    return points
