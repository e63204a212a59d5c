"""Benchmark of the driving simulator (issue 2): simulated frames per second on one core with the
three LiDARs cast and the MCAP log written, peak RSS, bytes per frame on disk, and the split of the
time between dynamics (traffic, ego, behaviours), scene assembly (ground window, clutter culling),
ray casting and log writing.

Each measurement runs in a fresh subprocess pinned to one thread (NUMBA_NUM_THREADS=1,
OMP_NUM_THREADS=1) after a warm-up run that fills numba's cache, so its peak RSS is its own.
The reference is the issue's target of 20 frames/s (the ``paper`` preset's 62,755 frames in under
an hour); the ratio column is measured / target. A second table runs the same scenarios with the
simulator before the richer street (issue 13: vehicles as parts, street furniture, pedestrians and
cyclists), checked out at :data:`BEFORE_STREET` into a temporary git worktree, and shows what the
additions cost per part of the frame; a third the same against :data:`SLICED` (sweeps cast in
slices, each with its scene: that simulator counts its per-slice scene builds as casting); a fourth
against :data:`MAX_HEIGHT_TILES` (the ground walk bounded by tiles' maximum heights, the ground window
rebuilt whole, the ego body tested by every ray). The main table takes the faster of two runs of each
case (the machine's speed varies by tens of percent within minutes; the slower run is noise).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BEFORE_STREET = "c3101b1"
"""The last commit whose simulator draws vehicles as solid boxes and has no street furniture (version 3)."""
SLICED = "f2105e7"
"""The last commit whose simulator casts each sweep in 10 azimuth slices, each against a scene of its
own at its middle firing time (version 4), with continuous intensities."""
MAX_HEIGHT_TILES = "7fcd95d"
"""The last commit whose ground walk skips a tile only when the ray stays above the tile's maximum
height, whose ground window is rebuilt whole and whose every ray tests the ego body (logs
byte-identical to today's)."""
TARGET_FPS = 20.0
PAPER_FRAMES = 62_755
CASES = (
    ("expert highway (3 lanes each way, 90 km/h)", "expert_highway", "highway/any/expert", 150),
    ("expert urban (grid, parked cars, buildings)", "expert_urban", "urban/any/expert", 150),
    ("expert FMTC track (crossroad, roundabouts)", "expert_fmtc", "fmtc/any/expert", 150),
    ("abnormal crossroad near collision", "red_light", "fmtc/crossroad/near_collision", 60),
)


def _child(behaviour: str, key: str, n_frames: int, out_dir: str) -> dict:
    """Runs inside the subprocess: simulate one scenario, report timings."""
    import resource
    import time

    from r3_ops.sim.presets import ScenarioSpec
    from r3_ops.sim.simulate import StepTimes, scenario_path, write_scenario

    spec = ScenarioSpec("expert_scenario_001" if key.endswith("expert") else "abnormal_scenario_001", key,
                        behaviour, n_frames)
    times = StepTimes()
    t0, c0 = time.perf_counter(), time.process_time()
    path = write_scenario(spec, 1, scenario_path(out_dir, spec), "bench", times=times)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"wall_s": wall, "cpu_s": cpu, "frames": times.frames, "dynamics_s": times.dynamics, "scene_s": times.scene,
            "casting_s": times.casting, "writing_s": times.writing, "bytes": path.stat().st_size,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def _run(behaviour: str, key: str, n_frames: int, checkout: Path = REPO) -> dict:
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(checkout))
    with tempfile.TemporaryDirectory() as out:
        code = ("import json, sys; sys.path.insert(0, %r); import bench_sim; "
                "print(json.dumps(bench_sim._child(%r, %r, %d, %r)))" % (str(Path(__file__).parent), behaviour,
                                                                         key, n_frames, out))
        # cwd: the temporary folder, so that ``-c``'s sys.path[0] (the working directory) does not put
        # this checkout before ``checkout``
        result = subprocess.run([sys.executable, "-c", code], env=env, cwd=out, capture_output=True, text=True,
                                check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


PARTS = ("dynamics", "scene", "casting", "writing")


def _per_frame_ms(r: dict) -> dict[str, float]:
    """CPU ms per frame of each part (the process's CPU time split by the parts' wall shares)."""
    scale = r["cpu_s"] / r["wall_s"]
    return {k: 1000.0 * r[f"{k}_s"] * scale / r["frames"] for k in PARTS}


def _rows_against(commit: str) -> list[str]:
    """Each case with the simulator of ``commit`` beside today's (run alternately): CPU ms per frame."""
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "before"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), commit],
                       check=True, capture_output=True)
        try:
            _run("red_light", "fmtc/crossroad/near_collision", 5, tree)  # its own numba cache
            rows = []
            for label, behaviour, key, n_frames in CASES:
                before, after = _run(behaviour, key, n_frames, tree), _run(behaviour, key, n_frames)
                b, a = _per_frame_ms(before), _per_frame_ms(after)
                cells = " | ".join(f"{b[k]:.1f} / {a[k]:.1f}" for k in PARTS)
                b_ms, a_ms = 1000 * before["cpu_s"] / before["frames"], 1000 * after["cpu_s"] / after["frames"]
                rows.append(f"| {label} | {cells} | {b_ms:.1f} / {a_ms:.1f} | {a_ms / b_ms:.2f} | "
                            f"{before['bytes'] / before['frames'] / 1e6:.2f} / {after['bytes'] / after['frames'] / 1e6:.2f} |")
            return rows
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)], check=False,
                           capture_output=True)


def main() -> str:
    _run("red_light", "fmtc/crossroad/near_collision", 5)  # warm-up: numba compile cache
    rows, total_frames, total_wall, total_cpu = [], 0, 0.0, 0.0
    for label, behaviour, key, n_frames in CASES:
        r = min((_run(behaviour, key, n_frames) for _ in range(2)), key=lambda run: run["cpu_s"])
        fps = r["frames"] / r["wall_s"]
        cpu_fps = r["frames"] / r["cpu_s"]
        per = _per_frame_ms(r)
        total_frames += r["frames"]
        total_wall += r["wall_s"]
        total_cpu += r["cpu_s"]
        rows.append(f"| {label} | {r['frames']} | {fps:.1f} | {cpu_fps:.1f} | {cpu_fps / TARGET_FPS:.2f} | "
                    f"{per['dynamics']:.1f} | "
                    f"{per['scene']:.1f} | {per['casting']:.1f} | {per['writing']:.1f} | "
                    f"{r['bytes'] / r['frames'] / 1e6:.2f} | {r['peak_rss_mib']:.0f} |")
    overall, overall_cpu = total_frames / total_wall, total_frames / total_cpu
    load = os.getloadavg()[0]
    summary = (f"Overall {overall:.1f} frames/s wall, {overall_cpu:.1f} frames/s per CPU second "
               f"({overall_cpu / TARGET_FPS:.2f} x target): the `paper` preset ({PAPER_FRAMES:,} frames) needs "
               f"about {PAPER_FRAMES / overall_cpu / 3600:.2f} h of one core.")
    sliced = _rows_against(SLICED)
    before = _rows_against(BEFORE_STREET)
    tiles = _rows_against(MAX_HEIGHT_TILES)
    lines = [
        "## Simulator (issue 2)",
        "",
        "One thread (NUMBA_NUM_THREADS=1), three VLP-16 Hi-Res sweeps cast per frame and the MCAP log "
        f"(zstd, CRCs) written; target {TARGET_FPS:.0f} frames/s on one core. `frames/s (wall)` is what "
        f"this run saw on a shared machine (1-minute load average {load:.1f} on {os.cpu_count()} cores); "
        "`frames/s (CPU)` divides by the process's own CPU time, i.e. the rate on a dedicated core; "
        "each case is the faster of two runs. Per-frame parts in CPU ms.",
        "",
        "| scenario | frames | frames/s (wall) | frames/s (CPU) | CPU ratio to target | dynamics | scene | casting | "
        "writing | MB/frame on disk | peak RSS (MiB) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        summary,
        "",
        f"What the richer street costs (issue 13): the same scenarios with the simulator of `{BEFORE_STREET}` "
        "(vehicles as solid boxes, no street furniture, pedestrians or cyclists) / today's, CPU ms per frame, "
        f"in the same run (load average {os.getloadavg()[0]:.1f} at the end).",
        "",
        "| scenario | dynamics | scene | casting | writing | total | ratio | MB/frame |",
        "|---|---|---|---|---|---|---|---|",
        *before,
        "",
        f"What casting every ray at its own firing time costs (issue 12) against the simulator of `{SLICED}`, "
        "which cast each sweep in 10 azimuth slices, each against a scene of its own (10 scene builds, culls and "
        "kernel calls per sweep instead of one), with continuous intensities (today's are integers, as the "
        "VLP-16 reports them, which zstd packs tighter): CPU ms per frame, then / now, in the same run.",
        "",
        "| scenario | dynamics | scene | casting | writing | total | ratio | MB/frame |",
        "|---|---|---|---|---|---|---|---|",
        *sliced,
        "",
        f"What the tilted ground bounds, the reused ground window and the ego body's azimuth culling save, "
        f"against the simulator of `{MAX_HEIGHT_TILES}` (same logs, byte for byte): CPU ms per frame, then / now, "
        "in the same run.",
        "",
        "| scenario | dynamics | scene | casting | writing | total | ratio | MB/frame |",
        "|---|---|---|---|---|---|---|---|",
        *tiles,
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(main())
