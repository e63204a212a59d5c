"""Benchmark: MCAP ingest throughput and memory versus a bare ``mcap`` reader pass (issue 3).

Writes (once, reused afterwards) a synthetic 10,000-frame log into ``bench/out/`` with
:class:`r3_ops.logformat.writer.LogWriter`: three LiDARs of about 30k points per sweep (VLP-16-like ring /
azimuth pattern over a simple scene, 10 Hz, phases offset), INS at 50 Hz, lanes at 15 Hz,
decision at 1 Hz, ground truth at 10 Hz. Then, each in its own subprocess (one core:
``NUMBA_NUM_THREADS=OMP_NUM_THREADS=1``):

- the floor: a bare ``mcap`` reader pass decoding every message (CRC validation on, the ROS 2
  decoder, ``np.frombuffer`` of each cloud);
- the ingest: :func:`r3_ops.sources.ingest.open_log` and a full iteration of ``frames()``.

Reports frames/s, MB/s of MCAP read, the ratio ingest / bare (target <= 3) and the ingest's peak
RSS (target < 1 GiB). ``R3_BENCH_INGEST_FRAMES`` overrides the frame count (for a quick look).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "bench" / "out"
FRAMES = int(os.environ.get("R3_BENCH_INGEST_FRAMES", "10000"))
AZIMUTH_STEPS = 1875          # 16 x 1875 = 30,000 rays per sweep
ELEVATIONS_DEG = (-10.0, 0.67, -8.67, 2.0, -7.33, 3.33, -6.0, 4.67, -4.67, 6.0, -3.33, 7.33,
                  -2.0, 8.67, -0.67, 10.0)
VARIANTS = 8                  # distinct synthetic sweeps per sensor, cycled
T0 = 1_700_000_000_000_000_000


def _synthetic_sweeps(seed: int) -> list[np.ndarray]:
    """VLP-16-like sweeps in the sensor frame: rays to the ground (sensor 0.6 m high) or to a
    cylinder of walls at 15-60 m, 1.5 cm range noise, 2 mm quantisation, every ray returning."""
    from r3_ops.logformat.contract import POINT_DTYPE

    rng = np.random.default_rng(seed)
    elevation = np.radians(np.array(ELEVATIONS_DEG))[:, None]
    azimuth = np.linspace(0, 2 * np.pi, AZIMUTH_STEPS, endpoint=False)[None, :]
    sweeps = []
    for _ in range(VARIANTS):
        wall = rng.uniform(15, 60) * (1 + 0.3 * np.sin(3 * azimuth + rng.uniform(0, 6)))
        ground = np.where(elevation < 0, 0.6 / np.maximum(np.sin(-elevation), 1e-3), np.inf)
        horizontal = np.minimum(wall, ground * np.cos(elevation))
        r = horizontal / np.cos(elevation) + rng.normal(0, 0.015, (16, AZIMUTH_STEPS))
        r = np.round(r / 0.002) * 0.002
        points = np.zeros(16 * AZIMUTH_STEPS, POINT_DTYPE)
        order = np.argsort(np.broadcast_to(azimuth, (16, AZIMUTH_STEPS)), axis=None, kind="stable")
        el = np.broadcast_to(elevation, r.shape).reshape(-1)[order]
        az = np.broadcast_to(azimuth, r.shape).reshape(-1)[order]
        rr = r.reshape(-1)[order]
        points["x"] = rr * np.cos(el) * np.cos(az)
        points["y"] = rr * np.cos(el) * np.sin(az)
        points["z"] = rr * np.sin(el)
        points["intensity"] = np.clip(rng.normal(40, 20, points.size), 0, 255).round()
        points["ring"] = np.tile(np.arange(16, dtype=np.uint16), AZIMUTH_STEPS)
        points["time"] = az / (2 * np.pi) * 0.1
        sweeps.append(points)
    return sweeps


def write_log(path: Path, frames: int) -> float:
    """Write the benchmark log; returns the seconds it took."""
    from r3_ops.logformat.contract import SENSOR_FRAMES
    from r3_ops.logformat.writer import LogWriter

    start = time.perf_counter()
    sweeps = {sensor: _synthetic_sweeps(i) for i, sensor in enumerate(SENSOR_FRAMES)}
    extrinsics = {"front_left": np.eye(4), "front_right": np.eye(4), "rear": np.eye(4)}
    for m, (x, y, yaw) in zip(extrinsics.values(), ((3.6, 0.8, 0.7), (3.6, -0.8, -0.7),
                                                     (-0.9, 0.0, math.pi))):
        m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        m[:3, 3] = (x, y, 0.6)
    phases = {"front_left": 0, "front_right": 33_000_000, "rear": 66_000_000}
    lanes = np.array([[1.8, 0.01, 1e-4, 1e-6], [-1.7, 0.01, 1e-4, 1e-6],
                      [5.3, 0.01, 1e-4, 1e-6], [-5.2, 0.01, 1e-4, 1e-6]])
    objects = {"id": np.arange(6), "vehicle_class": ["car", "suv", "truck"] * 2,
               "parked": np.zeros(6, bool),
               **{k: np.linspace(1, 6, 6) for k in ("x", "y", "z", "theta", "v", "ax", "omega",
                                                     "l", "w", "h")}}
    summary = {"data_name": "bench_ingest", "data_type": "expert", "n_frames": frames,
               "location": {"highway": True, "urban": False, "FMTC": False}}
    with LogWriter(path, summary) as log:
        log.tf_static(T0, extrinsics)
        lane_next = decision_next = T0
        for k in range(frames):
            base = T0 + k * 100_000_000
            for step in range(5):  # INS at 50 Hz
                t = base + step * 20_000_000
                ts = (t - T0) / 1e9
                log.fix(t, 37.0 + 1e-6 * ts, 127.0 + 1e-6 * ts, 40.0)
                log.imu(t, (0.01 * ts) % (2 * math.pi), 0.01, 0.1, 0.0)
                log.odom(t, 20.0, 0.0, 0.01)
                if t >= lane_next:
                    log.lanes(t, lanes)
                    lane_next += 66_666_667
                if t >= decision_next:
                    log.decision(t, 1)
                    decision_next += 1_000_000_000
                for sensor, phase in phases.items():
                    if step * 20_000_000 <= phase < (step + 1) * 20_000_000:
                        log.point_cloud(sensor, base + phase, sweeps[sensor][k % VARIANTS])
            log.ground_truth(base, objects)
    return time.perf_counter() - start


_BARE = r"""
import json, resource, sys, time
import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from r3_ops.logformat.contract import POINT_DTYPE
start = time.perf_counter()
cpu0 = sum(resource.getrusage(resource.RUSAGE_SELF)[:2])
clouds = points = 0
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
    for schema, channel, message, ros in reader.iter_decoded_messages():
        if schema.name == "sensor_msgs/msg/PointCloud2":
            points += len(np.frombuffer(ros.data, POINT_DTYPE))
            clouds += 1
seconds = time.perf_counter() - start
usage = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"seconds": seconds, "cpu_seconds": usage.ru_utime + usage.ru_stime - cpu0,
                  "clouds": clouds, "points": points,
                  "rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""

_INGEST = r"""
import json, resource, sys, time
from r3_ops.sources.ingest import open_log
start = time.perf_counter()
cpu0 = sum(resource.getrusage(resource.RUSAGE_SELF)[:2])
log = open_log(sys.argv[1])
rows = 0
for table in log.frames():
    rows += table.num_rows
seconds = time.perf_counter() - start
usage = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"seconds": seconds, "cpu_seconds": usage.ru_utime + usage.ru_stime - cpu0,
                  "rows": rows, "stats": log.stats,
                  "ego_rows": log.ego_states.num_rows,
                  "rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def _run(code: str, path: Path) -> dict:
    env = {**os.environ, "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    result = subprocess.run([sys.executable, "-c", code, str(path)], env=env, check=True,
                            capture_output=True, text=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def _log_frames(path: Path) -> int | None:
    """Front-left message count of an existing, finished benchmark log (None if unusable)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        channel = next(c for c in summary.channels.values()
                       if c.topic == "/lidar/front_left/points")
        return summary.statistics.channel_message_counts[channel.id]
    except Exception:  # a missing, unfinished or foreign file is simply rewritten
        return None


def main() -> str:
    """Run the benchmark; a Markdown section (heading + table)."""
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"ingest_{FRAMES}_frames.mcap"
    write_seconds = None
    if _log_frames(path) != FRAMES:
        write_seconds = write_log(path, FRAMES)
    size_mb = path.stat().st_size / 1e6
    bare = _run(_BARE, path)
    ingest = _run(_INGEST, path)
    stats = ingest["stats"]
    if stats["frames"] != FRAMES or ingest["ego_rows"] != FRAMES:
        raise RuntimeError(f"{path}: ingest produced {stats['frames']} frames, expected {FRAMES}")
    ratio = ingest["seconds"] / bare["seconds"]
    cpu_ratio = ingest["cpu_seconds"] / bare["cpu_seconds"]
    load = os.getloadavg()[0]
    rss_mib = ingest["rss_kib"] / 1024
    lines = [
        "## Ingest (MCAP log -> point_clouds + ego_states)",
        "",
        f"Synthetic log: {FRAMES:,} frames, 3 LiDARs x {16 * AZIMUTH_STEPS:,} points per sweep, "
        f"INS 50 Hz, lanes 15 Hz; {size_mb:,.0f} MB on disk (zstd chunks, CRCs on)"
        + (f", written in {write_seconds:,.0f} s." if write_seconds else " (reused)."),
        "One core per pass (separate subprocesses, NUMBA/OMP threads = 1).",
        "",
        "| pass | seconds | CPU seconds | frames/s | MB/s of MCAP | points/s | peak RSS (MiB) |",
        "|---|---:|---:|---:|---:|---:|---:|",
        f"| bare `mcap` reader, decode every message (floor) | {bare['seconds']:.1f} | "
        f"{bare['cpu_seconds']:.1f} | "
        f"{FRAMES / bare['seconds']:,.0f} | {size_mb / bare['seconds']:,.0f} | "
        f"{bare['points'] / bare['seconds'] / 1e6:,.1f} M | {bare['rss_kib'] / 1024:,.0f} |",
        f"| `r3_ops.sources.ingest` frames() | {ingest['seconds']:.1f} | {ingest['cpu_seconds']:.1f} | "
        f"{FRAMES / ingest['seconds']:,.0f} | {size_mb / ingest['seconds']:,.0f} | "
        f"{ingest['rows'] / ingest['seconds'] / 1e6:,.1f} M | {rss_mib:,.0f} |",
        "",
        f"Ratio ingest / bare read: **{ratio:.2f}x** wall clock, {cpu_ratio:.2f}x CPU time "
        f"(target <= 3x: {'met' if max(ratio, cpu_ratio) <= 3 else 'NOT met'}; machine load "
        f"average {load:.1f} at the end, so wall-clock rates are a lower bound). Ingest peak RSS **{rss_mib:,.0f} MiB** "
        f"(target < 1024 MiB: {'met' if rss_mib < 1024 else 'NOT met'}). "
        f"Ingest output: {ingest['rows']:,} points, {stats['incomplete_frames']} incomplete "
        f"frames, {stats['unused_sweeps']} unused edge sweeps.",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(main())
