"""Scene geometry the simulated LiDARs can hit at one instant, in the world frame.

World frame: local metres, x east, y north, z up. A scene is a ground heightmap (road crown, slopes,
curbs as steep steps between cells) plus two primitive kinds: oriented boxes (vehicles, guard rails,
walls, parked cars) and vertical cylinders (poles, tree trunks and crowns). Each primitive carries a
:class:`Material` code that sets its LiDAR reflectivity.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Material(IntEnum):
    """Surface material codes (uint8 in the arrays below)."""

    ASPHALT = 0
    LANE_PAINT = 1
    CONCRETE = 2
    GRASS = 3
    VEHICLE = 4
    METAL = 5
    WOOD = 6
    FOLIAGE = 7
    GLASS = 8
    CLOTH = 9
    SIGN = 10
    PLASTIC = 11


MATERIAL: dict[str, int] = {m.name.lower(): int(m) for m in Material}
"""Name -> code, e.g. ``MATERIAL["lane_paint"] == 1``."""

REFLECTIVITY: np.ndarray = np.array(
    [0.10, 0.75, 0.30, 0.20, 0.45, 0.60, 0.25, 0.15, 0.05, 0.30, 0.90, 0.50], dtype=np.float32
)
"""Diffuse reflectivity (0..1) per :class:`Material` code: asphalt dark, lane paint retroreflective
bright, vehicle paint / metal in between, vegetation dark, glass nearly black for what it returns,
clothing like concrete, retroreflective sign sheeting brightest, plastic barriers in between.
Index with the uint8 material code."""

RETURN_PROBABILITY: np.ndarray = np.array(
    [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.15, 1.0, 1.0, 1.0], dtype=np.float32
)
"""Probability (0..1) that a ray reaching a box of this :class:`Material` is reflected by it; the
other rays pass through to what lies behind. Opaque surfaces: 1. Glass: automotive glazing
transmits most of a 905 nm beam (laminated windscreens and tempered side windows, about 70-90 % at
near infrared) and reflects the rest mostly specularly, away from the sensor unless hit head-on;
0.15 is this simulator's assumption for the share that returns. Rays through a window hit the
cabin (seats, the far side) or go on beyond the car, as on real sweeps."""


@dataclass(frozen=True)
class Heightmap:
    """Ground surface on a regular grid; bilinear between cell centres.

    May be a local window around the ego; rays that leave the window see no ground.
    """

    x0: float
    """World x of cell (0, 0)'s centre, m."""
    y0: float
    """World y of cell (0, 0)'s centre, m."""
    resolution_m: float
    """Cell size (square cells), m."""
    height_m: np.ndarray
    """(ny, nx) float32 ground height at cell centres, m (row = y index, column = x index); stored as a
    read-only view, so do not modify the array passed in afterwards (build a new Heightmap instead)."""
    material: np.ndarray
    """(ny, nx) uint8 :class:`Material` code per cell (read-only view, like ``height_m``)."""

    def __post_init__(self) -> None:
        height = np.ascontiguousarray(self.height_m, dtype=np.float32)
        material = np.ascontiguousarray(self.material, dtype=np.uint8)
        if height.ndim != 2 or height.shape[0] < 2 or height.shape[1] < 2:
            raise ValueError(f"Heightmap: height_m must be (ny, nx) with ny, nx >= 2, got {height.shape}")
        if material.shape != height.shape:
            raise ValueError(f"Heightmap: material shape {material.shape} != height_m shape {height.shape}")
        if not self.resolution_m > 0:
            raise ValueError(f"Heightmap: resolution_m must be > 0, got {self.resolution_m}")
        if not np.all(np.isfinite(height)):
            raise ValueError("Heightmap: height_m has non-finite values")
        # Stored as read-only views: the ray caster caches derived data (tile maxima) per heightmap,
        # so the arrays passed in must not be modified afterwards.
        for name, array in (("height_m", height), ("material", material)):
            view = array.view()
            view.setflags(write=False)
            object.__setattr__(self, name, view)

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx)."""
        return self.height_m.shape  # type: ignore[return-value]

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear ground height at world points (clamped to the grid's edge), m."""
        ny, nx = self.shape
        u = np.clip((np.asarray(x, dtype=np.float64) - self.x0) / self.resolution_m, 0.0, nx - 1.0)
        v = np.clip((np.asarray(y, dtype=np.float64) - self.y0) / self.resolution_m, 0.0, ny - 1.0)
        i = np.minimum(u.astype(np.int64), nx - 2)
        j = np.minimum(v.astype(np.int64), ny - 2)
        fu, fv = u - i, v - j
        h = self.height_m
        return ((h[j, i] * (1 - fu) + h[j, i + 1] * fu) * (1 - fv)
                + (h[j + 1, i] * (1 - fu) + h[j + 1, i + 1] * fu) * fv)


@dataclass(frozen=True)
class Scene:
    """Everything a sweep can hit at one instant, world frame."""

    ground: Heightmap
    boxes: np.ndarray
    """(N, 7) float64: cx, cy, z_bottom, length, width, height (m), yaw (rad, ccw from +x)."""
    box_material: np.ndarray
    """(N,) uint8 :class:`Material` codes."""
    cylinders: np.ndarray
    """(M, 5) float64: cx, cy, z_bottom, radius, height (m); vertical axis."""
    cylinder_material: np.ndarray
    """(M,) uint8 :class:`Material` codes."""
    box_group: np.ndarray | None = None
    """(N,) int64: the index in ``groups`` of the envelope each box lies inside (a vehicle's parts),
    or -1. The ray caster tests a group's envelope once and skips its parts when the ray misses it;
    the returns are the same as without groups."""
    groups: np.ndarray | None = None
    """(G, 7) float64 envelopes, the layout of ``boxes``."""
    box_velocity: np.ndarray | None = None
    """(N, 2) float64 world x, y velocity of each box, m/s (None: all at rest); the ray caster moves
    a box on at it during a sweep (:func:`~r3_ops.sim.lidar.cast_sweep`)."""
    cylinder_velocity: np.ndarray | None = None
    """(M, 2) float64 world x, y velocity of each cylinder, m/s (None: all at rest)."""
    group_velocity: np.ndarray | None = None
    """(G, 2) float64 world x, y velocity of each envelope, m/s: that of its parts (None: at rest)."""

    def __post_init__(self) -> None:
        if self.boxes.ndim != 2 or self.boxes.shape[1] != 7:
            raise ValueError(f"Scene: boxes must be (N, 7), got {self.boxes.shape}")
        if self.cylinders.ndim != 2 or self.cylinders.shape[1] != 5:
            raise ValueError(f"Scene: cylinders must be (M, 5), got {self.cylinders.shape}")
        if self.box_material.shape != (self.boxes.shape[0],):
            raise ValueError(
                f"Scene: box_material {self.box_material.shape} does not match {len(self.boxes)} boxes"
            )
        if self.cylinder_material.shape != (self.cylinders.shape[0],):
            raise ValueError(
                f"Scene: cylinder_material {self.cylinder_material.shape} does not match "
                f"{len(self.cylinders)} cylinders"
            )
        if (self.box_group is None) != (self.groups is None):
            raise ValueError("Scene: box_group and groups go together")
        if self.box_group is not None:
            if self.box_group.shape != (self.boxes.shape[0],):
                raise ValueError(f"Scene: box_group {self.box_group.shape} does not match {len(self.boxes)} boxes")
            if self.groups.ndim != 2 or self.groups.shape[1] != 7:
                raise ValueError(f"Scene: groups must be (G, 7), got {self.groups.shape}")
            if len(self.box_group) and (self.box_group.min() < -1 or self.box_group.max() >= len(self.groups)):
                raise ValueError("Scene: box_group indices must be -1 or index groups")
        for name, velocity, rows in (("box_velocity", self.box_velocity, len(self.boxes)),
                                     ("cylinder_velocity", self.cylinder_velocity, len(self.cylinders)),
                                     ("group_velocity", self.group_velocity,
                                      None if self.groups is None else len(self.groups))):
            if velocity is not None and (rows is None or velocity.shape != (rows, 2)):
                raise ValueError(f"Scene: {name} must be ({rows}, 2), got {velocity.shape}")


def empty_boxes() -> np.ndarray:
    """A (0, 7) float64 box array."""
    return np.zeros((0, 7), dtype=np.float64)


def empty_cylinders() -> np.ndarray:
    """A (0, 5) float64 cylinder array."""
    return np.zeros((0, 5), dtype=np.float64)


def heightmap_from_function(
    x0: float,
    y0: float,
    nx: int,
    ny: int,
    resolution_m: float,
    height_fn: Callable[[np.ndarray, np.ndarray], np.ndarray],
    material_fn: Callable[[np.ndarray, np.ndarray], np.ndarray],
) -> Heightmap:
    """Sample vectorised ``height_fn(x, y) -> m`` and ``material_fn(x, y) -> code`` at cell centres.

    ``x``, ``y`` passed to both are (ny, nx) float64 world coordinates of the cell centres; cell
    (0, 0) is at (x0, y0), cell (j, i) at (x0 + i * resolution_m, y0 + j * resolution_m).
    """
    xs = x0 + resolution_m * np.arange(nx, dtype=np.float64)
    ys = y0 + resolution_m * np.arange(ny, dtype=np.float64)
    gx, gy = np.meshgrid(xs, ys)
    height = np.broadcast_to(np.asarray(height_fn(gx, gy), dtype=np.float32), (ny, nx)).copy()
    material = np.broadcast_to(np.asarray(material_fn(gx, gy)), (ny, nx)).astype(np.uint8)
    if not np.all(np.isfinite(height)):
        raise ValueError("heightmap_from_function: height_fn returned non-finite heights")
    return Heightmap(float(x0), float(y0), float(resolution_m), height, material)
