"""Benchmark: the detection step on full simulated three-sensor frames, one core.

Frames: two scenarios of the ``small`` preset (the urban one, the densest clutter, and a
crossroad one), simulated into a temporary directory and read back with the project's ingest.
``R3_BENCH_DETECT_LOGS`` (a directory of MCAP logs) replaces the simulation.

Ours: :func:`r3_ops.perception.detect.detect_frame` (ground removal, voxel Euclidean clustering, hulls, GJK
merge, batched box fit, filter). Reference, on the same frames and the same non-ground points:
scikit-learn ``DBSCAN(eps=d, min_samples=1)`` (the same partition as exact Euclidean clustering)
plus shapely's ``minimum_rotated_rectangle`` per cluster. Targets: >= 30 frames/s and >= 5x the
reference.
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


def _reference(obstacles: np.ndarray, tolerance_m: float, min_points: int
               ) -> tuple[np.ndarray, list, float, float]:
    """DBSCAN(min_samples=1) clusters and shapely minimum rotated rectangles of the clusters with
    at least ``min_points`` points; with the seconds spent in each."""
    import shapely
    from sklearn.cluster import DBSCAN

    t0 = time.perf_counter()
    labels = DBSCAN(eps=tolerance_m, min_samples=1).fit(obstacles).labels_
    t1 = time.perf_counter()
    order = np.argsort(labels, kind="stable")
    bounds = np.flatnonzero(np.r_[True, np.diff(labels[order]) != 0, True])
    boxes = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b - a >= min_points:
            boxes.append(shapely.minimum_rotated_rectangle(shapely.multipoints(obstacles[order[a:b], :2])))
    return labels, boxes, t1 - t0, time.perf_counter() - t1


def main() -> str:
    from r3_ops.perception.clustering import euclidean_clusters
    from r3_ops.perception.detect import DEFAULT, detect_frame
    from r3_ops.perception.ground import segment_ground

    frames, source = _load_frames()
    if not frames:
        raise RuntimeError("bench_detect: no frames")
    config = DEFAULT
    detect_frame(frames[0], config)  # compile / load the numba caches

    timings: dict[str, float] = {}
    objects = 0
    start = time.perf_counter()
    for xyz in frames:
        objects += detect_frame(xyz, config, timings=timings)["cx"].size
    ours = time.perf_counter() - start

    obstacles = [xyz[segment_ground(xyz, config.ground).keep] for xyz in frames]
    ref_cluster = ref_boxes = 0.0
    identical = True
    for points in obstacles:
        labels, _, t_cluster, t_boxes = _reference(points, config.cluster.tolerance_m,
                                                   config.vehicle.min_points)
        ref_cluster += t_cluster
        ref_boxes += t_boxes
        ours_labels = euclidean_clusters(points, config.cluster.tolerance_m)
        _, first = np.unique(labels, return_index=True)
        rank = np.empty(labels.max() + 1, np.int64)
        rank[labels[np.sort(first)]] = np.arange(first.size)
        identical &= bool(np.array_equal(rank[labels], ours_labels))
    reference = timings["ground"] + ref_cluster + ref_boxes

    n = len(frames)
    points = np.mean([len(f) for f in frames])
    non_ground = np.mean([len(o) for o in obstacles])
    fps = n / ours
    ratio = reference / ours
    paper_min = PAPER_FRAMES / (2 * fps) / 60.0

    def ms(seconds: float) -> str:
        return f"{1000.0 * seconds / n:.2f}"

    rows = [
        "| step | ours (ms/frame) | reference (ms/frame) |",
        "|---|---:|---:|",
        f"| ground removal (polar grid; same for both) | {ms(timings['ground'])} | {ms(timings['ground'])} |",
        f"| clustering (voxel union-find + hulls + GJK merge / DBSCAN) | {ms(timings['cluster'])} | {ms(ref_cluster)} |",
        f"| boxes (batched gradient descent / minimum_rotated_rectangle) | {ms(timings['boxfit'])} | {ms(ref_boxes)} |",
        f"| vehicle filter | {ms(timings['filter'])} | - |",
        f"| **whole detection step** | **{ms(ours)}** | **{ms(reference)}** |",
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
        f"- Ours: **{fps:.1f} frames/s** (target >= 30: {'met' if fps >= 30 else 'NOT met'}).",
        f"- Reference (DBSCAN(min_samples=1) + minimum_rotated_rectangle): {n / reference:.1f} frames/s; "
        f"ours is **{ratio:.1f}x** faster (target >= 5x: {'met' if ratio >= 5 else 'NOT met'}).",
        f"- Partitions identical to DBSCAN(min_samples=1) on every frame: {'yes' if identical else 'NO'}.",
        f"- `paper` preset ({PAPER_FRAMES:,} frames) on two cores at this rate: {paper_min:.1f} min "
        f"(target < 35 min: {'met' if paper_min < 35 else 'NOT met'}).",
        f"- Machine load during the run (1-min load average): {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} cores; figures are slower under load.",
    ])


if __name__ == "__main__":
    print(main())
