"""Exact voxel Euclidean clustering, hulls and hull merging (r3_ops.perception.clustering)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from support.road import road_frame

from r3_ops.perception.clustering import ClusterConfig, cluster_hulls, cluster_points, euclidean_clusters, merge_hulls
from r3_ops.perception.ground import GroundConfig, segment_ground


def _reference(xyz: np.ndarray, tolerance: float) -> np.ndarray:
    pairs = cKDTree(xyz).query_pairs(tolerance, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(xyz),) * 2)
    return connected_components(graph, directed=False)[1]


def _canonical(labels: np.ndarray) -> np.ndarray:
    """Relabel clusters by order of first appearance (equal partitions -> equal arrays)."""
    _, first = np.unique(labels, return_index=True)
    rank = np.empty(labels.max() + 1, np.int64)
    rank[np.unique(labels)[np.argsort(first)]] = np.arange(first.size)
    return rank[labels]


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("tolerance", [0.3, 0.5, 1.0])
def test_clusters_equal_cKDTree_connected_components_on_random_clouds(seed, tolerance):
    rng = np.random.default_rng(seed)
    # clumps plus uniform background, some points exactly duplicated
    centres = rng.uniform(-20, 20, (30, 3)) * [1, 1, 0.1]
    clumps = centres[rng.integers(0, 30, 3000)] + rng.normal(0, 0.4, (3000, 3))
    xyz = np.concatenate([clumps, rng.uniform(-25, 25, (2000, 3)) * [1, 1, 0.1], clumps[:50]])
    labels = euclidean_clusters(xyz, tolerance)
    assert np.array_equal(labels, _canonical(_reference(xyz, tolerance)))
    assert 1 < labels.max() + 1 < len(xyz)


def test_clusters_equal_cKDTree_connected_components_on_simulated_frame():
    frame = road_frame(seed=1)
    obstacles = frame[segment_ground(frame, GroundConfig()).keep]
    assert len(obstacles) > 5000
    for tolerance in (0.25, 0.5):
        labels = euclidean_clusters(obstacles, tolerance)
        assert np.array_equal(labels, _canonical(_reference(obstacles, tolerance)))


def test_hulls_equal_shapely_convex_hulls_with_height_range():
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(2000, 3))
    labels = rng.integers(0, 40, 2000)
    labels[:40] = np.arange(40)
    hulls = cluster_hulls(xyz, labels)
    for k in range(40):
        members = xyz[labels == k]
        vertices = hulls.xy[hulls.start[k]: hulls.start[k + 1]]
        reference = shapely.convex_hull(shapely.multipoints(members[:, :2]))
        polygon = shapely.Polygon(vertices)
        assert polygon.exterior.is_ccw
        assert abs(polygon.area - reference.area) < 1e-9
        assert len(vertices) == len(reference.exterior.coords) - 1
        assert hulls.z_min[k] == members[:, 2].min() and hulls.z_max[k] == members[:, 2].max()
        assert hulls.point_count[k] == len(members)


def test_merge_joins_hulls_closer_than_threshold_only():
    # three squares in a row 0.4 m apart, a fourth 1.0 m beyond the third
    squares = [np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float) + [x, 0] for x in (0.0, 1.4, 2.8, 4.8)]
    xyz = np.concatenate([np.column_stack([s, np.zeros(4)]) for s in squares])
    labels = np.repeat(np.arange(4), 4)
    merged = merge_hulls(cluster_hulls(xyz, labels), 0.5)
    assert merged.tolist() == [0, 0, 0, 1]
    assert merge_hulls(cluster_hulls(xyz, labels), 0.39).tolist() == [0, 1, 2, 3]


def test_far_vehicle_split_into_rings_is_merged():
    """Two ring segments 0.8 m apart in z on the same car side are joined by the BEV hull merge."""
    x = np.linspace(30.0, 34.5, 40)
    rings = [np.column_stack([x, np.full_like(x, 3.0), np.full_like(x, z)]) for z in (0.25, 1.05)]
    xyz = np.concatenate(rings)
    labels, hulls = cluster_points(xyz, ClusterConfig(tolerance_m=0.5, merge_distance_m=0.6))
    assert euclidean_clusters(xyz, 0.5).max() == 1
    assert labels.max() == 0 and hulls.point_count.tolist() == [80]
