"""Cluster mode (r3_assets.deployment, deploy/cluster): PostgreSQL + Redis + two Celery workers
(started here on loopback by deploy/cluster/cluster.sh) and an S3 endpoint on loopback (moto).

``r3 materialize`` with the cluster's settings materializes the tiny preset's whole logs chain,
every partition to the metric table, on the workers into S3, and its tables, scores and metric
table equal local mode's (in-process, local folder); a worker killed mid-step fails the run
without a partial partition and a rerun completes."""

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
from r3_assets.deployment import instance_yaml
from r3_assets.planning import OBSERVATION_TAGS
from r3_assets.runtime.backfill import run_backfill, step_workers
from r3_assets.runtime.materialize import materialize
from r3_assets.settings import Settings
from r3_ops.core.categories import PARTITION_KEYS
from r3_ops.core.schemas import TABLE_SCHEMAS
from storage.layout import DataRoot
from storage.parquet import (GRACE_S, committed_partition, partition_files, scan_partitions,
                             sweep_partition)
from support.net import free_port

REPO = Path(__file__).resolve().parents[1]
CLUSTER_SH = REPO / "deploy" / "cluster" / "cluster.sh"
FULL_CHAIN = "*logs/metric_table,*logs/perception_quality"
TABLES = ("point_clouds", "ego_states", "ground_truth", "object_lists", "detection_quality",
          "tracks", "tracking_quality", "features")
RESULTS = ("scores", "metric_table", "perception_quality")
# the killed-worker test: one partition, raw logs to tracks
KILL_CHAIN = "logs/point_clouds,logs/object_lists,logs/tracks"  # raw_logs: observed (R3_RAW)
KILL_PARTITION = [k for k in PARTITION_KEYS if k.endswith("/any/expert")][2]
KILL_TABLES = ("point_clouds", "ego_states", "ground_truth", "object_lists", "tracks")

# .ci/run installs the servers: in CI (CI=true) their absence fails the tests instead; the first
# test of a module pays its fixtures (two whole tiny chains, local and cluster): a longer timeout
pytestmark = [pytest.mark.timeout(2400), pytest.mark.skipif(
    os.environ.get("CI") != "true" and (
        shutil.which("redis-server") is None
        or not list(Path("/usr/lib/postgresql").glob("*/bin/initdb"))),
    reason="needs the Debian packages postgresql and redis-server")]


def _wait_for_port(port: int, timeout_s: float) -> None:
    """Until something accepts connections on 127.0.0.1:``port`` (``OSError`` after timeout_s)."""
    deadline = time.time() + timeout_s
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return
        except OSError:
            if time.time() > deadline:
                raise
            time.sleep(0.1)


def _tables(root: str, partitions: list[str], tables=TABLES) -> dict[str, pl.DataFrame]:
    data = DataRoot(root)
    return {t: scan_partitions(data, "logs", t, partitions, TABLE_SCHEMAS.get(t)).collect()
            for t in tables}


def _results(root: str) -> dict[str, pl.DataFrame]:
    data = DataRoot(root)
    return {name: pl.read_parquet(data.uri_of(data.result_path("logs", f"{name}.parquet")),
                                  storage_options=data.storage_options) for name in RESULTS}


@pytest.fixture(scope="module")
def s3_endpoint():
    """moto's S3 server on loopback with bucket ``r3-data``; the AWS variables that point at it
    (for this process and, through cluster.sh's environment, the workers)."""
    import pyarrow.fs as pafs

    port = free_port()
    server = subprocess.Popen([str(Path(sys.executable).with_name("moto_server")), "-H",
                               "127.0.0.1", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "testing",
           "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}
    previous = {name: os.environ.get(name) for name in env}
    os.environ.update(env)
    try:
        _wait_for_port(port, 60)
        pafs.S3FileSystem(endpoint_override=f"127.0.0.1:{port}", scheme="http",
                          allow_bucket_creation=True).create_dir("r3-data")
        yield {"uri": "s3://r3-data/data", "env": env}
    finally:
        for name, value in previous.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        server.terminate()
        server.wait(timeout=30)


@pytest.fixture(scope="module")
def cluster(s3_endpoint):
    """PostgreSQL, Redis and two Celery workers on loopback, in a temporary state folder (not
    under pytest's private tmp folder: PostgreSQL runs as the ``postgres`` account under root)."""
    state = Path(tempfile.mkdtemp(prefix="r3-cluster-"))
    os.chmod(state, 0o755)
    env = {**os.environ, **s3_endpoint["env"], "R3_CLUSTER_DIR": str(state),
           "R3_PG_PORT": str(free_port()), "R3_REDIS_PORT": str(free_port()),
           "R3_WORKERS": "2", "PYTHON": sys.executable}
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
    """Local mode (SQLite instance, in-process runs, local folder): the reference outputs of
    the whole tiny logs chain."""
    import dagster as dg

    base = tmp_path_factory.mktemp("local")
    home = base / "home"
    home.mkdir()
    shutil.copy(instance_yaml("local"), home / "dagster.yaml")
    settings = Settings(data_root=str(base / "data"), raw_folder=None, preset="tiny", seed=0,
                        release_path=str(release_archive), training="quick")
    lines: list[str] = []
    with dg.DagsterInstance.from_config(str(home)) as instance:
        ok = materialize(build_definitions(settings), instance, selection=FULL_CHAIN,
                         echo=lines.append)
    assert ok, "\n".join(lines)
    root = str(base / "data")
    return {"settings": settings, "root": root, "tables": _tables(root, list(PARTITION_KEYS)),
            "results": _results(root)}


def _cluster_env(cluster, s3_endpoint, local_chain, release_archive) -> dict[str, str]:
    """What a user sets for the cluster (``. .cluster/env``), the data root on S3 and the
    tiny preset; the raw logs are the ones local mode simulated (same MCAP input)."""
    return {**os.environ, **s3_endpoint["env"], **cluster["env"], "R3_DATA": s3_endpoint["uri"],
            "R3_RAW": str(Path(local_chain["root"]) / "raw"), "R3_PRESET": "tiny",
            "R3_SEED": "0", "R3_TRAINING": "quick", "R3_RELEASE": str(release_archive)}


def _r3(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "r3_assets.runtime.cli", *args], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=1500)


@pytest.fixture(scope="module")
def cluster_chain(local_chain, cluster, cluster_instance, s3_endpoint, release_archive):
    """``r3 materialize --select FULL_CHAIN --parallel 2`` in cluster mode, data on S3."""
    before = {r.run_id for r in cluster_instance.get_runs()}
    done = _r3(["materialize", "--select", FULL_CHAIN, "--parallel", "2"],
               _cluster_env(cluster, s3_endpoint, local_chain, release_archive))
    runs = [r for r in cluster_instance.get_runs() if r.run_id not in before
            and r.tags.get("r3/cli") != OBSERVATION_TAGS["r3/cli"]]  # the inputs' observation
    # what a failure shows: the progress and failure lines (stdout), then the end of stderr
    # without the warnings of every worker import
    errors = [line for line in done.stderr.splitlines() if "Warning" not in line
              and not line.startswith(("  ", "Existing:", "New:", "The new callable", "Every task"))]
    return {"done": done, "output": done.stdout + "\n".join(errors)[-3000:], "runs": runs,
            "root": s3_endpoint["uri"]}


def test_r3_materialize_in_cluster_mode_records_every_run_in_postgresql(cluster_chain,
                                                                         cluster_instance):
    import dagster as dg
    from dagster_postgres import PostgresEventLogStorage, PostgresRunStorage

    assert cluster_chain["done"].returncode == 0, cluster_chain["output"][-5000:]
    lines = [line for line in cluster_chain["done"].stdout.splitlines() if line.startswith("[")]
    assert len(lines) == len(PARTITION_KEYS) + 1
    assert all(" ... ok (" in line for line in lines), lines
    assert isinstance(cluster_instance.run_storage, PostgresRunStorage)
    assert isinstance(cluster_instance.event_log_storage, PostgresEventLogStorage)
    runs = cluster_chain["runs"]
    assert sorted(r.tags.get("dagster/partition", "") for r in runs) == \
        sorted(["", *PARTITION_KEYS])
    for run in runs:
        assert run.status == dg.DagsterRunStatus.SUCCESS
        assert run.tags["r3/deployment"] == "cluster"


def test_both_celery_workers_executed_the_steps(cluster_chain, cluster_instance):
    import dagster as dg

    workers: set[str] = set()
    for run in cluster_chain["runs"]:
        per_step = step_workers(cluster_instance, run.run_id)
        started = {r.event_log_entry.step_key for r in cluster_instance.get_records_for_run(
            run.run_id, of_type=dg.DagsterEventType.STEP_START).records}
        assert started and started <= set(per_step), run.run_id  # every step on a worker
        workers |= {w.split("@")[0] for w in per_step.values()}
    assert workers == {"r3-worker-1", "r3-worker-2"}


def test_cluster_outputs_on_s3_equal_the_local_outputs(cluster_chain, local_chain):
    assert cluster_chain["done"].returncode == 0, cluster_chain["output"][-5000:]
    root = DataRoot(cluster_chain["root"])
    assert not root.is_local
    cluster = _tables(cluster_chain["root"], list(PARTITION_KEYS))
    for table, expected in local_chain["tables"].items():
        assert expected.height > 0, table
        assert cluster[table].equals(expected), table
    results = _results(cluster_chain["root"])
    for name, expected in local_chain["results"].items():
        assert expected.height > 0, name
        assert results[name].equals(expected), name


def test_rewriting_a_partition_on_s3_commits_one_new_version(cluster_chain, local_chain, cluster,
                                                             s3_endpoint, release_archive):
    import pyarrow.fs as pafs

    assert cluster_chain["done"].returncode == 0, cluster_chain["output"][-5000:]
    key = PARTITION_KEYS[0]
    root = DataRoot(cluster_chain["root"])
    before = committed_partition(root, "logs", "tracks", key)
    done = _r3(["materialize", "--select", "logs/tracks", "--partition", key],
               _cluster_env(cluster, s3_endpoint, local_chain, release_archive))
    assert done.returncode == 0, done.stdout + done.stderr
    after = committed_partition(root, "logs", "tracks", key)
    assert before is not None and after is not None
    assert before[0] != after[0] and before[1] == after[1]  # a new version of the same files

    def versions() -> set[str]:
        infos = root.filesystem.get_file_info(pafs.FileSelector(
            root.path(".objects", "logs", "tracks"), recursive=True))
        prefix = root.partition_dir("logs", "tracks", key).removeprefix(root.base).strip("/")
        return {i.path.rsplit("/scenario=", 1)[0] for i in infos
                if i.path.endswith(".parquet") and prefix in i.path}

    assert versions() == {before[0], after[0]}  # the old one stays for the grace period
    sweep_partition(root, "logs", "tracks", key, now=time.time() + GRACE_S + 1)
    assert versions() == {after[0]}  # and is dropped after it
    tracks = _tables(cluster_chain["root"], [key], ("tracks",))["tracks"]
    expected = _tables(local_chain["root"], [key], ("tracks",))["tracks"]
    assert tracks.height > 0 and tracks.equals(expected)


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(p) for p in path.read_text().split()] if path.exists() else []


def test_worker_killed_mid_step_fails_the_run_keeps_the_earlier_output_and_a_rerun_completes(
        local_chain, cluster, cluster_instance, tmp_path):
    import dagster as dg

    # a data root (local folder) that already holds good output of every partition
    root = tmp_path / "data"
    shutil.copytree(Path(local_chain["root"]), root, ignore=shutil.ignore_patterns("raw"))
    settings = replace(local_chain["settings"], data_root=str(root),
                       raw_folder=str(Path(local_chain["root"]) / "raw"), deployment="cluster",
                       broker=cluster["env"]["R3_BROKER"])
    data = DataRoot(str(root))
    key = KILL_PARTITION
    committed = committed_partition(data, "logs", "point_clouds", key)
    versions = Path(data.path(".objects", data.hive_path("logs", "point_clouds", key)))
    earlier = set(versions.iterdir())
    every_before = {k: partition_files(data, "logs", t, k) for k in PARTITION_KEYS
                    for t in KILL_TABLES}
    started = time.time()
    with ThreadPoolExecutor(1) as pool:
        future = pool.submit(run_backfill, settings, cluster_instance, KILL_CHAIN, [key], 1,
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
        # ... is killed once point clouds are being written into a new version
        while time.time() < deadline and not future.done():
            if any(any(v.rglob("part-0.parquet")) for v in set(versions.iterdir()) - earlier):
                break
            time.sleep(0.01)
        assert committed_partition(data, "logs", "point_clouds", key) == committed, \
            "the ingest step finished before the kill"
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
    # the killed step left no partial partition: every partition still holds its earlier files
    assert committed_partition(data, "logs", "point_clouds", key) == committed
    assert {k: partition_files(data, "logs", t, k) for k in PARTITION_KEYS
            for t in KILL_TABLES} == every_before
    kept = _tables(str(root), list(PARTITION_KEYS), KILL_TABLES)
    for table in KILL_TABLES:
        assert kept[table].equals(local_chain["tables"][table]), table

    # the worker's pool replaces the killed process; a rerun completes with the same output
    rerun = run_backfill(settings, cluster_instance, KILL_CHAIN, [key], 1, lambda line: None)
    assert rerun[0].success, rerun[0].errors
    assert committed_partition(data, "logs", "point_clouds", key) != committed
    tables = _tables(str(root), list(PARTITION_KEYS), KILL_TABLES)
    for table in KILL_TABLES:
        assert tables[table].equals(local_chain["tables"][table]), table


def _cli_env(tmp_path: Path, broker: str) -> dict[str, str]:
    home = tmp_path / "home"
    home.mkdir(exist_ok=True)
    shutil.copy(instance_yaml("local"), home / "dagster.yaml")
    return {**os.environ, "R3_DEPLOYMENT": "cluster", "R3_BROKER": broker,
            "DAGSTER_HOME": str(home), "R3_DATA": str(tmp_path / "data"), "R3_PRESET": "tiny"}


def test_cluster_mode_without_a_broker_is_a_clear_error(tmp_path):
    broker = f"redis://127.0.0.1:{free_port()}/0"  # nothing listens there
    done = _r3(["materialize", "--select", "raw_logs"], _cli_env(tmp_path, broker))
    assert done.returncode == 1
    assert broker in done.stderr and "unreachable" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr


def test_cluster_mode_without_workers_is_a_clear_error(tmp_path):
    port = free_port()
    redis = subprocess.Popen(["redis-server", "--bind", "127.0.0.1", "--port", str(port),
                              "--save", "", "--appendonly", "no"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for_port(port, 30)
        broker = f"redis://127.0.0.1:{port}/0"
        done = _r3(["materialize", "--select", "raw_logs"], _cli_env(tmp_path, broker))
    finally:
        redis.terminate()
        redis.wait(timeout=30)
    assert done.returncode == 1
    assert "no Celery worker answered" in done.stderr and broker in done.stderr, done.stderr
    assert not (tmp_path / "data" / "raw").exists()  # nothing was run


def test_cluster_servers_refuse_unauthenticated_local_users_and_dagster_is_no_superuser(cluster):
    """Every local user reaches loopback: PostgreSQL (TCP and socket) and Redis refuse a client
    without the password; Dagster's role cannot run programs on the server; the secrets and the
    env file are readable by their owner only."""
    from urllib.parse import urlsplit

    import sqlalchemy

    state, values = cluster["state"], cluster["env"]
    pg = urlsplit(values["R3_POSTGRES_URL"])
    psql = str(sorted(Path("/usr/lib/postgresql").glob("*/bin/psql"))[-1])
    no_password = {k: v for k, v in os.environ.items() if not k.startswith("PG")}
    for host in ("127.0.0.1", str(state / "pg")):
        for user in ("dagster", "postgres"):
            done = subprocess.run([psql, "-w", "-h", host, "-p", str(pg.port), "-U", user,
                                   "-d", "postgres", "-c", "SELECT 1"], env=no_password,
                                  capture_output=True, text=True, timeout=60)
            assert done.returncode != 0 and "no password supplied" in done.stderr, \
                (host, user, done.stdout, done.stderr)
    broker = urlsplit(values["R3_BROKER"])
    assert broker.hostname == "127.0.0.1" and broker.password
    refused = subprocess.run(["redis-cli", "-h", "127.0.0.1", "-p", str(broker.port), "SET",
                              "k", "v"], capture_output=True, text=True, timeout=60)
    assert "NOAUTH" in refused.stdout + refused.stderr
    engine = sqlalchemy.create_engine(values["R3_POSTGRES_URL"])
    try:
        with engine.connect() as connection:
            flags = connection.execute(sqlalchemy.text(
                "SELECT rolsuper, rolcreaterole, rolcreatedb FROM pg_roles "
                "WHERE rolname = current_user")).one()
            owner = connection.execute(sqlalchemy.text(
                "SELECT pg_get_userbyid(datdba) FROM pg_database "
                "WHERE datname = current_database()")).scalar()
    finally:
        engine.dispose()
    assert (pg.username, tuple(flags), owner) == ("dagster", (False, False, False), "dagster")
    for path in [state / "env", *(state / "secrets").iterdir()]:
        assert path.stat().st_mode & 0o777 == 0o600, path
    assert values["R3_POSTGRES_URL"].split(":")[2].split("@")[0] == \
        (state / "secrets" / "pg_dagster").read_text()
