"""``r3 materialize`` killed or interrupted (r3_assets.runtime.runs): two processes killed with
SIGKILL while each holds a slot of pool ``heavy`` (both of the pool's two) leave their runs
STARTED and the slots taken; the next ``r3 materialize`` marks those runs failed, frees the slots
and completes. Ctrl-C of a run waiting for a slot ends it at once: exit code 130, one line, the
run canceled, nothing left waiting in the pool."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import dagster as dg
import pytest

from r3_ops.core.categories import PARTITION_KEYS

REPO = Path(__file__).resolve().parents[1]
KEY = PARTITION_KEYS[0]
POOL = "heavy"  # raw_logs' pool (r3_assets/assets/raw_logs.py); deploy/dagster.yaml: limit 2


@pytest.fixture()
def env(tmp_path) -> dict[str, str]:
    """A user's environment: tiny preset, data root and DAGSTER_HOME (deploy/dagster.yaml) in
    tmp."""
    home = tmp_path / "home"
    home.mkdir()
    shutil.copy(REPO / "deploy" / "dagster.yaml", home / "dagster.yaml")
    return {**os.environ, "DAGSTER_HOME": str(home), "R3_DATA": str(tmp_path / "data"),
            "R3_PRESET": "tiny", "R3_TRAINING": "quick", "R3_DEPLOYMENT": "local",
            "PYTHONPATH": str(REPO)}


def _start(env: dict[str, str], session: bool = False) -> subprocess.Popen:
    """``r3 materialize`` of raw_logs for one partition; with ``session``, in a session of its own
    (the CLI, the executor's fork server and the step process in one process group)."""
    return subprocess.Popen([sys.executable, "-m", "r3_assets.runtime.cli", "materialize",
                             "--select", "raw_logs", "--partition", KEY], env=env, cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=session)


def _wait(condition, timeout_s: float, what: str, processes=()) -> None:
    deadline = time.time() + timeout_s
    while not condition():
        for process in processes:
            assert process.poll() is None, f"{what}: r3 ended early: {process.communicate()}"
        assert time.time() < deadline, f"timed out waiting until {what}"
        time.sleep(0.05)


def _slot_holders(instance: dg.DagsterInstance) -> set[str]:
    """The ``r3/pid`` tags of the runs holding a heavy slot."""
    storage = instance.event_log_storage
    if POOL not in storage.get_concurrency_keys():
        return set()
    return {instance.get_run_by_id(r).tags.get("r3/pid", "")
            for r in storage.get_concurrency_info(POOL).active_run_ids}


def test_two_killed_runs_holding_the_pool_are_reaped_and_a_third_run_completes(env):
    with dg.DagsterInstance.from_config(env["DAGSTER_HOME"]) as instance:
        storage = instance.event_log_storage
        # One at a time: once a victim holds a slot its whole process group is stopped (SIGSTOP:
        # alive, so the next victim's start does not reap it; its step cannot finish and free
        # the slot), then the next starts; both groups are killed at the end. The victims
        # simulate the small preset, whose step holds its slot for many seconds, so a victim
        # cannot finish between two polls (two tiny victims started together: one finished
        # before it was seen holding a slot, on a loaded machine).
        victims = []
        try:
            for _ in range(2):
                victim = _start({**env, "R3_PRESET": "small"}, session=True)
                victims.append(victim)
                _wait(lambda: str(victim.pid) in _slot_holders(instance), 400,
                      f"r3 (pid {victim.pid}) holds a heavy slot", [victim])
                os.killpg(victim.pid, signal.SIGSTOP)
        finally:
            for victim in victims:
                with contextlib.suppress(ProcessLookupError):  # the group has ended already
                    os.killpg(victim.pid, signal.SIGKILL)
                victim.communicate()
        killed = storage.get_concurrency_info(POOL).active_run_ids
        assert len(killed) == 2
        assert {instance.get_run_by_id(r).status for r in killed} == {dg.DagsterRunStatus.STARTED}
        assert {instance.get_run_by_id(r).tags["r3/pid"] for r in killed} == \
            {str(v.pid) for v in victims}

        third = subprocess.run([sys.executable, "-m", "r3_assets.runtime.cli", "materialize",
                                "--select", "raw_logs", "--partition", KEY], env=env, cwd=REPO,
                               capture_output=True, text=True, timeout=600)
        assert third.returncode == 0, third.stdout + third.stderr
        for run_id in killed:
            assert f"run {run_id}: its process is gone; marked failed, its pool slots freed" \
                in third.stdout
            assert instance.get_run_by_id(run_id).status == dg.DagsterRunStatus.FAILURE
        assert third.stdout.splitlines()[-1].startswith(f"[1/1] {KEY}: raw_logs ... ok")
        info = storage.get_concurrency_info(POOL)
        assert (info.active_slot_count, info.pending_step_count) == (0, 0)


def test_ctrl_c_while_waiting_for_a_slot_cancels_the_run_and_exits_130(env):
    with dg.DagsterInstance.from_config(env["DAGSTER_HOME"]) as instance:
        storage = instance.event_log_storage
        storage.initialize_concurrency_limit_to_default(POOL)
        # another (live) user holds both slots: the run waits, as after the user's two kills
        for step in ("a", "b"):
            storage.claim_concurrency_slot(POOL, "held-by-another-user", step)
        waiting = _start(env)
        try:
            _wait(lambda: storage.get_concurrency_info(POOL).pending_step_count == 1, 240,
                  "the run waits for a heavy slot", [waiting])
            run_id = next(iter(storage.get_concurrency_info(POOL).pending_run_ids))
            waiting.send_signal(signal.SIGINT)
            out, err = waiting.communicate(timeout=60)
        finally:
            if waiting.poll() is None:
                waiting.kill()
        assert waiting.returncode == 130, out + err
        assert err.strip().splitlines()[-1] == \
            "interrupted: 1 run(s) marked canceled, their pool slots freed"
        assert "Traceback" not in err
        assert instance.get_run_by_id(run_id).status == dg.DagsterRunStatus.CANCELED
        info = storage.get_concurrency_info(POOL)
        assert info.pending_step_count == 0
        assert info.active_run_ids == {"held-by-another-user"}


def _log_tails(home: str) -> list[str]:
    """Command lines of live processes tailing a compute log under ``home``."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        with contextlib.suppress(OSError):
            command = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            if command.startswith("tail ") and home in command:
                found.append(command)
    return found


def test_r3_started_with_sigint_ignored_leaves_no_compute_log_tail_behind(env, tmp_path,
                                                                         release_archive):
    """A background job of a non-interactive shell starts with SIGINT ignored; Dagster would
    pass that on to SIGTERM and to its compute-log tails, which then outlive the run
    (r3_assets/runtime/signals.py). The command restores the handlers first."""
    output = tmp_path / "r3.log"  # a file, as for nohup: a pipe's reader going away would end
    with output.open("w") as log:  # the tails by SIGPIPE and hide them
        # --stale and two steps, as in the run where the tails were seen left behind
        done = subprocess.run([sys.executable, "-m", "r3_assets.runtime.cli", "materialize",
                               "--select", "+release/features", "--partition",
                               "unknown/any/expert", "--stale"],
                              env={**env, "R3_RELEASE": str(release_archive)}, cwd=REPO,
                              stdout=log, stderr=subprocess.STDOUT, timeout=900,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    assert done.returncode == 0, output.read_text()
    time.sleep(1.5)  # the orphan watchers look once a second
    assert _log_tails(env["DAGSTER_HOME"]) == []
