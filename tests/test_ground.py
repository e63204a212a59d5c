"""Ground removal on a simulated crowned, sloped road with curbs (r3_ops.perception.ground)."""

from __future__ import annotations

import numpy as np
import pytest

from r3_ops.perception.ground import GroundConfig, segment_ground
from support.road import GRADE_FROM_M, ROAD_HALF_WIDTH_M, road_frame, road_height, road_scene

@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    return road_frame()


def _true_ground(xyz: np.ndarray) -> np.ndarray:
    return np.abs(xyz[:, 2] - road_height(xyz[:, 0], xyz[:, 1])) < 0.03


def test_ground_returns_on_crown_slope_and_curb_are_removed(frame):
    seg = segment_ground(frame, GroundConfig())
    truth = _true_ground(frame) & (np.hypot(frame[:, 0], frame[:, 1]) < 60)
    recall = seg.is_ground[truth].mean()
    assert recall > 0.995, f"ground recall {recall:.4f}"
    sidewalk = truth & (np.abs(frame[:, 1]) > ROAD_HALF_WIDTH_M + 0.2)
    sloped = truth & (frame[:, 0] > GRADE_FROM_M + 10.0)
    assert sidewalk.sum() > 200 and sloped.sum() > 200
    assert seg.is_ground[sidewalk].mean() > 0.99
    assert seg.is_ground[sloped].mean() > 0.99


def test_vehicle_returns_above_the_road_are_kept(frame):
    seg = segment_ground(frame, GroundConfig())
    above = frame[:, 2] - road_height(frame[:, 0], frame[:, 1])
    _, boxes = road_scene()
    inside = np.zeros(len(frame), bool)
    for cx, cy, _, length, width, _, yaw in boxes:
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = frame[:, 0] - cx, frame[:, 1] - cy
        inside |= (np.abs(c * dx + s * dy) <= length / 2 + 0.05) & (np.abs(-s * dx + c * dy) <= width / 2 + 0.05)
    vehicle = inside & (above > 0.3)
    assert vehicle.sum() > 2000
    assert seg.keep[vehicle].mean() > 0.99
    # heights above the local ground estimate follow the true ones on vehicles
    err = np.abs(seg.height_above_ground_m[vehicle] - above[vehicle])
    assert np.median(err) < 0.05


def test_single_global_plane_would_fail_on_the_grade(frame):
    """The grade lifts far ground above a flat-plane threshold; the polar grid follows it."""
    far_sloped = _true_ground(frame) & (frame[:, 0] > 30.0) & (frame[:, 0] < 50.0)
    assert far_sloped.sum() > 100
    assert (frame[far_sloped, 2] > 0.2).mean() > 0.9  # a plane z = 0 would keep these
    seg = segment_ground(frame, GroundConfig())
    assert seg.is_ground[far_sloped].mean() > 0.99


def test_sensor_frame_input_uses_ground_height_parameter(frame):
    """The same cloud shifted into a sensor frame 1.73 m up is segmented the same with ground_z_m."""
    base = segment_ground(frame, GroundConfig())
    shifted = frame - np.array([0.0, 0.0, 1.73])
    moved = segment_ground(shifted, GroundConfig(ground_z_m=-1.73))
    assert (base.is_ground == moved.is_ground).mean() > 0.999
    assert np.allclose(moved.height_above_ground_m, base.height_above_ground_m, atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_azimuth_cells_equal_the_atan2_formula_also_on_cell_boundaries(seed):
    """The polar grid's sector (and the shadow bins') come from a polynomial atan2 with an exact
    fallback near a boundary: every cell index equals the plain atan2 formula, including points
    placed on and a hair beside the boundaries, on the axes and at the origin."""
    from r3_ops.perception.ground import _sector, azimuth_bin

    rng = np.random.default_rng(seed)
    n_sectors = max(1, int(round(360.0 / GroundConfig().sector_deg)))
    sector_rad = 2.0 * np.pi / n_sectors
    edges = -np.pi + sector_rad * np.arange(n_sectors + 1)
    angles = np.concatenate([rng.uniform(-np.pi, np.pi, 20_000), edges,
                             np.nextafter(edges, np.inf), np.nextafter(edges, -np.inf),
                             edges + 1e-9, edges - 1e-9, [0.0, np.pi / 2, np.pi, -np.pi / 2]])
    radius = rng.uniform(0.5, 120.0, angles.size)
    points = [(r * np.cos(a), r * np.sin(a)) for r, a in zip(radius, angles)]
    points += [(0.0, 0.0), (-1.0, 0.0), (-1.0, -0.0), (0.0, -2.0), (3.0, 0.0)]
    for x, y in points:
        assert _sector(x, y, sector_rad) == int((np.arctan2(y, x) + np.pi) / sector_rad), (x, y)
        for n_bins in (360, 720):
            expected = int((np.arctan2(y, x) + np.pi) / (2 * np.pi) * n_bins) % n_bins
            assert azimuth_bin(x, y, n_bins) == expected, (x, y, n_bins)
