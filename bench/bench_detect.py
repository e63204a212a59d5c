"""Benchmark: the detection step on full simulated three-sensor frames, one core.

Frames: two scenarios of the ``small`` preset (the urban one, the densest clutter, and a
crossroad one), simulated into a temporary directory and read back with the project's ingest.
``R3_BENCH_DETECT_LOGS`` (a directory of MCAP logs) replaces the simulation.

Ours: :func:`r3_ops.perception.detect.detect_frame` (ground removal, voxel Euclidean clustering, hulls, GJK
merge, batched box fit, filter). References for the clustering step, on the same frames and the
same non-ground points, each giving the same partition as exact Euclidean clustering:
scikit-learn ``DBSCAN(eps=d, min_samples=1)``, and scipy's ``cKDTree.query_pairs(d)`` +
``scipy.sparse.csgraph.connected_components`` (the strongest reference: the fastest in every run
so far); shapely's ``minimum_rotated_rectangle`` per cluster for the boxes. The reference
detection step is ground removal (ours, shared) + the faster clustering reference of the run +
the boxes. Targets: >= 30 frames/s (issue 4), >= 100 frames/s (issue 12) and >= 5x the reference.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

BENCH_PARTITIONS = ("unknown/any/expert", "fmtc/crossroad/failing_lane_keeping")
MAX_FRAMES = 120
PAPER_FRAMES = 62_755


def _frames(log_dir: Path) -> list[np.ndarray]:
    from r3_ops.sources.ingest import open_log

    frames: list[np.ndarray] = []
    for path in sorted(log_dir.rglob("*.mcap")):
        for table in open_log(path).frames():
            frames.append(np.column_stack([table.column(c).to_numpy() for c in ("x", "y", "z")])
                          .astype(np.float64))
            if len(frames) >= MAX_FRAMES:
                return frames
    return frames


def _load_frames() -> tuple[list[np.ndarray], str]:
    given = os.environ.get("R3_BENCH_DETECT_LOGS")
    if given:
        return _frames(Path(given)), f"logs in {given}"
    from r3_ops.sim.simulate import simulate

    with tempfile.TemporaryDirectory() as tmp:
        simulate("small", 0, tmp, partition_keys=list(BENCH_PARTITIONS))
        return _frames(Path(tmp)), f"`small` preset, seed 0, partitions {', '.join(BENCH_PARTITIONS)}"


def _kdtree_labels(points: np.ndarray, tolerance_m: float) -> np.ndarray:
    """Exact Euclidean clustering: connected components of the graph of point pairs at most
    ``tolerance_m`` apart (cKDTree.query_pairs)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(tolerance_m, output_type="ndarray")
    n = len(points)
    graph = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def _same_partition(labels: np.ndarray, ours: np.ndarray) -> bool:
    """Whether ``labels`` is ``ours`` up to renumbering (ours: clusters by first point)."""
    _, first = np.unique(labels, return_index=True)
    rank = np.empty(labels.max() + 1, np.int64)
    rank[labels[np.sort(first)]] = np.arange(first.size)
    return bool(np.array_equal(rank[labels], ours))


def _reference(obstacles: np.ndarray, tolerance_m: float, min_points: int
               ) -> tuple[np.ndarray, np.ndarray, list, float, float, float]:
    """DBSCAN(min_samples=1) and cKDTree + connected components clusters, shapely minimum
    rotated rectangles of the clusters with at least ``min_points`` points; with the seconds
    spent in each."""
    import shapely
    from sklearn.cluster import DBSCAN

    t0 = time.perf_counter()
    labels = DBSCAN(eps=tolerance_m, min_samples=1).fit(obstacles).labels_
    t1 = time.perf_counter()
    kd_labels = _kdtree_labels(obstacles, tolerance_m)
    t2 = time.perf_counter()
    order = np.argsort(labels, kind="stable")
    bounds = np.flatnonzero(np.r_[True, np.diff(labels[order]) != 0, True])
    boxes = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b - a >= min_points:
            boxes.append(shapely.minimum_rotated_rectangle(shapely.multipoints(obstacles[order[a:b], :2])))
    return labels, kd_labels, boxes, t1 - t0, t2 - t1, time.perf_counter() - t2


def _report(n: int, source: str, points: float, non_ground: float, objects: int, ours: float,
            timings: dict[str, float], ref: dict[str, float], identical: dict[str, bool]) -> str:
    """The Markdown section: per-step times of ours and of the references, ratios against the
    strongest (fastest) clustering reference."""
    strongest = min(("DBSCAN", "cKDTree"), key=lambda name: ref[name])
    reference = timings["ground"] + ref[strongest] + ref["boxes"]
    fps = n / ours
    ratio = reference / ours
    paper_min = PAPER_FRAMES / (2 * fps) / 60.0

    def ms(seconds: float) -> str:
        return f"{1000.0 * seconds / n:.2f}"

    names = {"DBSCAN": "DBSCAN(min_samples=1)",
             "cKDTree": "cKDTree.query_pairs + connected_components"}
    rows = [
        "| step | ours (ms/frame) | reference (ms/frame) |",
        "|---|---:|---:|",
        f"| ground removal (polar grid; same for both) | {ms(timings['ground'])} | {ms(timings['ground'])} |",
        f"| clustering (voxel union-find + hulls + GJK merge / {names['DBSCAN']}) | {ms(timings['cluster'])} | {ms(ref['DBSCAN'])} |",
        f"| clustering (same / {names['cKDTree']}) | {ms(timings['cluster'])} | {ms(ref['cKDTree'])} |",
        f"| boxes (batched gradient descent / minimum_rotated_rectangle) | {ms(timings['boxfit'])} | {ms(ref['boxes'])} |",
        f"| vehicle filter | {ms(timings['filter'])} | - |",
        f"| **whole detection step** (reference with {names[strongest]}) | **{ms(ours)}** | **{ms(reference)}** |",
    ]
    return "\n".join([
        "## Detection (issue 4)",
        "",
        f"{n} full three-sensor frames ({source}), {points:,.0f} points per frame, {non_ground:,.0f} "
        f"after ground removal; one core (NUMBA_NUM_THREADS=1, OMP_NUM_THREADS=1); "
        f"{objects / n:.1f} vehicles reported per frame.",
        "",
        *rows,
        "",
        f"- Ours: **{fps:.1f} frames/s** (issue 4's target >= 30: {'met' if fps >= 30 else 'NOT met'}; "
        f"issue 12's >= 100: {'met' if fps >= 100 else 'NOT met'}).",
        f"- Strongest reference: {names[strongest]} (clustering {max(ref['DBSCAN'], ref['cKDTree']) / ref[strongest]:.1f}x "
        f"faster than the other) + minimum_rotated_rectangle: {n / reference:.1f} frames/s; ours is "
        f"**{ratio:.1f}x** faster (target >= 5x: {'met' if ratio >= 5 else 'NOT met'}); our "
        f"clustering step alone is {ref[strongest] / timings['cluster']:.1f}x faster than its "
        f"clustering.",
        f"- Partitions identical to ours on every frame: DBSCAN(min_samples=1) "
        f"{'yes' if identical['DBSCAN'] else 'NO'}, cKDTree + connected components "
        f"{'yes' if identical['cKDTree'] else 'NO'}.",
        f"- `paper` preset ({PAPER_FRAMES:,} frames) on two cores at this rate: {paper_min:.1f} min "
        f"(target < 35 min: {'met' if paper_min < 35 else 'NOT met'}).",
        f"- Machine load during the run (1-min load average): {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} cores; figures are slower under load.",
    ])


def main() -> str:
    from r3_ops.perception.clustering import euclidean_clusters
    from r3_ops.perception.detect import DEFAULT, detect_frame
    from r3_ops.perception.ground import segment_ground

    frames, source = _load_frames()
    if not frames:
        raise RuntimeError("bench_detect: no frames")
    config = DEFAULT
    for xyz in frames:  # compile / load the numba caches (a kernel one frame does not reach
        detect_frame(xyz, config)  # would compile inside the timed loop)

    timings: dict[str, float] = {}
    objects = 0
    start = time.perf_counter()
    for xyz in frames:
        objects += detect_frame(xyz, config, timings=timings)["cx"].size
    ours = time.perf_counter() - start

    obstacles = [xyz[segment_ground(xyz, config.ground).keep] for xyz in frames]
    ref = {"DBSCAN": 0.0, "cKDTree": 0.0, "boxes": 0.0}
    identical = {"DBSCAN": True, "cKDTree": True}
    for points in obstacles:
        labels, kd_labels, _, t_dbscan, t_kd, t_boxes = _reference(
            points, config.cluster.tolerance_m, config.vehicle.min_points)
        ref["DBSCAN"] += t_dbscan
        ref["cKDTree"] += t_kd
        ref["boxes"] += t_boxes
        ours_labels = euclidean_clusters(points, config.cluster.tolerance_m)
        identical["DBSCAN"] &= _same_partition(labels, ours_labels)
        identical["cKDTree"] &= _same_partition(kd_labels, ours_labels)
    return _report(len(frames), source, np.mean([len(f) for f in frames]),
                   np.mean([len(o) for o in obstacles]), objects, ours, timings, ref, identical)


if __name__ == "__main__":
    print(main())
