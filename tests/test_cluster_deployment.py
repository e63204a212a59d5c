"""Cluster mode (r3_assets.deployment, deploy/cluster): the tiny preset's logs chain up to tracks
on PostgreSQL + Redis + two Celery workers (started here on loopback by deploy/cluster/cluster.sh)
equals local mode's output; a worker killed mid-step fails the run without a partial partition and
a rerun completes; an S3 endpoint on loopback (moto) holds the same tables as a local folder."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import polars as pl
import pytest

from r3_assets.definitions import build_definitions
from r3_assets.deployment import instance_yaml, run_backfill, step_workers
from r3_assets.materialize import materialize
from r3_assets.settings import Settings
from r3_ops.categories import PARTITION_KEYS
from r3_ops.schemas import TABLE_SCHEMAS
from storage.layout import DataRoot
from storage.parquet import partition_files, scan_partitions

REPO = Path(__file__).resolve().parents[1]
CLUSTER_SH = REPO / "deploy" / "cluster" / "cluster.sh"
# two small partitions of the tiny preset; the chain from the raw logs to tracks
PARTITIONS = [k for k in PARTITION_KEYS if k.endswith("/any/expert")][1:3]
CHAIN = "raw_logs,logs/point_clouds,logs/object_lists,logs/tracks"
TABLES = ("point_clouds", "ego_states", "ground_truth", "object_lists", "tracks")

pytestmark = pytest.mark.skipif(shutil.which("redis-server") is None
                                or not list(Path("/usr/lib/postgresql").glob("*/bin/initdb")),
                                reason="needs the Debian packages postgresql and redis-server")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _tables(root: str, partitions: list[str]) -> dict[str, pl.DataFrame]:
    data = DataRoot(root)
    return {t: scan_partitions(data, "logs", t, partitions, TABLE_SCHEMAS[t]).collect()
            for t in TABLES}


@pytest.fixture(scope="module")
def cluster():
    """PostgreSQL, Redis and two Celery workers on loopback, in a temporary state folder (not
    under pytest's private tmp folder: PostgreSQL runs as the ``postgres`` account under root)."""
    state = Path(tempfile.mkdtemp(prefix="r3-cluster-"))
    os.chmod(state, 0o755)
    env = {**os.environ, "R3_CLUSTER_DIR": str(state), "R3_PG_PORT": str(_free_port()),
           "R3_REDIS_PORT": str(_free_port()), "R3_WORKERS": "2", "PYTHON": sys.executable}
    up = subprocess.run([str(CLUSTER_SH), "up"], env=env, capture_output=True, text=True,
                        timeout=300)
    try:
        assert up.returncode == 0, up.stdout + up.stderr
        values = dict(line.removeprefix("export ").split("=", 1)
                      for line in (state / "env").read_text().splitlines())
        yield {"state": state, "env": values, "shell_env": env}
    finally:
        subprocess.run([str(CLUSTER_SH), "down"], env=env, capture_output=True, timeout=120)
        shutil.rmtree(state, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster_instance(cluster):
    import dagster as dg

    previous = os.environ.get("R3_POSTGRES_URL")
    os.environ["R3_POSTGRES_URL"] = cluster["env"]["R3_POSTGRES_URL"]
    try:
        with dg.DagsterInstance.from_config(cluster["env"]["DAGSTER_HOME"]) as instance:
            yield instance
    finally:
        if previous is None:
            os.environ.pop("R3_POSTGRES_URL", None)
        else:
            os.environ["R3_POSTGRES_URL"] = previous


@pytest.fixture(scope="module")
def local_chain(tmp_path_factory, release_archive):
    """Local mode (SQLite instance, multiprocess executor): the reference outputs."""
    import dagster as dg

    base = tmp_path_factory.mktemp("local")
    home = base / "home"
    home.mkdir()
    shutil.copy(instance_yaml("local"), home / "dagster.yaml")
    settings = Settings(data_root=str(base / "data"), raw_folder=None, preset="tiny", seed=0,
                        release_path=str(release_archive), training="quick")
    lines: list[str] = []
    with dg.DagsterInstance.from_config(str(home)) as instance:
        ok = materialize(build_definitions(settings), instance, selection=CHAIN,
                         partitions=PARTITIONS, echo=lines.append)
    assert ok, "\n".join(lines)
    return {"settings": settings, "root": str(base / "data"),
            "tables": _tables(str(base / "data"), PARTITIONS)}


def _cluster_settings(local_chain, cluster, root: Path) -> Settings:
    # the cluster observes the raw logs the local run simulated (same MCAP input, no re-simulation)
    return replace(local_chain["settings"], data_root=str(root),
                   raw_folder=str(Path(local_chain["root"]) / "raw"), deployment="cluster",
                   broker=cluster["env"]["R3_BROKER"])


@pytest.fixture(scope="module")
def cluster_chain(local_chain, cluster, cluster_instance, tmp_path_factory):
    root = tmp_path_factory.mktemp("cluster_data") / "data"
    settings = _cluster_settings(local_chain, cluster, root)
    lines: list[str] = []
    outcomes = run_backfill(settings, cluster_instance, CHAIN, PARTITIONS, parallel=2,
                            echo=lines.append)
    return {"outcomes": outcomes, "lines": lines, "root": str(root), "settings": settings}


def test_cluster_runs_are_recorded_in_postgresql(cluster_chain, cluster_instance):
    from dagster_postgres import PostgresEventLogStorage, PostgresRunStorage

    outcomes = cluster_chain["outcomes"]
    assert [o.partition_key for o in outcomes] == PARTITIONS
    assert all(o.success for o in outcomes), "\n".join(cluster_chain["lines"])
    assert isinstance(cluster_instance.run_storage, PostgresRunStorage)
    assert isinstance(cluster_instance.event_log_storage, PostgresEventLogStorage)
    import dagster as dg

    for outcome in outcomes:
        run = cluster_instance.get_run_by_id(outcome.run_id)
        assert run.status == dg.DagsterRunStatus.SUCCESS
        assert run.tags["dagster/partition"] == outcome.partition_key
        assert run.tags["r3/deployment"] == "cluster"


def test_both_celery_workers_executed_steps(cluster_chain, cluster_instance):
    workers: dict[str, str] = {}
    for outcome in cluster_chain["outcomes"]:
        per_step = step_workers(cluster_instance, outcome.run_id)
        assert {"raw_logs", "logs_ingest", "logs__object_lists", "logs__tracks"} <= set(per_step)
        workers.update({f"{outcome.partition_key}:{k}": v for k, v in per_step.items()})
    assert {w.split("@")[0] for w in workers.values()} == {"r3-worker-1", "r3-worker-2"}


def test_cluster_outputs_equal_local_outputs(cluster_chain, local_chain):
    assert all(o.success for o in cluster_chain["outcomes"])
    cluster = _tables(cluster_chain["root"], PARTITIONS)
    for table, expected in local_chain["tables"].items():
        assert expected.height > 0, table
        assert cluster[table].equals(expected), table


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(p) for p in path.read_text().split()] if path.exists() else []


def test_worker_killed_mid_step_fails_the_run_without_partial_output_and_a_rerun_completes(
        local_chain, cluster, cluster_instance, tmp_path):
    import dagster as dg

    root = tmp_path / "data"
    settings = _cluster_settings(local_chain, cluster, root)
    key = PARTITIONS[-1]  # the larger of the two (more points to write)
    target = Path(DataRoot(str(root)).partition_dir("logs", "point_clouds", key))
    started = time.time()
    with ThreadPoolExecutor(1) as pool:
        future = pool.submit(run_backfill, settings, cluster_instance, CHAIN, [key], 1,
                             lambda line: None)
        victim = None
        deadline = time.time() + 240
        # the worker that took the ingest step (its engine event precedes the step) ...
        while victim is None and time.time() < deadline and not future.done():
            runs = [r for r in cluster_instance.get_runs(limit=3)
                    if r.tags.get("dagster/partition") == key
                    and cluster_instance.get_run_record_by_id(r.run_id)
                    .create_timestamp.timestamp() >= started - 1]
            worker = step_workers(cluster_instance, runs[0].run_id).get("logs_ingest") \
                if runs else None
            if worker is not None:
                victim = int(worker.split("@")[0].rsplit("-", 1)[1])
            time.sleep(0.05)
        assert victim is not None, "no worker took the ingest step"
        # ... is killed once point clouds are being written into staging
        staging = root / ".staging"
        while time.time() < deadline and not future.done():
            if staging.exists() and any(staging.rglob("part-0.parquet")):
                break
            time.sleep(0.01)
        assert not target.exists(), "the ingest step finished before the kill"
        parent = int((cluster["state"] / f"worker-{victim}.pid").read_text())
        children = _children(parent)  # the prefork pool process executing the step
        assert children, "the worker has no pool process"
        for child in children:
            os.kill(child, signal.SIGKILL)
        outcomes = future.result(timeout=300)
    assert len(outcomes) == 1 and not outcomes[0].success
    run = cluster_instance.get_run_by_id(outcomes[0].run_id)
    assert run.status == dg.DagsterRunStatus.FAILURE
    failures = cluster_instance.get_records_for_run(
        run.run_id, of_type=dg.DagsterEventType.RUN_FAILURE).records
    error = failures[0].event_log_entry.dagster_event.event_specific_data.error
    assert "logs_ingest" in error.to_string() and "WorkerLost" in error.to_string()
    assert not target.exists(), "a killed step left a partial partition"
    assert partition_files(DataRoot(str(root)), "logs", "point_clouds", key) is None

    # the worker's pool replaces the killed process; a rerun completes with the local output
    rerun = run_backfill(settings, cluster_instance, CHAIN, [key], 1, lambda line: None)
    assert rerun[0].success
    tables = _tables(str(root), [key])
    for table in TABLES:
        expected = local_chain["tables"][table].filter(pl.col("scenario").is_in(
            tables[table]["scenario"].unique().implode()))
        assert tables[table].height > 0 and tables[table].equals(expected), table


@pytest.fixture()
def s3_endpoint(monkeypatch):
    """moto's S3 server on loopback with bucket ``r3-data``, the AWS variables pointing at it."""
    import pyarrow.fs as pafs

    port = _free_port()
    server = subprocess.Popen([str(Path(sys.executable).with_name("moto_server")), "-H",
                               "127.0.0.1", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for name, value in {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}",
                            "AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                            "AWS_DEFAULT_REGION": "us-east-1"}.items():
            monkeypatch.setenv(name, value)
        deadline = time.time() + 60
        while True:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    break
            except OSError:
                if time.time() > deadline:
                    raise
                time.sleep(0.2)
        pafs.S3FileSystem(endpoint_override=f"127.0.0.1:{port}", scheme="http",
                          allow_bucket_creation=True).create_dir("r3-data")
        yield "s3://r3-data/data"
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_chain_on_s3_equals_the_local_folder(local_chain, s3_endpoint, tmp_path):
    import dagster as dg

    home = tmp_path / "home"
    home.mkdir()
    shutil.copy(instance_yaml("local"), home / "dagster.yaml")
    key = PARTITIONS[0]
    settings = replace(local_chain["settings"], data_root=s3_endpoint,
                       raw_folder=str(Path(local_chain["root"]) / "raw"))
    lines: list[str] = []
    with dg.DagsterInstance.from_config(str(home)) as instance:
        ok = materialize(build_definitions(settings), instance, selection=CHAIN,
                         partitions=[key], echo=lines.append)
        assert ok, "\n".join(lines)
        # rewriting a partition commits a new version and drops the old one
        ok = materialize(build_definitions(settings), instance, selection="logs/tracks",
                         partitions=[key], echo=lines.append)
        assert ok, "\n".join(lines)
    root = DataRoot(s3_endpoint)
    import pyarrow.fs as pafs

    versions = root.filesystem.get_file_info(pafs.FileSelector(
        root.path(".objects", "logs", "tracks"), recursive=True))
    assert len({i.path.rsplit("/scenario=", 1)[0] for i in versions
                if i.path.endswith(".parquet")}) == 1
    tables = _tables(s3_endpoint, [key])
    for table in TABLES:
        expected = local_chain["tables"][table].filter(pl.col("scenario").is_in(
            tables[table]["scenario"].unique().implode()))
        assert tables[table].height > 0 and tables[table].equals(expected), table
