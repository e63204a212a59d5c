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
    """Seconds per step kind (asset steps by name, every asset check together)."""
    import dagster as dg

    kinds = {dg.DagsterEventType.STEP_START, dg.DagsterEventType.STEP_SUCCESS,
             dg.DagsterEventType.STEP_FAILURE}
    totals: dict[str, float] = defaultdict(float)
    for run_id in run_ids:
        starts: dict[str, float] = {}
        for record in instance.get_records_for_run(run_id, of_type=kinds, limit=100000).records:
            entry = record.event_log_entry
            step = entry.step_key
            if entry.dagster_event.event_type == dg.DagsterEventType.STEP_START:
                starts[step] = entry.timestamp
            elif step in starts:
                kind = "asset checks" if step.endswith(CHECK_SUFFIXES) else step
                totals[kind] += entry.timestamp - starts.pop(step)
    return dict(totals)


def main() -> str:
    import dagster as dg

    from r3_assets.definitions import build_definitions
    from r3_assets.deployment import instance_yaml, run_backfill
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
        local = Settings(data_root=str(base / "local_data"), **common)
        with dg.DagsterInstance.from_config(str(home)) as instance:
            t0 = time.perf_counter()
            ok = materialize(build_definitions(local), instance, selection=CHAIN,
                             partitions=partitions, echo=lambda line: None)
            local_s = time.perf_counter() - t0
            local_steps = _step_seconds(instance, [r.run_id for r in instance.get_runs()])
        if not ok:
            raise RuntimeError("local backfill failed")

        cluster = Settings(data_root=str(base / "cluster_data"), deployment="cluster",
                           broker=values["R3_BROKER"], **common)
        with dg.DagsterInstance.from_config(values["DAGSTER_HOME"]) as instance:
            t0 = time.perf_counter()
            outcomes = run_backfill(cluster, instance, CHAIN, partitions, parallel=2,
                                    echo=lambda line: None)
            cluster_s = time.perf_counter() - t0
            cluster_steps = _step_seconds(instance, [o.run_id for o in outcomes])
        if not all(o.success for o in outcomes):
            raise RuntimeError("cluster backfill failed")
    finally:
        subprocess.run([str(script), "down"], env=env, capture_output=True)
        shutil.rmtree(base, ignore_errors=True)

    lines = [f"## Cluster mode: backfill of {len(partitions)} partitions ({preset} preset, "
             f"{CHAIN.replace(',', ', ')})", "",
             f"Machine: {os.cpu_count()} cores shared with other users. Local: one run per "
             f"partition in turn, multiprocess executor (max_concurrent = cores). Cluster: "
             f"PostgreSQL + Redis + 2 Celery workers (prefork, concurrency 1) on loopback, two "
             f"partition runs at once. Cluster start-up (not in the figures): "
             f"{cluster_up_s:.1f} s.", "",
             "| mode | wall s | speed-up |", "|---|---:|---:|",
             f"| local multiprocess | {local_s:.1f} | 1.00 |",
             f"| cluster, 2 workers | {cluster_s:.1f} | {local_s / cluster_s:.2f} |", "",
             "Where the time goes (step seconds summed over all runs, from the event logs; "
             "the remainder of the wall time is run start-up, planning and hand-offs):", "",
             "| step | local s | cluster s |", "|---|---:|---:|"]
    for step in sorted(set(local_steps) | set(cluster_steps),
                       key=lambda s: -local_steps.get(s, 0.0)):
        lines.append(f"| {step} | {local_steps.get(step, 0.0):.1f} | "
                     f"{cluster_steps.get(step, 0.0):.1f} |")
    local_total, cluster_total = sum(local_steps.values()), sum(cluster_steps.values())
    lines += [f"| all steps | {local_total:.1f} | {cluster_total:.1f} |",
              f"| wall - steps (local) / wall x 2 workers - steps (cluster idle + overhead) | "
              f"{local_s - local_total:.1f} | {2 * cluster_s - cluster_total:.1f} |"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print(main())
