"""Benchmark: feature build frames/s over the whole R3 light release (one core).

The release is imported from the archive into memory first (not timed here; see
``bench_release.py``). Timed: :func:`r3_ops.learning.features.build_features` in both dummy modes, and
:func:`r3_ops.learning.features.sample_arrays` for every protocol, split and window length. Reference in
the same run: a plain per-frame Python implementation of the same paper-mode state (loop over
frames, sort each frame's objects by distance, pad with dummies), checked to give identical
states; the ratio reference / vectorised is the speed-up.

Archive: ``$R3_RELEASE`` when it names a file, else ``../shared/data/r3-light.tar.gz``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import math  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import polars as pl  # noqa: E402

from r3_ops.learning.features import FeatureConfig, build_features, sample_arrays, state_columns  # noqa: E402
from r3_ops.sources.release import open_release  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def archive_path() -> Path:
    """The release archive to import."""
    configured = os.environ.get("R3_RELEASE")
    if configured and Path(configured).is_file():
        return Path(configured)
    return REPO.parent / "shared" / "data" / "r3-light.tar.gz"


def reference_states(ego_states: pl.DataFrame, tracks: pl.DataFrame) -> np.ndarray:
    """Paper-mode states, one Python loop iteration per frame (rows ordered by scenario, frame)."""
    by_frame: dict[tuple[str, int], list[dict]] = {}
    for obj in tracks.iter_rows(named=True):
        by_frame.setdefault((obj["scenario"], obj["frame"]), []).append(obj)
    rows = []
    for ego in ego_states.sort("scenario", "frame").iter_rows(named=True):
        objects = sorted(by_frame.get((ego["scenario"], ego["frame"]), ()),
                         key=lambda o: math.hypot(o["x"], o["y"]))
        state = [ego["speed_mps"], ego["lane_deviation_m"], float(ego["decision"])]
        for slot in range(5):
            if slot < len(objects):
                o = objects[slot]
                heading = (o["theta"] + math.pi) % (2 * math.pi) - math.pi
                state += [o["x"], o["y"], heading, o["v"], o["ax"], o["omega"]]
            else:
                state += [0.0, 0.0, 0.0, ego["speed_mps"], ego["accel_lon_mps2"], 0.0]
        rows.append(state)
    return np.array(rows, dtype=np.float32)


def _timed(function, *args, **kwargs):
    started = time.perf_counter()
    result = function(*args, **kwargs)
    return result, time.perf_counter() - started


def main() -> str:
    source = archive_path()
    if not source.is_file():
        raise FileNotFoundError(f"{source}: release archive missing (set R3_RELEASE)")
    with open_release(source) as release:
        ego_arrow, tracks_arrow = release.read_scenarios()
        keys = {s.name: s.partition_key for s in release.scenarios()}
    ego_states, tracks = pl.from_arrow(ego_arrow), pl.from_arrow(tracks_arrow)
    n = len(ego_states)

    rows: list[tuple[str, float, int]] = []
    build_features(ego_states, tracks, keys, FeatureConfig())  # warm-up (imports, allocations)
    features, paper_s = _timed(build_features, ego_states, tracks, keys, FeatureConfig())
    rows.append(("`build_features`, paper dummies + nearest first", paper_s, n))
    _, baseline_s = _timed(build_features, ego_states, tracks, keys,
                           FeatureConfig(dummies="baseline"))
    rows.append(("`build_features`, baseline (zero dummies, list order)", baseline_s, n))
    reference, reference_s = _timed(reference_states, ego_states, tracks)
    rows.append(("reference: per-frame Python loop (paper state only)", reference_s, n))
    identical = np.array_equal(reference, features.select(state_columns(5)).to_numpy())

    sample_rows: list[tuple[str, float, int]] = []
    for protocol in ("paper", "blocked"):
        for n_frames in (1, 5):
            for split in ("train", "test"):
                samples, seconds = _timed(sample_arrays, features, n_frames, protocol, split)
                sample_rows.append((f"`sample_arrays` {protocol}, {n_frames} frame(s), {split} "
                                    f"{samples.inputs.shape}", seconds, len(samples.targets)))

    lines = [
        "## Feature build (whole R3 light release, one core)",
        "",
        f"{n:,} frames, {len(tracks):,} objects; tables in memory.",
        "",
        "| step | seconds | rows | rows/s |",
        "|---|---:|---:|---:|",
    ]
    for name, seconds, count in rows + sample_rows:
        lines.append(f"| {name} | {seconds:.3f} | {count:,} | {count / seconds:,.0f} |")
    lines += [
        "",
        f"Vectorised build vs per-frame reference: **{reference_s / paper_s:.0f}x** faster "
        f"(states identical: {'yes' if identical else 'NO'}).",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(main())
