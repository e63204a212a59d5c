"""Vehicle classes of the simulated street: sizes of real models and shapes that return like them.

Every vehicle is one ground-truth box (its envelope: length x width x height, bottom on the ground),
but the LiDARs see it as parts (:func:`vehicle_parts`): a body that starts at the ground clearance
(rays pass under it between the wheels), four or more wheels, a glass band that reflects few rays
and lets the others through (``Material.GLASS``) to the seats inside (``Material.CLOTH``) or beyond
the car, a roof or an upper body; trucks add a narrow chassis under the cargo box and a
cab; articulated buses a bellows gap. Parts are given for a nominal model of each class in metres
(x from the rear bumper, y from the centre line, z from the ground) and scale with the instance's
own length, width and height.

Sizes (:data:`MODELS`) are manufacturer specifications of common models sold in Korea (where the R3
release was recorded), and for heavy vehicles the legal limits (Korean Motor Vehicle Safety
Standards art. 4: length 13 m, combination 16.7 m, width 2.5 m, height 4 m; EU Directive 96/53/EC:
articulated buses 18.75 m, width 2.55 m). An instance is one model drawn uniformly, its three
dimensions each scaled by U(0.98, 1.02) (trim levels, roof rails, tyres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from r3_ops.core.categories import VEHICLE_CLASSES
from r3_ops.sim.scene import Material


HEAVY_CLASSES: frozenset[str] = frozenset({"bus", "articulated_bus", "truck", "semi_trailer"})
"""Classes whose desired speed is capped (Korea's heavy-vehicle limit of 80-90 km/h on highways)."""

MODELS: dict[str, tuple[tuple[float, float, float], ...]] = {
    # Hyundai Avante (CN7), Hyundai Sonata (DN8), Kia K5 (DL3), Hyundai Grandeur (GN7), Kia Morning
    "car": ((4.650, 1.825, 1.420), (4.910, 1.860, 1.445), (4.905, 1.860, 1.445), (5.035, 1.880, 1.460),
            (3.595, 1.595, 1.485)),
    # Hyundai Tucson (NX4), Kia Sportage (NQ5), Hyundai Santa Fe (MX5), Hyundai Palisade, Hyundai Kona
    "suv": ((4.630, 1.865, 1.665), (4.660, 1.865, 1.660), (4.830, 1.900, 1.720), (4.995, 1.975, 1.750),
            (4.350, 1.825, 1.580)),
    # Hyundai Staria, Kia Carnival (KA4)
    "van": ((5.253, 1.997, 1.990), (5.155, 1.995, 1.775)),
    # KGM Rexton Sports, Rexton Sports Khan, Hyundai Porter II (1-tonne cab-over light truck)
    "pickup": ((5.095, 1.950, 1.840), (5.405, 1.950, 1.885), (5.175, 1.740, 1.970)),
    # Mercedes-Benz Citaro (two axles); a 12 m coach at the Korean rigid length class
    "bus": ((12.135, 2.550, 3.120), (12.000, 2.495, 3.490)),
    # Mercedes-Benz Citaro G; the EU limit for articulated buses
    "articulated_bus": ((18.125, 2.550, 3.120), (18.750, 2.550, 3.200)),
    # a 9.5 m cargo-box rigid truck; the Korean rigid limits 13 m x 2.5 m x 4 m
    "truck": ((9.500, 2.500, 3.400), (13.000, 2.500, 4.000)),
    # tractor with a 13.6 m box semi-trailer (EU 96/53/EC: 16.5 m); the Korean combination limit
    "semi_trailer": ((16.500, 2.500, 4.000), (16.700, 2.500, 4.000)),
}
"""Length, width, height (m) of the real models an instance of each class is drawn from."""


@dataclass(frozen=True)
class Shape:
    """A vehicle's parts on its class's nominal model (the first entry of :data:`MODELS`)."""

    parts: np.ndarray
    """(P, 6) float64 boxes x0, x1, y0, y1, z0, z1 (m): x from the rear bumper, y left of the centre
    line, z from the ground."""
    material: np.ndarray
    """(P,) uint8 :class:`~r3_ops.sim.scene.Material` codes."""


def _shape(width: float, wheel_radius: float, axles: tuple[float, ...],
           bands: list[tuple[float, float, float, float, float, Material]]) -> Shape:
    """Wheels (a tyre 0.25 m wide at each end of every axle, x of the axles from the rear bumper)
    plus ``bands``: (x0, x1, z0, z1, inset per side, material)."""
    rows, mats = [], []
    half = width / 2
    for x in axles:
        for y0, y1 in ((-half, -half + 0.25), (half - 0.25, half)):
            rows.append((x - wheel_radius, x + wheel_radius, y0, y1, 0.0, 2 * wheel_radius))
            mats.append(Material.METAL)
    for x0, x1, z0, z1, inset, material in bands:
        rows.append((x0, x1, -half + inset, half - inset, z0, z1))
        mats.append(material)
    return Shape(np.array(rows, dtype=np.float64), np.array(mats, dtype=np.uint8))


V, G, M, C = Material.VEHICLE, Material.GLASS, Material.METAL, Material.CLOTH


def _bus_section(x0: float, x1: float) -> list:
    """Body from the 0.30 m floor clearance to the 1.05 m window line, windows to 2.35 m, roof band."""
    return [(x0, x1, 0.30, 1.05, 0.0, V), (x0 + 0.1, x1 - 0.1, 1.05, 2.35, 0.03, G), (x0, x1, 2.35, 3.12, 0.0, V),
            (x0 + 0.6, x1 - 0.6, 1.05, 1.60, 0.35, C)]  # seat backs seen through the windows


SHAPES: dict[str, Shape] = {
    # clearance 0.15 m, belt line 0.80 m, glasshouse 0.85-3.35 m, roof 1.36-1.42 m
    "car": _shape(1.825, 0.32, (1.005, 3.725),
                  [(0.0, 4.650, 0.15, 0.80, 0.0, V), (0.85, 3.35, 0.80, 1.36, 0.12, G),
                   (1.20, 2.95, 1.36, 1.420, 0.15, V), (1.30, 3.10, 0.80, 1.15, 0.35, C)]),
    "suv": _shape(1.865, 0.35, (0.945, 3.700),
                  [(0.0, 4.630, 0.18, 0.98, 0.0, V), (0.35, 3.45, 0.98, 1.60, 0.12, G),
                   (0.45, 3.20, 1.60, 1.665, 0.12, V), (0.60, 3.20, 0.98, 1.35, 0.35, C)]),
    "van": _shape(1.997, 0.34, (0.980, 4.253),
                  [(0.0, 5.253, 0.18, 1.05, 0.0, V), (0.30, 4.55, 1.05, 1.55, 0.08, G),
                   (0.20, 4.45, 1.55, 1.990, 0.08, V), (0.60, 4.30, 1.05, 1.40, 0.35, C)]),
    # bed sides to 1.30 m behind the cab
    "pickup": _shape(1.950, 0.38, (1.085, 4.185),
                     [(0.0, 5.095, 0.22, 1.10, 0.0, V), (0.0, 1.75, 1.10, 1.30, 0.0, V),
                      (1.90, 3.90, 1.10, 1.78, 0.12, G), (2.00, 3.60, 1.78, 1.840, 0.12, V),
                      (2.10, 3.70, 1.10, 1.45, 0.35, C)]),
    "bus": _shape(2.550, 0.50, (3.485, 9.330), _bus_section(0.0, 12.135)),
    # rear section 0-6.9 m, bellows 6.9-7.2 m (narrower), front section 7.2-18.125 m
    "articulated_bus": _shape(2.550, 0.50, (3.475, 9.475, 15.320),
                              [*_bus_section(0.0, 6.9), (6.9, 7.2, 0.50, 2.90, 0.15, V),
                               *_bus_section(7.2, 18.125)]),
    # cargo box 1.05-3.40 m over a chassis frame 1.6 m wide; cab 2.3 m with a glass band
    "truck": _shape(2.500, 0.50, (1.100, 2.400, 8.300),
                    [(0.0, 7.00, 1.05, 3.40, 0.0, M), (0.0, 7.20, 0.55, 1.05, 0.45, M),
                     (7.20, 9.50, 0.45, 1.60, 0.0, V), (7.25, 9.50, 1.60, 2.50, 0.05, G),
                     (7.20, 9.50, 2.50, 2.95, 0.0, V), (7.40, 9.20, 1.60, 2.00, 0.40, C)]),
    # 13.6 m box trailer from 1.20 m, tri-axle; tractor chassis, cab 2.3 m
    "semi_trailer": _shape(2.500, 0.50, (1.000, 2.310, 3.620, 12.000, 15.600),
                           [(0.0, 13.60, 1.20, 4.00, 0.0, M), (12.0, 14.20, 0.55, 1.20, 0.40, M),
                            (14.20, 16.50, 0.50, 1.70, 0.0, V), (14.25, 16.50, 1.70, 2.60, 0.05, G),
                            (14.20, 16.50, 2.60, 3.00, 0.0, V), (14.40, 16.20, 1.70, 2.10, 0.40, C)]),
}
"""Parts of each class's nominal model."""


def draw_size(vehicle_class: str, rng: np.random.Generator) -> tuple[float, float, float]:
    """Length, width, height (m) of one instance: a model of the class drawn uniformly, each
    dimension scaled by U(0.98, 1.02). Raises ``ValueError`` for an unknown class."""
    if vehicle_class not in MODELS:
        raise ValueError(f"vehicle class {vehicle_class!r}: expected one of {', '.join(VEHICLE_CLASSES)}")
    models = MODELS[vehicle_class]
    size = np.array(models[int(rng.integers(len(models)))]) * rng.uniform(0.98, 1.02, 3)
    return float(size[0]), float(size[1]), float(size[2])


@dataclass(frozen=True)
class PartLayout:
    """Vehicles' parts relative to their envelopes: computed once, placed at any envelope pose."""

    offset: np.ndarray
    """(M, 3) part centre along, across (from the envelope's centre, in its frame) and bottom above
    the envelope's bottom, m."""
    size: np.ndarray
    """(M, 3) part length, width, height, m."""
    material: np.ndarray
    """(M,) uint8 materials."""
    owner: np.ndarray
    """(M,) int64 rows of the envelopes each part belongs to (a vehicle's parts are consecutive)."""


def part_layout(boxes: np.ndarray, classes: np.ndarray) -> PartLayout:
    """The parts of vehicles with envelope ``boxes`` (N, 7: cx, cy, z_bottom, l, w, h, yaw) and
    integer class codes ``classes`` (index into :data:`VEHICLE_CLASSES`), relative to the envelopes
    (x and z scaled by the instance's length and height over the nominal model's, y by its width)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    classes = np.asarray(classes, dtype=np.int64).reshape(-1)
    offsets, sizes, mats, owners = [np.zeros((0, 3))], [np.zeros((0, 3))], [np.zeros(0, np.uint8)], \
        [np.zeros(0, np.int64)]
    for code in np.unique(classes):
        name = VEHICLE_CLASSES[int(code)]
        shape, nominal = SHAPES[name], MODELS[name][0]
        rows = np.flatnonzero(classes == code)
        b, p = boxes[rows], shape.parts
        scale = b[:, 3:6] / np.array(nominal)
        offset = np.empty((len(b), len(p), 3))
        offset[..., 0] = 0.5 * (p[:, 0] + p[:, 1])[None, :] * scale[:, 0:1] - 0.5 * b[:, 3:4]
        offset[..., 1] = 0.5 * (p[:, 2] + p[:, 3])[None, :] * scale[:, 1:2]
        offset[..., 2] = p[:, 4][None, :] * scale[:, 2:3]
        size = np.stack([(p[:, 1] - p[:, 0])[None, :] * scale[:, 0:1], (p[:, 3] - p[:, 2])[None, :] * scale[:, 1:2],
                         (p[:, 5] - p[:, 4])[None, :] * scale[:, 2:3]], axis=-1)
        offsets.append(offset.reshape(-1, 3))
        sizes.append(size.reshape(-1, 3))
        mats.append(np.tile(shape.material, len(b)))
        owners.append(np.repeat(rows, len(p)))
    owner = np.concatenate(owners).astype(np.int64)
    order = np.argsort(owner, kind="stable")
    return PartLayout(np.vstack(offsets)[order], np.vstack(sizes)[order], np.concatenate(mats)[order], owner[order])


def place_parts(layout: PartLayout, boxes: np.ndarray) -> np.ndarray:
    """(M, 7) part boxes (Scene layout) of ``layout`` on envelopes ``boxes`` (the same vehicles, at
    any pose: e.g. moved on within a sweep)."""
    b = np.asarray(boxes, dtype=np.float64)[layout.owner]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    along, across = layout.offset[:, 0], layout.offset[:, 1]
    return np.column_stack([b[:, 0] + c * along - s * across, b[:, 1] + s * along + c * across,
                            b[:, 2] + layout.offset[:, 2], layout.size, b[:, 6]])


def vehicle_parts(boxes: np.ndarray, classes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The parts the LiDARs see of vehicles with envelope ``boxes`` (N, 7: cx, cy, z_bottom, l, w, h,
    yaw; world) and integer class codes ``classes`` (N,) (index into :data:`VEHICLE_CLASSES`).

    Returns (M, 7) part boxes in the same layout, their (M,) uint8 materials and (M,) int64 owners
    (the row of ``boxes`` each part belongs to; a vehicle's parts are consecutive); every part lies
    inside its envelope.
    """
    layout = part_layout(boxes, classes)
    return place_parts(layout, boxes), layout.material, layout.owner
