"""Backfills: a plan's runs through the deployment's executor, several at once.

Partitions of one backfill are separate runs (one per partition, as ``r3 materialize`` plans
them); :func:`run_backfill` (what ``r3 materialize`` calls in cluster mode) submits up to
``parallel`` of them at once so their steps occupy several Celery workers together. A worker
rebuilds the job from the submitting process's :class:`Settings` (they travel inside the
reconstructable job pointer, see :func:`reconstructable_job`).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor

import dagster as dg

from r3_assets.definitions import build_definitions
from r3_assets.deployment import CELERY_QUEUE, CONSOLE_RUN_CONFIG, console_logger
from r3_assets.planning import Step, failed_dependencies, plan_runs, resolve_selection
from r3_assets.runtime.runs import (RunOutcome, failure_lines, outcome_line, owner_tags, skipped,
                                    stop_run_processes, summary_lines, warning_lines)
from r3_assets.settings import Settings


def cluster_definitions(**fields) -> dg.Definitions:
    """The definitions built from ``Settings(**fields)`` (the target of the reconstructable
    pointer a Celery worker loads; call :func:`reconstructable_job` instead)."""
    return dg.Definitions.merge(build_definitions(Settings(**fields)),
                                dg.Definitions(loggers={"console": console_logger}))


def reconstructable_job(settings: Settings) -> dg.ReconstructableJob:
    """The asset job as a pointer a worker process can rebuild: module, function and these
    settings (so a worker needs no environment of its own beyond the URLs)."""
    from dagster._core.code_pointer import CustomPointer, ModuleCodePointer
    from dagster._core.definitions.reconstruct import ReconstructableRepository

    pointer = CustomPointer(
        ModuleCodePointer(__name__, cluster_definitions.__name__, working_directory=os.getcwd()),
        [], [[k, v] for k, v in dataclasses.asdict(settings).items()])
    return ReconstructableRepository(pointer).get_reconstructable_job("__ASSET_JOB")


class ClusterUnavailable(RuntimeError):
    """The broker is unreachable or no Celery worker listens."""


def celery_workers(broker: str, timeout: float = 5.0) -> list[str]:
    """The Celery workers (``name@host``) answering a ping on ``broker`` within ``timeout``
    seconds. Raises :class:`ClusterUnavailable` naming the broker when it is unreachable or
    no worker answers (a run would otherwise wait for ever for its steps)."""
    from celery import Celery

    app = Celery(broker=broker, backend=broker)
    try:
        with app.connection_for_write() as connection:
            connection.ensure_connection(max_retries=1, interval_start=0.2, timeout=timeout)
        replies = app.control.ping(timeout=timeout)
    except Exception as error:  # noqa: BLE001 - any broker error means the same to the user
        raise ClusterUnavailable(
            f"Celery broker {broker} (R3_BROKER) is unreachable: {error}; start the cluster "
            f"(make cluster-up) or point R3_BROKER at it") from error
    workers = sorted(name for reply in replies for name in reply)
    if not workers:
        raise ClusterUnavailable(
            f"no Celery worker answered on {broker} (R3_BROKER) within {timeout:.0f} s; start "
            f"them (make cluster-up, or `celery -A dagster_celery.app worker -Q {CELERY_QUEUE}` "
            f"on each machine)")
    return workers



def _execute(settings: Settings, instance_ref, step, tags: dict) -> RunOutcome:
    """One run (in a child process: Dagster's run orchestration is not thread-safe), tagged
    with this process as its owner."""
    started = time.perf_counter()
    run_tags = {**tags, **owner_tags(cli_pid=os.getppid())}
    if step.partition_key is not None:
        run_tags["dagster/partition"] = step.partition_key
    with dg.DagsterInstance.from_ref(instance_ref) as instance, \
            dg.execute_job(reconstructable_job(settings), instance, tags=run_tags,
                           run_config=CONSOLE_RUN_CONFIG, asset_selection=list(step.asset_keys),
                           raise_on_error=False) as result:
        errors = tuple(failure_lines(result.all_events)) or (() if result.success else ("failed",))
        return RunOutcome(step.partition_key, tuple(k.to_user_string() for k in step.asset_keys),
                          result.run_id, not errors, time.perf_counter() - started, errors,
                          warnings=tuple(warning_lines(result.all_events)))


STOP_GRACE_S = 10.0
"""Seconds a run process gets to end its run after Ctrl-C (Dagster's Celery executor revokes
the run's tasks and reports the run canceled; a few broker round trips)."""


def run_backfill(settings: Settings, instance: dg.DagsterInstance, selection: str | None = None,
                 partitions: Sequence[str] | None = None, parallel: int | None = None,
                 echo: Callable[[str], None] = print,
                 plan: list[Step] | None = None) -> list[RunOutcome]:
    """Materialize a selection (or a ready plan, e.g. :func:`~r3_assets.runtime.materialize.stale_plan`'s)
    as a backfill: one run per partition (``r3 materialize``'s plan), up to ``parallel`` runs at
    once (default: two per Celery worker that answers, so a worker always finds a queued step
    while a run waits between two dependent steps; one locally), then the unpartitioned assets
    in one run; each run's steps go to
    ``settings.deployment``'s executor. One progress line per run, in plan order; a run that
    reads from a failed one is skipped (the unpartitioned run when a partition it needs failed),
    then :func:`~r3_assets.runtime.runs.summary_lines`. Returns the outcome of every run of
    the plan (skipped ones with ``needed``).
    In cluster mode, first checks that a Celery worker answers (:func:`celery_workers`)."""

    if parallel is not None and parallel < 1:
        raise ValueError(f"parallel={parallel}: expected at least 1")
    defs = build_definitions(settings)
    if plan is None:
        plan = plan_runs(defs, resolve_selection(defs, selection), partitions)
    if settings.deployment == "cluster":
        workers = celery_workers(settings.broker)
        parallel = parallel or 2 * len(workers)
    parallel = parallel or 1
    partitioned = [s for s in plan if s.partition_key is not None]
    rest = [s for s in plan if s.partition_key is None]
    tags = {"r3/cli": "materialize", "r3/deployment": settings.deployment}
    outcomes: list[RunOutcome] = []

    def report(outcome: RunOutcome) -> RunOutcome:
        outcomes.append(outcome)
        echo(outcome_line(len(outcomes), len(plan), outcome))
        return outcome

    # create the instance's pool limits before runs start together (two runs creating the same
    # pool row at once violate its unique key in PostgreSQL)
    # (initializing an existing one fails the same way, hence the check)
    job = reconstructable_job(settings).get_definition()
    storage = instance.event_log_storage
    for pool_name in sorted({getattr(n, "pool", None) for n in job.all_node_defs} - {None}):
        if pool_name not in storage.get_concurrency_keys():
            storage.initialize_concurrency_limit_to_default(pool_name)
    ref = instance.get_ref()
    pool = ProcessPoolExecutor(max_workers=parallel,
                               mp_context=multiprocessing.get_context("fork"))
    try:
        futures = [pool.submit(_execute, settings, ref, step, tags) for step in partitioned]
        failed = [step for step, future in zip(partitioned, futures)
                  if not report(future.result()).success]
        for step in rest:
            needed = failed_dependencies(defs, step, failed)
            outcome = report(skipped(step, needed) if needed else
                             pool.submit(_execute, settings, ref, step, tags).result())
            if not outcome.success:
                failed.append(step)
    except KeyboardInterrupt:
        stop_run_processes(pool, STOP_GRACE_S)
        raise
    pool.shutdown(wait=True)
    for line in summary_lines(outcomes):
        echo(line)
    return outcomes


def step_workers(instance: dg.DagsterInstance, run_id: str) -> dict[str, str]:
    """Step key -> the Celery worker (``name@host``) that executed it, from the run's engine
    events (empty for runs not executed by Celery)."""
    records = instance.get_records_for_run(
        run_id, of_type=dg.DagsterEventType.ENGINE_EVENT).records
    workers: dict[str, str] = {}
    for record in records:
        event = record.event_log_entry.dagster_event
        data = event.event_specific_data if event else None
        metadata = getattr(data, "metadata", None) or {}
        worker = metadata.get("Celery worker")
        if worker is not None and event.step_key:
            workers[event.step_key] = str(getattr(worker, "value", worker))
    return workers
