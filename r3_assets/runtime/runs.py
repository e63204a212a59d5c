"""Runs this machine started and their ends: who owns a run, runs whose process is gone, the
root cause of a failed run.

Every run ``r3 materialize`` launches carries :func:`owner_tags` (host, pid and start time of the
process executing it, pid of the ``r3`` command); a run the daemon or the UI launches through
:class:`~r3_assets.runtime.launcher.LocalRunLauncher` carries its host, and its worker's pid is
the one Dagster's engine event "Started process for run (pid: N)" records. A run whose process
died without a word (``kill -9``, a power cut) stays STARTED for ever in Dagster's storage and
keeps its concurrency slots (pool ``heavy``), so every later run waits for them. Two ways end
such runs: :func:`reap_orphaned_runs` (called by ``r3 materialize`` on start) marks them failed
and frees their slots; the daemon's run monitoring (``run_monitoring`` in
``deploy/*dagster.yaml``) asks the launcher (:func:`worker_gone`, the same test) and frees the
slots after ``free_slots_after_run_end_seconds``.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import socket
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import dagster as dg
from dagster._utils.error import SerializableErrorInfo

HOST_TAG = "r3/host"
PID_TAG = "r3/pid"
PID_START_TAG = "r3/pid_start"
CLI_PID_TAG = "r3/cli_pid"

UNFINISHED = [dg.DagsterRunStatus.NOT_STARTED, dg.DagsterRunStatus.STARTING,
              dg.DagsterRunStatus.STARTED, dg.DagsterRunStatus.CANCELING]
"""Statuses of a run whose process should still be alive (Dagster's in-progress statuses
without QUEUED: a queued run has no process yet)."""


def _stat(pid: int) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after ``pid (comm)`` (field 3 on, see proc(5));
    ``[]`` when the process does not exist, ``None`` without ``/proc``."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return [] if os.path.isdir("/proc/self") else None
    except OSError:
        return None


def _start_ticks(pid: int) -> str:
    """The start time of process ``pid`` in clock ticks since boot (field 22 of
    ``/proc/<pid>/stat``), so a reused pid is not taken for the run's process; ``""`` without
    ``/proc`` or when the process does not exist."""
    fields = _stat(pid)
    return fields[19] if fields else ""


def _started_at(ticks: str) -> float:
    """Seconds since the epoch of a process start given in clock ticks since boot."""
    with open("/proc/stat") as stat:
        boot = next(float(line.split()[1]) for line in stat if line.startswith("btime "))
    return boot + int(ticks) / os.sysconf("SC_CLK_TCK")


def owner_tags(cli_pid: int | None = None) -> dict[str, str]:
    """Tags naming the process that executes a run (this one) and the ``r3`` command that
    launched it (``cli_pid``, default this process)."""
    pid = os.getpid()
    return {HOST_TAG: socket.gethostname(), PID_TAG: str(pid), PID_START_TAG: _start_ticks(pid),
            CLI_PID_TAG: str(cli_pid or pid)}


def _alive(pid: int, start_ticks: str = "", started_by: float | None = None) -> bool:
    """Whether process ``pid`` still runs: it exists, is no zombie and is the same process
    (its start time equals ``start_ticks``, or it started no later than ``started_by``, seconds
    since the epoch, with a second of clock granularity)."""
    fields = _stat(pid)
    if fields is None:  # no /proc: existence is all one can tell
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            pass  # exists, another user's
        return True
    if not fields or fields[0] in ("Z", "X"):  # gone, or a zombie its parent did not reap
        return False
    if start_ticks:
        return fields[19] == start_ticks
    return started_by is None or _started_at(fields[19]) <= started_by + 1.0


@dataclass(frozen=True)
class Worker:
    """The process executing a run: ``pid`` on ``host``, identified by its start time
    (``start_ticks`` from the run's tags, or started no later than ``started_by``)."""

    pid: int
    host: str
    start_ticks: str = ""
    started_by: float | None = None

    def alive(self) -> bool:
        """Whether it still runs (only answerable on its own host)."""
        return _alive(self.pid, self.start_ticks, self.started_by)


STARTED_PROCESS = "Started process for run"
"""How Dagster's engine event naming a run worker's pid begins (``dagster._grpc.impl``)."""


def run_worker(instance: dg.DagsterInstance, run: dg.DagsterRun) -> Worker | None:
    """The process executing ``run``: from its ``r3/pid`` tags (``r3 materialize``), else from
    Dagster's "Started process for run (pid: N)" engine event (a run launched by the daemon or
    the UI, on the ``r3/host`` its launcher tagged); ``None`` when neither is recorded yet."""
    host = run.tags.get(HOST_TAG)
    if not host:
        return None
    pid = run.tags.get(PID_TAG, "")
    if pid.isdigit():
        return Worker(int(pid), host, run.tags.get(PID_START_TAG, ""))
    events = instance.all_logs(run.run_id, of_type=dg.DagsterEventType.ENGINE_EVENT)
    for entry in reversed(events):
        event = entry.dagster_event
        metadata = event.engine_event_data.metadata or {}
        if (event.message or "").startswith(STARTED_PROCESS) and "pid" in metadata:
            return Worker(int(metadata["pid"].value), host, started_by=entry.timestamp)
    return None


def worker_gone(instance: dg.DagsterInstance, run: dg.DagsterRun) -> Worker | None:
    """The worker of ``run`` when it ran on this host and is gone; ``None`` when it still runs,
    ran elsewhere or is not recorded yet."""
    worker = run_worker(instance, run)
    if worker is None or worker.host != socket.gethostname() or worker.alive():
        return None
    return worker


def _unfinished_runs_of_this_host(instance: dg.DagsterInstance) -> list[dg.DagsterRun]:
    return list(instance.get_runs(filters=dg.RunsFilter(
        statuses=UNFINISHED, tags={HOST_TAG: socket.gethostname()})))


def _end(instance: dg.DagsterInstance, run: dg.DagsterRun, message: str, canceled: bool) -> None:
    if canceled:
        instance.report_run_canceled(run, message=message)
    else:
        instance.report_run_failed(run, message=message)
    instance.event_log_storage.free_concurrency_slots_for_run(run.run_id)


def free_slots_of_finished_runs(instance: dg.DagsterInstance) -> list[str]:
    """Free the concurrency slots still held (or waited for) by runs that have finished; the ids
    of those runs. (Dagster's daemon does the same after ``free_slots_after_run_end_seconds``.)"""
    storage = instance.event_log_storage
    if not storage.supports_global_concurrency_limits:
        return []
    holders = storage.get_concurrency_run_ids()
    if not holders:
        return []
    finished = [r.run_id for r in instance.get_runs(filters=dg.RunsFilter(
        run_ids=sorted(holders), statuses=[s for s in dg.DagsterRunStatus
                                           if s not in UNFINISHED
                                           and s != dg.DagsterRunStatus.QUEUED]))]
    for run_id in finished:
        storage.free_concurrency_slots_for_run(run_id)
    return finished


def reap_orphaned_runs(instance: dg.DagsterInstance) -> list[str]:
    """Mark failed every unfinished run of this host whose process is gone (:func:`worker_gone`:
    ``r3 materialize``'s runs and the daemon's alike), free the slots of those and of every
    finished run; the ids of the runs marked failed."""
    reaped = []
    for run in _unfinished_runs_of_this_host(instance):
        worker = worker_gone(instance, run)
        if worker is None:
            continue
        _end(instance, run, f"The process executing this run (pid {worker.pid} on "
             f"{worker.host}) is gone; marked failed by r3 materialize.", canceled=False)
        reaped.append(run.run_id)
    free_slots_of_finished_runs(instance)
    return reaped


def cancel_runs_of(instance: dg.DagsterInstance, cli_pid: int) -> list[str]:
    """Mark canceled every unfinished run the ``r3`` command ``cli_pid`` launched on this host
    (after Ctrl-C) and free their slots; their ids."""
    canceled = []
    for run in _unfinished_runs_of_this_host(instance):
        if run.tags.get(CLI_PID_TAG) == str(cli_pid):
            _end(instance, run, "Interrupted (Ctrl-C) in r3 materialize.", canceled=True)
            canceled.append(run.run_id)
    return canceled


def root_cause(error: SerializableErrorInfo | None) -> str:
    """The message of the exception that made a step fail, on one line: Dagster wraps the
    user's exception in ``DagsterExecutionStepExecutionError`` (and other ``Dagster*Error``
    wrappers); the ``cause`` chain leads past them to it. The walk stops at the first exception
    that is not Dagster's own: its message names the file, topic or frame (the project's rule),
    where its own cause is often a library's bare error raised ``from``."""
    if error is None:
        return "failed (no error recorded)"
    while error.cause is not None and (error.cls_name or "").startswith("Dagster"):
        error = error.cause
    text = ""
    for line in (line.strip() for line in error.message.splitlines()):
        if line:
            text += (" " if text.endswith(":") else "; " if text else "") + line
    return text or error.cls_name or "failed"


def failure_lines(events: Iterable[dg.DagsterEvent]) -> list[str]:
    """``<step>: <root cause>`` for every failed step among a run's events, and
    ``check <asset>:<check> failed (ERROR)`` for every failed ERROR check that did not fail its
    step (a check that is not blocking, e.g. a plain ``@asset_check``): the run counts as failed
    for ``r3 materialize`` either way."""
    lines = []
    for event in events:
        if event.is_step_failure:
            lines.append(f"{event.step_key}: {root_cause(event.step_failure_data.error)}")
        elif event.event_type == dg.DagsterEventType.ASSET_CHECK_EVALUATION:
            check = event.event_specific_data
            if not check.passed and check.severity == dg.AssetCheckSeverity.ERROR \
                    and not check.blocking:
                lines.append(f"check {check.asset_key.to_user_string()}:{check.check_name} "
                             f"failed (ERROR)")
    return lines


def warning_lines(events: Iterable[dg.DagsterEvent]) -> list[str]:
    """``check <asset>:<check> warned`` for every failed WARN check among a run's events (the
    run still succeeds)."""
    return [f"check {check.asset_key.to_user_string()}:{check.check_name} warned"
            for check in (e.event_specific_data for e in events
                          if e.event_type == dg.DagsterEventType.ASSET_CHECK_EVALUATION)
            if not check.passed and check.severity == dg.AssetCheckSeverity.WARN]


@dataclass(frozen=True)
class RunOutcome:
    """One run of a plan: its partition and assets, and the failed steps' root causes; a run
    not started because a run it reads from failed has ``needed`` (those runs' partitions)."""

    partition_key: str | None
    asset_keys: tuple[str, ...]
    run_id: str
    success: bool
    seconds: float
    errors: tuple[str, ...] = ()
    needed: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()


def _name(partition_key: str | None) -> str:
    return partition_key or "(all partitions)"


def skipped(step, needed: Sequence) -> RunOutcome:
    """The outcome of ``step`` (a :class:`~r3_assets.planning.Step`) not run because the runs
    ``needed`` failed."""
    return RunOutcome(step.partition_key, tuple(k.to_user_string() for k in step.asset_keys),
                      "", False, 0.0, needed=tuple(_name(n.partition_key) for n in needed))


def outcome_line(number: int, total: int, outcome: RunOutcome) -> str:
    """``[3/14] fmtc/any/expert: raw_logs, logs/point_clouds ... ok (12.3 s)`` (or FAILED, or
    SKIPPED with the failed runs it needs)."""
    head = f"[{number}/{total}] {_name(outcome.partition_key)}: {', '.join(outcome.asset_keys)}"
    if outcome.needed:
        return f"{head} ... SKIPPED (needs {len(outcome.needed)} failed run(s))"
    warned = f", {len(outcome.warnings)} check(s) warned" if outcome.warnings else ""
    return f"{head} ... {'ok' if outcome.success else 'FAILED'} ({outcome.seconds:.1f} s{warned})"


def summary_lines(outcomes: Sequence[RunOutcome]) -> list[str]:
    """What a plan's end prints: the checks that warned, the skipped runs, then one line per
    failed run with the root cause of each failed step (last, where a terminal shows it)."""
    failed = [o for o in outcomes if not o.success and not o.needed]
    lines = [f"{_name(o.partition_key)}: {warning}" for o in outcomes for warning in o.warnings]
    lines += [f"skipped {_name(o.partition_key)}: it reads from failed "
              f"{', '.join(o.needed)}" for o in outcomes if o.needed]
    if failed:
        lines.append(f"{len(failed)} of {len(outcomes)} runs FAILED:")
        lines += [f"  {_name(o.partition_key)}: {' | '.join(o.errors) or 'failed'}"
                  for o in failed]
    return lines


def stop_run_processes(pool: ProcessPoolExecutor, grace_s: float) -> None:
    """After Ctrl-C: interrupt this process's run processes (SIGINT; each ends its run), kill
    those still there after ``grace_s`` seconds, drop the queued runs of ``pool``."""
    children = multiprocessing.active_children()
    for child in children:
        os.kill(child.pid, signal.SIGINT)
    deadline = time.time() + grace_s
    for child in children:
        child.join(max(0.0, deadline - time.time()))
        if child.is_alive():
            child.kill()
    pool.shutdown(wait=False, cancel_futures=True)
