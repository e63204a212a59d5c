"""Runs launched by the daemon or the UI, killed with everything around them (``kill -9`` of
``dagster dev``'s whole process group: webserver, daemon, code server, run workers, step
processes; a crash or power cut). ``dagster dev`` on loopback with the instance of
``deploy/dagster.yaml``; two runs of ``raw_logs`` launched through GraphQL as the UI's Materialize
button does, killed once both hold a slot of pool ``heavy`` (the pool's two). They stay STARTED
holding the slots (no process is left to say otherwise). After a restart, the daemon's run
monitoring asks :class:`~r3_assets.runtime.launcher.LocalRunLauncher`, marks both failed naming
the dead worker, frees their slots, and a third run completes. With Dagster's own
``DefaultRunLauncher`` (no worker health check) both would stay STARTED for ever and the third
would wait for their slots.

(When only a run worker dies, its code server reports the run failed itself.)"""

from __future__ import annotations

import json
import os
import contextlib
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import dagster as dg

from r3_assets.runtime.runs import Worker, run_worker
from r3_ops.core.categories import PARTITION_KEYS
from support.net import free_port

REPO = Path(__file__).resolve().parents[1]
KEY = PARTITION_KEYS[0]
POOL = "heavy"

LAUNCH = """
mutation($params: ExecutionParams!) { launchRun(executionParams: $params) {
  __typename ... on LaunchRunSuccess { run { runId } } ... on PythonError { message }
  ... on InvalidSubsetError { message } ... on RunConfigValidationInvalid { errors { message } }
} }"""


def _graphql(base: str, query: str, variables: dict | None = None) -> dict:
    request = urllib.request.Request(f"{base}/graphql",
                                     json.dumps({"query": query, "variables": variables or {}})
                                     .encode(), {"Content-Type": "application/json"})
    return json.loads(urllib.request.urlopen(request, timeout=30).read())


def _wait(condition, timeout_s: float, what: str, server: subprocess.Popen | None = None) -> None:
    deadline = time.time() + timeout_s
    while not condition():
        assert server is None or server.poll() is None, \
            f"dagster dev ended early while waiting until {what}"
        assert time.time() < deadline, f"timed out waiting until {what}"
        time.sleep(0.2)


def _launch(base: str) -> str:
    repository = _graphql(base, "{ repositoriesOrError { ... on RepositoryConnection { nodes { "
                                "name location { name } } } } }")
    [node] = repository["data"]["repositoriesOrError"]["nodes"]
    params = {"selector": {"repositoryLocationName": node["location"]["name"],
                           "repositoryName": node["name"], "jobName": "__ASSET_JOB",
                           "assetSelection": [{"path": ["raw_logs"]}]},
              "executionMetadata": {"tags": [{"key": "dagster/partition", "value": KEY}]}}
    answer = _graphql(base, LAUNCH, {"params": params})["data"]["launchRun"]
    assert answer["__typename"] == "LaunchRunSuccess", answer
    return answer["run"]["runId"]


@contextlib.contextmanager
def _dagster_dev(home: Path, env: dict[str, str]):
    """``dagster dev`` (webserver and daemon) on a free loopback port; yields (base URL,
    process). Ends it with SIGTERM unless the caller killed it."""
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    server = subprocess.Popen([str(Path(sys.executable).with_name("dagster")), "dev", "-h",
                               "127.0.0.1", "-p", str(port), "-w", "workspace.yaml"], cwd=REPO,
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)

    def answers() -> bool:
        try:
            return bool(_graphql(base, "{ assetNodes { id } }")["data"]["assetNodes"])
        except (OSError, KeyError, TypeError):
            return False

    try:
        _wait(answers, 240, "the webserver answers", server)
        yield base, server
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()


def test_daemon_fails_runs_whose_processes_all_died_frees_their_slots_and_a_third_completes(
        tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    yaml = (REPO / "deploy" / "dagster.yaml").read_text()
    # the daemon's loops every second and slots freed a second after a run's end (deploy: 120 s
    # loop, 60 s), so the test does not wait minutes; the mechanism is the same
    yaml = yaml.replace("  free_slots_after_run_end_seconds: 60",
                        "  free_slots_after_run_end_seconds: 1\n  poll_interval_seconds: 1")
    assert "poll_interval_seconds: 1" in yaml
    (home / "dagster.yaml").write_text(yaml)
    env = {**os.environ, "DAGSTER_HOME": str(home), "R3_DATA": str(tmp_path / "data"),
           "R3_PRESET": "tiny", "R3_TRAINING": "quick", "R3_DEPLOYMENT": "local",
           "PYTHONPATH": str(REPO)}
    dg.DagsterInstance.from_config(str(home)).dispose()  # storage created before the servers
    with dg.DagsterInstance.from_config(str(home)) as instance:
        storage = instance.event_log_storage

        def holders() -> set[str]:
            if POOL not in storage.get_concurrency_keys():
                return set()
            return set(storage.get_concurrency_info(POOL).active_run_ids)

        with _dagster_dev(home, env) as (base, server):
            victims = [_launch(base), _launch(base)]
            _wait(lambda: holders() == set(victims), 400, "both runs hold a heavy slot", server)
            workers = [run_worker(instance, instance.get_run_by_id(r)) for r in victims]
            assert all(w is not None and w.alive() for w in workers), workers
            os.killpg(server.pid, signal.SIGKILL)  # the crash
            server.wait()
            _wait(lambda: not any(w.alive() for w in workers), 30, "the workers are gone")
        assert {instance.get_run_by_id(r).status for r in victims} == {dg.DagsterRunStatus.STARTED}
        assert holders() == set(victims)

        with _dagster_dev(home, env) as (base, server):
            def failed() -> bool:
                return all(instance.get_run_by_id(r).status == dg.DagsterRunStatus.FAILURE
                           for r in victims)

            _wait(failed, 120, "the daemon marks both killed runs failed", server)
            for run_id in victims:
                said = [e.message for e in instance.all_logs(run_id)]  # run monitoring's word
                assert any("Detected run worker status FAILED" in m and "is gone" in m
                           for m in said), said[-5:]
            _wait(lambda: not holders(), 60, "their slots are freed", server)
            survivor = _launch(base)
            _wait(lambda: instance.get_run_by_id(survivor).is_finished, 600,
                  "the third run finishes", server)
            assert instance.get_run_by_id(survivor).status == dg.DagsterRunStatus.SUCCESS
            assert not holders()


def test_a_worker_counts_as_gone_when_killed_unreaped_or_its_pid_reused():
    process = subprocess.Popen(["sleep", "60"])
    try:
        started = time.time()
        assert Worker(process.pid, socket.gethostname(), started_by=started).alive()
        # a pid that a later process took is not the run's worker
        assert not Worker(process.pid, socket.gethostname(), started_by=started - 60).alive()
        process.kill()
        _wait(lambda: not Worker(process.pid, socket.gethostname()).alive(), 10,
              "the killed process counts as gone while still a zombie (not yet reaped)")
        assert process.poll() is not None  # reaped only now, after the check
    finally:
        process.kill()
        process.wait()
