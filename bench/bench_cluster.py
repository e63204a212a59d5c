"""Backfill wall time: local mode (``r3 materialize``: one run per partition, multiprocess
executor, SQLite instance) vs cluster mode (PostgreSQL + Redis + two Celery workers on loopback,
two partition runs at once), the same chain and partitions, both simulating their raw logs.

Reduced by default (machine shared by many): ``R3_BENCH_PRESET`` (``tiny``), ``R3_BENCH_PARTITIONS``
(a count, ``4``, or ``all``), chain ``raw_logs`` -> ``logs/tracks``. The issue's full figure is
``R3_BENCH_PRESET=small R3_BENCH_PARTITIONS=all python bench/bench_cluster.py``.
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
CHAIN = "raw_logs,logs/point_clouds,logs/object_lists,logs/tracks"
CHECK_SUFFIXES = ("_finite", "_schema", "_non_empty", "_value_ranges", "_frame_count",
                  "_frames_match_ego_states")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _step_seconds(instance, run_ids: list[str]) -> dict[str, float]:
    """Seconds per step kind (asset steps by name, every asset check together), and for Celery
    steps the hand-off: queue wait (task submitted -> a worker takes it) and worker start-up
    (taken -> the step starts: the worker rebuilds the job and the plan)."""
    import dagster as dg

    kinds = {dg.DagsterEventType.STEP_START, dg.DagsterEventType.STEP_SUCCESS,
             dg.DagsterEventType.STEP_FAILURE, dg.DagsterEventType.ENGINE_EVENT}
    totals: dict[str, float] = defaultdict(float)
    for run_id in run_ids:
        starts: dict[str, float] = {}
        submitted: dict[str, float] = {}
        taken: dict[str, float] = {}
        for record in instance.get_records_for_run(run_id, of_type=kinds, limit=100000).records:
            entry = record.event_log_entry
            step = entry.step_key
            event = entry.dagster_event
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
                kind = "asset checks" if step.endswith(CHECK_SUFFIXES) else step
                totals[kind] += entry.timestamp - starts.pop(step)
    return dict(totals)


def _backfill(settings, home: str, partitions: list[str], parallel: int):
    import dagster as dg

    from r3_assets.deployment import run_backfill

    with dg.DagsterInstance.from_config(home) as instance:
        t0 = time.perf_counter()
        outcomes = run_backfill(settings, instance, CHAIN, partitions, parallel=parallel,
                                echo=lambda line: None)
        seconds = time.perf_counter() - t0
        if not all(o.success for o in outcomes):
            raise RuntimeError(f"{settings.deployment} backfill failed")
        return seconds, _step_seconds(instance, [o.run_id for o in outcomes])


def main() -> str:
    import dagster as dg

    from r3_assets.definitions import build_definitions
    from r3_assets.deployment import instance_yaml
    from r3_assets.materialize import materialize
    from r3_assets.settings import Settings
    from r3_ops.categories import PARTITION_KEYS

    preset = os.environ.get("R3_BENCH_PRESET", "tiny")
    count = os.environ.get("R3_BENCH_PARTITIONS", "4")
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

        home = base / "local_home"
        home.mkdir()
        shutil.copy(instance_yaml("local"), home / "dagster.yaml")
        # r3 materialize: dg.materialize runs each partition's run in-process, one after another
        inproc = Settings(data_root=str(base / "inprocess_data"), **common)
        with dg.DagsterInstance.from_config(str(home)) as instance:
            t0 = time.perf_counter()
            ok = materialize(build_definitions(inproc), instance, selection=CHAIN,
                             partitions=partitions, echo=lambda line: None)
            inproc_s = time.perf_counter() - t0
            inproc_steps = _step_seconds(instance, [r.run_id for r in instance.get_runs()])
        if not ok:
            raise RuntimeError("in-process backfill failed")
        home2 = base / "local_home2"
        home2.mkdir()
        shutil.copy(instance_yaml("local"), home2 / "dagster.yaml")
        local = Settings(data_root=str(base / "local_data"), **common)
        local_s, local_steps = _backfill(local, str(home2), partitions, parallel=1)
        cluster = Settings(data_root=str(base / "cluster_data"), deployment="cluster",
                           broker=values["R3_BROKER"], **common)
        cluster_s, cluster_steps = _backfill(cluster, values["DAGSTER_HOME"], partitions,
                                             parallel=2)
    finally:
        subprocess.run([str(script), "down"], env=env, capture_output=True)
        shutil.rmtree(base, ignore_errors=True)

    lines = [f"## Cluster mode: backfill of {len(partitions)} partitions ({preset} preset, "
             f"{CHAIN.replace(',', ', ')})", "",
             f"Machine: {os.cpu_count()} cores shared with other users (load average at the "
             f"end {os.getloadavg()[0]:.1f}). Local multiprocess: one run per partition in "
             f"turn, each step its own process (max_concurrent = cores), SQLite instance. "
             f"Cluster: PostgreSQL + Redis + 2 Celery workers (prefork, concurrency 1) on "
             f"loopback, two partition runs at once. For reference `r3 materialize` (each run "
             f"in-process). Cluster start-up (not in the figures): {cluster_up_s:.1f} s.", "",
             "| mode | wall s | speed-up vs local multiprocess |", "|---|---:|---:|",
             f"| local multiprocess | {local_s:.1f} | 1.00 |",
             f"| cluster, 2 workers | {cluster_s:.1f} | {local_s / cluster_s:.2f} |",
             f"| `r3 materialize` (in-process runs) | {inproc_s:.1f} | "
             f"{local_s / inproc_s:.2f} |", "",
             "Where the time goes (seconds summed over all runs, from the event logs; steps "
             "overlap, so sums can exceed the wall time):", "",
             "| step | local multiprocess s | cluster s | in-process s |",
             "|---|---:|---:|---:|"]
    every = [local_steps, cluster_steps, inproc_steps]
    for step in sorted(set().union(*every), key=lambda s: -cluster_steps.get(s, 0.0)):
        lines.append(f"| {step} | " + " | ".join(f"{t.get(step, 0.0):.1f}" for t in every)
                     + " |")
    steps_only = [sum(v for k, v in t.items() if not k.startswith("(")) for t in every]
    lines += ["| all steps | " + " | ".join(f"{v:.1f}" for v in steps_only) + " |",
              f"| worker-seconds not in a step (wall x processes - steps) | "
              f"{local_s * 2 - steps_only[0]:.1f} | {cluster_s * 2 - steps_only[1]:.1f} | "
              f"{inproc_s - steps_only[2]:.1f} |"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print(main())
