"""Ground removal on a polar grid (REFERENCE §5, issue 4 step 1).

Method (a polar-grid, per-sector line-fit variant in the spirit of Himmelsbach et al. 2010):

1. Every point falls in a polar cell (azimuth sector x range bin) around the frame origin; the
   lowest point of each cell is its ground candidate.
2. Each sector is walked outwards from the origin, starting from the known ground height under
   the origin (``ground_z_m``), with a ground line: the last accepted ground height and a slope
   (smoothed over accepted cells, clamped to ``max_slope``). A cell's candidate becomes the new
   ground when it lies at most ``max_slope`` x (run since the last accepted cell) +
   ``tolerance_m`` above the line, or at most ``max_drop`` times that below it (the ground is the
   lowest surface, but a stray low return must not drag the line under the road). Cells below
   the line keep their points as ground (negative height).
   Otherwise (a vehicle or wall filling the cell) the line is extrapolated through the cell. This
   follows slopes and a road crown cell by cell, keeps the grade under a vehicle that hides the
   ground, and does not climb onto objects.
3. A point is ground when it lies less than ``height_threshold_m`` above its cell's estimate.
   Curbs (about 0.15 m) are lower than the threshold, so a kerb and the pavement behind it are
   ground; points more than ``max_height_m`` above the ground (tree crowns, sign gantries) are
   neither ground nor obstacles and are dropped before clustering.

Sensor height and beam layout enter through ``ground_z_m`` (where the ground is in the points'
frame: 0 in ``base_link``, minus the mounting height in a sensor frame) and through the grid
resolution (sparser rings of a low or far sensor are bridged by the slope gate, which scales with
the distance since the last ground observation). Cost: O(N) per frame.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from r3_ops.config.perception import GroundConfig


class GroundSegmentation(NamedTuple):
    """Per-point result of :func:`segment_ground`."""

    is_ground: np.ndarray
    """(N,) bool, ground returns."""
    keep: np.ndarray
    """(N,) bool, obstacle candidates: not ground and not above ``max_height_m``."""
    height_above_ground_m: np.ndarray
    """(N,) float64, z minus the local ground estimate."""


_ATAN_COEFFICIENTS = (-0.3333314528, 0.1999355085, -0.1420889944, 0.1065626393, -0.0752896400,
                      0.0429096138, -0.0161657367, 0.0028662257)
"""atan(z) = z (1 + sum_i a_i z^(2i)) on 0 <= z <= 1, error at most 2e-8 rad (Abramowitz and
Stegun, Handbook of Mathematical Functions, 4.4.49)."""

_SECTOR_GUARD_RAD = 1e-6
"""Points whose approximate azimuth lies this close to a sector boundary take the exact atan2
(50 times the approximation's error bound)."""


@njit(cache=True)
def _atan2_approx(y, x):
    """atan2(y, x) within 2e-8 rad (x, y not both 0)."""
    ax = abs(x)
    ay = abs(y)
    swap = ay > ax
    z = ax / ay if swap else ay / ax
    z2 = z * z
    c = _ATAN_COEFFICIENTS
    p = z * (1.0 + z2 * (c[0] + z2 * (c[1] + z2 * (c[2] + z2 * (c[3] + z2 * (
        c[4] + z2 * (c[5] + z2 * (c[6] + z2 * c[7]))))))))
    if swap:
        p = 0.5 * math.pi - p
    if x < 0.0:
        p = math.pi - p
    return -p if y < 0.0 else p


@njit(cache=True)
def _near_boundary(t, guard):
    """Whether ``t`` lies within ``guard`` of an integer."""
    f = t - math.floor(t)
    return not guard < f < 1.0 - guard


@njit(cache=True)
def _sector(x, y, sector_rad):
    """``int((atan2(y, x) + pi) / sector_rad)``, exactly, calling atan2 only near a boundary
    (atan2 was half the ground step's time)."""
    if x != 0.0 or y != 0.0:
        t = (_atan2_approx(y, x) + math.pi) / sector_rad
        if not _near_boundary(t, _SECTOR_GUARD_RAD / sector_rad):
            return int(t)
    return int((math.atan2(y, x) + math.pi) / sector_rad)


@njit(cache=True)
def azimuth_bin(x, y, n_bins):
    """``int((atan2(y, x) + pi) / (2 pi) * n_bins) % n_bins``, exactly (as :func:`_sector`)."""
    if x != 0.0 or y != 0.0:
        t = (_atan2_approx(y, x) + math.pi) / (2.0 * math.pi) * n_bins
        if not _near_boundary(t, _SECTOR_GUARD_RAD / (2.0 * math.pi) * n_bins):
            return int(t) % n_bins
    return int((math.atan2(y, x) + math.pi) / (2.0 * math.pi) * n_bins) % n_bins


@njit(cache=True)
def _ground_kernel(xyz, n_sectors, n_bins, sector_rad, bin_m, ground_z, max_slope, tolerance, max_drop):
    n = xyz.shape[0]
    cells = n_sectors * n_bins
    cell = np.empty(n, np.int64)
    lowest = np.full(cells, np.inf)
    for i in range(n):
        x = xyz[i, 0]
        y = xyz[i, 1]
        r = math.sqrt(x * x + y * y)
        b = int(r / bin_m)
        if b >= n_bins:
            cell[i] = -1
            continue
        s = _sector(x, y, sector_rad)
        if s >= n_sectors:
            s = n_sectors - 1
        c = s * n_bins + b
        cell[i] = c
        if xyz[i, 2] < lowest[c]:
            lowest[c] = xyz[i, 2]
    ground = np.empty(cells)
    for s in range(n_sectors):
        g = ground_z
        r_last = 0.0
        slope = 0.0
        for b in range(n_bins):
            c = s * n_bins + b
            m = lowest[c]
            r_c = (b + 0.5) * bin_m
            run = r_c - r_last
            predicted = g + slope * run
            gate = max_slope * run + tolerance
            if m < np.inf and -max_drop * gate <= m - predicted <= gate:
                if r_last > 0.0:
                    step = (m - g) / run
                    slope = 0.7 * slope + 0.3 * min(max(step, -max_slope), max_slope)
                g = m
                r_last = r_c
                ground[c] = m
            else:
                ground[c] = predicted
    height = np.empty(n)
    for i in range(n):
        c = cell[i]
        height[i] = np.inf if c < 0 else xyz[i, 2] - ground[c]
    return height


def segment_ground(xyz: np.ndarray, config: GroundConfig) -> GroundSegmentation:
    """Split one frame's points (N x 3, m) into ground and obstacle candidates.

    Points beyond ``max_range_m`` get an infinite height above ground and are dropped.
    """
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"segment_ground: expected an (N, 3) array of points, got shape {xyz.shape}")
    n_sectors = max(1, int(round(360.0 / config.sector_deg)))
    n_bins = max(1, int(math.ceil(config.max_range_m / config.range_bin_m)))
    height = _ground_kernel(xyz, n_sectors, n_bins, 2.0 * math.pi / n_sectors, config.range_bin_m,
                            config.ground_z_m, config.max_slope, config.tolerance_m,
                            config.max_drop)
    is_ground = height < config.height_threshold_m
    keep = ~is_ground & (height <= config.max_height_m)
    return GroundSegmentation(is_ground, keep, height)
