"""Paper scale (issue 15): the whole ``paper`` preset end to end on this machine, both cores.

What a user runs: a fresh data root and Dagster instance, ``R3_PRESET=paper`` (the release's 13
expert and 369 abnormal scenarios, 62,755 frames), full training, the local deployment with its
defaults (``r3 materialize`` runs the partitions one process per core). The chain is run stage by
stage, each stage one ``r3 materialize --select ...`` in a fresh interpreter, so that each stage
has its own wall time, CPU time and peak RSS; simulation is the ``raw_logs`` asset (the simulator
as the pipeline runs it, one partition per process). A single ``r3 materialize`` of everything
would overlap the stages' tails; the sum of the stages is the larger (honest) total.

Per stage: wall seconds, CPU seconds (the process and its partition processes), frames per wall
second, peak RSS of any one process; per table the bytes per frame on disk; the load average
before and after each stage. The data (about 53 GB) is deleted at the end. ``bench_scale`` has the
one-core cost per stage from ``tiny`` to fractions of this preset (how each stage grows).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import bench_scale  # noqa: E402  (bench/ is on sys.path: run.py and direct runs)

STAGES: tuple[tuple[str, str], ...] = (("simulate", "raw_logs"), *bench_scale.STAGES)
TARGET_S = 3600
"""Issue 15: the whole preset in under an hour on a 2-core machine."""


def _stage_line(stage: str, run: dict, frames: int) -> str:
    wall = run["wall_s"]
    return (f"| {stage} | {wall / 60:.1f} | {run['longest_s'] / 60:.1f} | {run['cpu_s'] / 60:.1f} "
            f"| {run['cpu_s'] / wall:.2f} "
            f"| {frames / wall:,.0f} | {run['rss_mib']:,.0f} | {run['load_before']:.1f} / "
            f"{run['load_after']:.1f} |")


PRESET = os.environ.get("R3_BENCH_PAPER_PRESET", "paper")
"""The preset run (``paper``; ``tiny`` to try the benchmark itself in a minute)."""


def _longest_partition_run(home: Path, since: float) -> float:
    """Seconds of the longest partition run that started after ``since`` (a Unix time): no
    schedule of the stage on any number of cores ends before it."""
    import dagster as dg

    with dg.DagsterInstance.from_config(str(home)) as instance:
        longest = 0.0
        for run in instance.get_runs():
            if not run.tags.get("dagster/partition"):
                continue                          # the fan-in and observation runs: no stats read
            stats = instance.get_run_stats(run.run_id)
            if stats.start_time and stats.end_time and stats.start_time >= since:
                longest = max(longest, stats.end_time - stats.start_time)
    return longest


def measure(base: Path) -> dict:
    """Every stage of the preset in ``base``, then the bytes per table."""
    data, home = base / "data", base / "dagster"
    data.mkdir(parents=True)
    home.mkdir()
    log = base / "console.log"
    env = {key: value for key, value in os.environ.items()
           if key not in ("R3_RAW", "NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    env.update({"R3_DATA": str(data), "DAGSTER_HOME": str(home), "R3_PRESET": PRESET,
                "R3_TRAINING": "full", "R3_DEPLOYMENT": "local"})
    stages = {}
    for stage, selection in STAGES:
        print(f"  paper: {stage} ...", flush=True)
        load_before, began = os.getloadavg()[0], time.time()
        stages[stage] = {**bench_scale._run(bench_scale._MATERIALIZE, [selection], env, log),
                         "load_before": load_before, "load_after": os.getloadavg()[0],
                         "longest_s": _longest_partition_run(home, began)}
        print(f"  paper: {stage} {stages[stage]['wall_s'] / 60:.1f} min", flush=True)
    sizes = {"raw MCAP": bench_scale._bytes(data / "raw")}
    sizes.update({table: bench_scale._table_bytes(data, table) for table in bench_scale.TABLES})
    sizes["everything else"] = bench_scale._bytes(data) - sum(sizes.values())
    return {"stages": stages, "bytes": sizes}


def main() -> str:
    from r3_ops.sim.presets import preset_scenarios

    specs = preset_scenarios(PRESET)
    frames = sum(spec.n_frames for spec in specs)
    started = os.getloadavg()[0]
    began = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=os.environ.get("R3_BENCH_TMP")) as tmp:
        result = measure(Path(tmp))
        shutil.rmtree(Path(tmp) / "data")
    total_wall = sum(run["wall_s"] for run in result["stages"].values())
    total_cpu = sum(run["cpu_s"] for run in result["stages"].values())
    failed = sorted({check for run in result["stages"].values() for check in run["failed_checks"]})
    sizes = result["bytes"]
    stored = sum(sizes.values()) - sizes["raw MCAP"]
    met = "met" if total_wall < TARGET_S else "NOT met"
    return "\n".join([
        f"## Paper scale: the whole `{PRESET}` preset end to end, both cores (issue 15)", "",
        f"{len(specs)} scenarios, {frames:,} frames, 13 partitions; fresh data root and instance, "
        f"`R3_PRESET={PRESET}`, full training, the local deployment's defaults ({os.cpu_count()} "
        f"cores: partition runs one process per core); each stage one `r3 materialize --select` in "
        f"a fresh interpreter (simulation: the `raw_logs` asset), the partition runs largest first. "
        f"Longest partition run: no schedule of the stage ends sooner. CPU: the stage's processes, "
        f"user + system; peak RSS: the largest single process. Load average {started:.1f} at the "
        f"start.", "",
        "| stage | wall min | longest partition run, min | CPU min | cores busy (CPU / wall) "
        "| frames / s (wall) | peak RSS (MiB) | load before / after |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
        *[_stage_line(stage, run, frames) for stage, run in result["stages"].items()],
        f"| **total** | **{total_wall / 60:.1f}** |  | {total_cpu / 60:.1f} | "
        f"{total_cpu / total_wall:.2f} | {frames / total_wall:,.0f} |  |  |", "",
        f"Target under 60 minutes of wall time: **{met}** ({total_wall / 60:.1f} min; the bench "
        f"itself, with the deletion, {(time.perf_counter() - began) / 60:.1f} min).",
        *(["", "Checks that failed (the assets were written): " + "; ".join(failed) + "."]
          if failed else []), "",
        "Bytes on disk per frame (each table's committed version):", "",
        "| table | KB / frame | GB |", "|---|---:|---:|",
        *[f"| {table} | {size / frames / 1e3:,.1f} | {size / 1e9:.2f} |" for table, size in sizes.items()],
        f"| **total** | {sum(sizes.values()) / frames / 1e3:,.1f} | {sum(sizes.values()) / 1e9:.2f} |", "",
        f"Everything the pipeline stores besides the raw logs: **{stored / frames / 1e6:.2f} MB per "
        f"frame** (target 0.5).",
    ])


if __name__ == "__main__":
    print(main())
