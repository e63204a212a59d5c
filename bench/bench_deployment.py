"""Backfill wall time of the same chain and partitions, each mode simulating its own raw logs:
local multiprocess (SQLite instance, each step its own process) one partition run at a time and
two at once, cluster mode (PostgreSQL + Redis + two Celery workers on loopback, two partition
runs at once), and for reference ``r3 materialize`` in the local deployment (each run
in-process, one after another). Where the time goes: seconds per step kind from the event logs.

``R3_BENCH_PRESET`` (default ``small``) and ``R3_BENCH_PARTITIONS`` (a count or ``all``, the
default) choose the backfill; the chain is every partitioned asset of the logs chain.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
CHAIN = ("raw_logs,logs/point_clouds,logs/object_lists,logs/detection_quality,logs/tracks,"
         "logs/tracking_quality,logs/features")
"""Every partitioned asset of the logs chain (the ingest multi-asset brings ego_states and
ground_truth), with their checks."""
def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _union(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of [start, end] intervals (seconds)."""
    total, reach = 0.0, float("-inf")
    for start, end in sorted(intervals):
        if end > reach:
            total += end - max(start, reach)
            reach = end
    return total


def _step_seconds(instance, run_ids: list[str]) -> dict[str, float]:
    """Seconds per step (summed over runs); for Celery steps the hand-off: queue wait (task
    submitted -> a worker takes it) and worker start-up (taken -> the step starts: the worker
    rebuilds the job and the plan); per run the time no step of it ran (run start-up, waiting
    between dependent steps, queueing), summed, and the longest run."""
    import dagster as dg

    kinds = {dg.DagsterEventType.STEP_START, dg.DagsterEventType.STEP_SUCCESS,
             dg.DagsterEventType.STEP_FAILURE, dg.DagsterEventType.ENGINE_EVENT,
             dg.DagsterEventType.RUN_START, dg.DagsterEventType.RUN_SUCCESS,
             dg.DagsterEventType.RUN_FAILURE}
    totals: dict[str, float] = defaultdict(float)
    for run_id in run_ids:
        starts: dict[str, float] = {}
        submitted: dict[str, float] = {}
        taken: dict[str, float] = {}
        intervals: list[tuple[float, float]] = []
        run_span: list[float] = []
        for record in instance.get_records_for_run(run_id, of_type=kinds, limit=100000).records:
            entry = record.event_log_entry
            step = entry.step_key
            event = entry.dagster_event
            if event.event_type in (dg.DagsterEventType.RUN_START, dg.DagsterEventType.RUN_SUCCESS,
                                    dg.DagsterEventType.RUN_FAILURE):
                run_span.append(entry.timestamp)
                continue
            if step is None:
                continue
            if event.event_type == dg.DagsterEventType.ENGINE_EVENT:
                if event.message.startswith("Submitting celery task"):
                    submitted[step] = entry.timestamp
                elif "in celery worker" in event.message and step in submitted:
                    taken[step] = entry.timestamp
                    totals["(queue wait)"] += entry.timestamp - submitted.pop(step)
            elif event.event_type == dg.DagsterEventType.STEP_START:
                starts[step] = entry.timestamp
                if step in taken:
                    totals["(worker start-up)"] += entry.timestamp - taken.pop(step)
            elif step in starts:
                started = starts.pop(step)
                totals[step] += entry.timestamp - started
                intervals.append((started, entry.timestamp))
        if len(run_span) >= 2:
            duration = max(run_span) - min(run_span)
            totals["(runs: time with no step running)"] += duration - _union(intervals)
            totals["(longest run)"] = max(totals["(longest run)"], duration)
    return dict(totals)


def _backfill(settings, home: str, partitions: list[str], parallel: int):
    import dagster as dg

    from r3_assets.runtime.backfill import run_backfill

    with dg.DagsterInstance.from_config(home) as instance:
        t0 = time.perf_counter()
        outcomes = run_backfill(settings, instance, CHAIN, partitions, parallel=parallel,
                                echo=lambda line: None)
        seconds = time.perf_counter() - t0
        if not all(o.success for o in outcomes):
            raise RuntimeError(f"{settings.deployment} backfill failed")
        return seconds, _step_seconds(instance, [o.run_id for o in outcomes])


def _run_modes(base: Path, values: dict[str, str], common: dict, partitions: list[str]
               ) -> list[tuple[str, float, dict[str, float]]]:
    """Backfill ``partitions`` in every mode (the cluster of ``values`` already up); per mode
    its name, wall seconds and seconds per step."""
    import dagster as dg

    from r3_assets.definitions import build_definitions
    from r3_assets.deployment import instance_yaml
    from r3_assets.runtime.materialize import materialize
    from r3_assets.settings import Settings

    modes: list[tuple[str, float, dict[str, float]]] = []
    for name, deployment, parallel in (
            ("local multiprocess, one run at a time", "local", 1),
            ("local multiprocess, two runs at once", "local", 2),
            ("cluster, 2 workers, two runs at once", "cluster", 2),
            ("cluster, 2 workers, four runs at once", "cluster", 4)):
        settings = Settings(data_root=str(base / f"data_{len(modes)}"), deployment=deployment,
                            broker=values["R3_BROKER"], **common)
        if deployment == "local":
            home = base / f"home_{len(modes)}"
            home.mkdir()
            shutil.copy(instance_yaml("local"), home / "dagster.yaml")
        else:
            home = Path(values["DAGSTER_HOME"])
        print(f"   {name} ...", flush=True)
        seconds, steps = _backfill(settings, str(home), partitions, parallel)
        modes.append((name, seconds, steps))
    # r3 materialize in the local deployment: each partition's run in-process, in turn
    home = base / "home_inprocess"
    home.mkdir()
    shutil.copy(instance_yaml("local"), home / "dagster.yaml")
    inproc = Settings(data_root=str(base / "data_inprocess"), **common)
    print("   r3 materialize (in-process runs) ...", flush=True)
    with dg.DagsterInstance.from_config(str(home)) as instance:
        t0 = time.perf_counter()
        ok = materialize(build_definitions(inproc), instance, selection=CHAIN,
                         partitions=partitions, echo=lambda line: None)
        seconds = time.perf_counter() - t0
        if not ok:
            raise RuntimeError("in-process backfill failed")
        modes.append(("`r3 materialize`, in-process runs in turn", seconds,
                      _step_seconds(instance, [r.run_id for r in instance.get_runs()])))
    return modes


def _time_table(modes: list[tuple[str, float, dict[str, float]]]) -> list[str]:
    """Markdown lines: where each mode's time goes, step by step, and the bounds on 2 cores."""
    lines = ["", "Where the time goes (seconds summed over all runs, from the event logs; steps "
             "of concurrent runs overlap, so sums can exceed the wall time):", "",
             "| step | " + " | ".join(name for name, _, _ in modes) + " |",
             "|---|" + "---:|" * len(modes)]
    every = [steps for _, _, steps in modes]
    for step in sorted(set().union(*every), key=lambda s: (s.startswith("("), -every[0].get(s, 0.0))):
        lines.append(f"| {step} | " + " | ".join(f"{t.get(step, 0.0):.1f}" for t in every)
                     + " |")
    steps_only = [sum(v for k, v in t.items() if not k.startswith("(")) for t in every]
    lines += ["| all steps | " + " | ".join(f"{v:.1f}" for v in steps_only) + " |",
              "| core-seconds outside steps (wall x 2 cores - steps) | "
              + " | ".join(f"{seconds * 2 - v:.1f}" for (_, seconds, _), v
                           in zip(modes, steps_only)) + " |",
              "| bound on 2 cores: max(all steps / 2, longest run) | "
              + " | ".join(f"{max(v / 2, t.get('(longest run)', 0.0)):.1f}"
                           for t, v in zip(every, steps_only)) + " |"]
    alone = steps_only[-1]  # in-process: one step at a time on an otherwise idle machine
    lines += ["", "Steps running side by side are slower than alone: all steps took "
              + ", ".join(f"{v / alone:.2f}x" for v in steps_only[:-1])
              + " their in-process time in the modes above (same order)."]
    return lines


def main() -> str:
    from r3_ops.core.categories import PARTITION_KEYS

    preset = os.environ.get("R3_BENCH_PRESET", "small")
    count = os.environ.get("R3_BENCH_PARTITIONS", "all")
    partitions = list(PARTITION_KEYS) if count == "all" else list(PARTITION_KEYS)[:int(count)]
    base = Path(tempfile.mkdtemp(prefix="r3-bench-cluster-"))
    os.chmod(base, 0o755)
    state = base / "cluster"
    env = {**os.environ, "R3_CLUSTER_DIR": str(state), "R3_PG_PORT": str(_free_port()),
           "R3_REDIS_PORT": str(_free_port()), "R3_WORKERS": "2", "PYTHON": sys.executable}
    script = REPO / "deploy" / "cluster" / "cluster.sh"
    started = time.perf_counter()
    up = subprocess.run([str(script), "up"], env=env, capture_output=True, text=True)
    cluster_up_s = time.perf_counter() - started
    if up.returncode != 0:
        raise RuntimeError(f"{script} up failed: {up.stdout}{up.stderr}")
    try:
        values = dict(line.removeprefix("export ").split("=", 1)
                      for line in (state / "env").read_text().splitlines())
        os.environ["R3_POSTGRES_URL"] = values["R3_POSTGRES_URL"]
        common = dict(raw_folder=None, preset=preset, seed=0, release_path="unused",
                      training="quick")
        modes = _run_modes(base, values, common, partitions)
    finally:
        subprocess.run([str(script), "down"], env=env, capture_output=True)
        shutil.rmtree(base, ignore_errors=True)

    baseline = modes[0][1]
    frames = {"tiny": "430", "small": "3,137"}.get(preset, "?")
    lines = [f"## Cluster mode: backfill of {len(partitions)} partitions ({preset} preset, "
             f"{frames} frames; every partitioned asset of the logs chain with its checks)", "",
             f"Machine: {os.cpu_count()} cores (load average at the end "
             f"{os.getloadavg()[0]:.1f}). Local: SQLite instance, multiprocess executor (each "
             f"step its own process, at most one per core). Cluster: PostgreSQL + Redis + 2 "
             f"Celery workers (prefork, concurrency 1) on loopback. \"Runs at once\": partition "
             f"runs submitted together (`run_backfill(parallel=...)`). All modes simulate their "
             f"own raw logs (same bytes). Cluster start-up, not in the figures: "
             f"{cluster_up_s:.1f} s.", "",
             "| mode | wall s | speed-up vs local, one run at a time |", "|---|---:|---:|"]
    lines += [f"| {name} | {seconds:.1f} | {baseline / seconds:.2f} |"
              for name, seconds, _ in modes]
    lines += _time_table(modes)
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print(main())
