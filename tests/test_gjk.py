"""GJK distance between convex polygons against shapely (r3_ops.perception.gjk)."""

from __future__ import annotations

import numpy as np
import shapely

from r3_ops.perception.gjk import gjk_distance, gjk_distances


def _hull(points: np.ndarray) -> shapely.Geometry:
    return shapely.convex_hull(shapely.multipoints(points))


def _random_polygon(rng: np.random.Generator) -> np.ndarray:
    n = int(rng.integers(1, 14))
    return rng.normal(size=(n, 2)) * rng.uniform(0.05, 3.0) + rng.uniform(-5.0, 5.0, 2)


def test_gjk_equals_shapely_distance_on_random_pairs():
    rng = np.random.default_rng(4)
    errors, zeros = [], 0
    for _ in range(4000):
        a, b = _random_polygon(rng), _random_polygon(rng)
        reference = shapely.distance(_hull(a), _hull(b))
        zeros += reference == 0.0
        errors.append(abs(gjk_distance(a, b) - reference))
    assert max(errors) <= 1e-9
    assert zeros > 300  # overlapping pairs are part of the sample


def test_gjk_is_zero_for_touching_polygons():
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(1500):
        a, b = _random_polygon(rng), _random_polygon(rng)
        hull = _hull(a)
        if hull.geom_type != "Polygon":
            continue
        ring = np.asarray(hull.exterior.coords)
        edge = int(rng.integers(len(ring) - 1))
        touch = ring[edge] + rng.uniform() * (ring[edge + 1] - ring[edge])
        outward = np.array([ring[edge + 1, 1] - ring[edge, 1], ring[edge, 0] - ring[edge + 1, 0]])
        if shapely.Polygon(ring).exterior.is_ccw:
            outward = -outward
        outward /= np.linalg.norm(outward)
        # b lies outside a's edge with one vertex exactly on it (touching) or 1e-3 m away
        b = b - b.mean(axis=0)
        b = b - (b @ outward).min() * outward
        for gap in (0.0, 1e-3):
            moved = b - b[np.argmin(b @ outward)] + touch + gap * outward
            reference = shapely.distance(hull, _hull(moved))
            assert abs(gjk_distance(a, moved) - reference) <= 1e-9
            checked += 1
    assert checked > 1000


def test_gjk_handles_points_and_segments():
    point = np.array([[0.0, 0.0]])
    segment = np.array([[3.0, -1.0], [3.0, 1.0]])
    square = np.array([[1.0, 1.0], [2.0, 1.0], [2.0, 2.0], [1.0, 2.0]])
    assert gjk_distance(point, segment) == 3.0
    assert abs(gjk_distance(point, square) - np.sqrt(2.0)) < 1e-12
    assert gjk_distance(square, square + 0.5) == 0.0


def test_batched_distances_match_single_calls():
    rng = np.random.default_rng(6)
    polygons = [_random_polygon(rng) for _ in range(50)]
    start = np.concatenate([[0], np.cumsum([len(p) for p in polygons])])
    xy = np.concatenate(polygons)
    pairs = rng.integers(0, 50, size=(300, 2))
    batched = gjk_distances(start, xy, pairs)
    single = np.array([gjk_distance(polygons[i], polygons[j]) for i, j in pairs])
    assert np.array_equal(batched, single)
