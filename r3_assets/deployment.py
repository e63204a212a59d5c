"""What ``R3_DEPLOYMENT=cluster`` changes: the executor, the instance, how a backfill is run.

``local`` (default): the multiprocess executor, the instance in ``$DAGSTER_HOME`` (SQLite,
``deploy/dagster.yaml``), data under a local folder.

``cluster``: every step is a Celery task (``dagster-celery``'s ``celery_executor``) on a Redis
broker (``R3_BROKER``, result backend the same URL), picked up by however many workers listen on
the ``dagster`` queue (``deploy/cluster/cluster.sh up`` starts two on this machine); run and
event storage in PostgreSQL with a queued run coordinator (``deploy/cluster/dagster.yaml``,
``R3_POSTGRES_URL``); data anywhere ``storage.layout.DataRoot`` reaches (a shared folder or
``s3://bucket/prefix`` with ``AWS_ENDPOINT_URL`` for non-AWS servers).

A worker rebuilds the job from the submitting process's :class:`Settings` (they travel inside
the reconstructable job pointer, see :func:`reconstructable_job`), so workers need only the code
and the broker / database URLs, not the same environment as the submitter.

Partitions of one backfill are separate runs (one per partition, as ``r3 materialize`` plans
them); :func:`run_backfill` (what ``r3 materialize`` calls in this mode) submits up to
``parallel`` of them at once so their steps occupy several workers together. The assets
themselves are the same in both modes.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import dagster as dg

from r3_assets.materialize import Step
from r3_assets.settings import Settings

REPO = Path(__file__).resolve().parents[1]
CLUSTER_DIR = REPO / "deploy" / "cluster"
CLUSTER_INSTANCE_YAML = CLUSTER_DIR / "dagster.yaml"
CELERY_QUEUE = "dagster"


def celery_config(broker: str) -> dict:
    """Celery settings shared by the executor and the workers (``dagster_celery_config``):
    broker and result backend ``broker``, one task prefetched per worker process (a long step
    must not hold back queued ones)."""
    return {"broker_url": broker, "result_backend": broker, "worker_prefetch_multiplier": 1,
            "task_default_queue": CELERY_QUEUE,
            # a result must outlive the longest run that waits for it (seconds)
            "result_expires": 7 * 24 * 3600,
            "broker_connection_retry_on_startup": True}


def executor_for(settings: Settings) -> dg.ExecutorDefinition:
    """The executor of ``settings.deployment``: multiprocess (one process per step, at most one
    per core) or Celery on ``settings.broker``.

    Step processes are forked from a server that has imported the pipeline once (``forkserver``
    preloading ``r3_assets.definitions``): a spawned process would import dagster, torch,
    numba and scikit-learn again for every step, about 5 s each."""
    if settings.deployment == "local":
        return dg.multiprocess_executor.configured({
            "max_concurrent": os.cpu_count() or 2,
            "start_method": {"forkserver": {"preload_modules": ["r3_assets.definitions"]}}})
    if settings.deployment == "cluster":
        from dagster_celery import celery_executor

        config = celery_config(settings.broker)
        source = {k: v for k, v in config.items() if k not in ("broker_url", "result_backend")}
        return celery_executor.configured({"broker": settings.broker, "backend": settings.broker,
                                           "config_source": source})
    raise ValueError(f"deployment {settings.deployment!r}: expected local or cluster")


def cluster_definitions(**fields) -> dg.Definitions:
    """The definitions built from ``Settings(**fields)`` (the target of the reconstructable
    pointer a Celery worker loads; call :func:`reconstructable_job` instead)."""
    from r3_assets.definitions import build_definitions

    return build_definitions(Settings(**fields))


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


def instance_yaml(deployment: str) -> Path:
    """The ``dagster.yaml`` template of a deployment (copy it into ``$DAGSTER_HOME``)."""
    if deployment not in ("local", "cluster"):
        raise ValueError(f"deployment {deployment!r}: expected local or cluster")
    return REPO / "deploy" / "dagster.yaml" if deployment == "local" else CLUSTER_INSTANCE_YAML


@dataclass(frozen=True)
class RunOutcome:
    """One run of a backfill: its partition and assets, and the failed steps' errors."""

    partition_key: str | None
    asset_keys: tuple[str, ...]
    run_id: str
    success: bool
    seconds: float
    errors: tuple[str, ...] = ()


def _execute(settings: Settings, instance_ref, step, tags: dict) -> RunOutcome:
    """One run (in a child process: Dagster's run orchestration is not thread-safe)."""
    started = time.perf_counter()
    run_tags = dict(tags)
    if step.partition_key is not None:
        run_tags["dagster/partition"] = step.partition_key
    with dg.DagsterInstance.from_ref(instance_ref) as instance, \
            dg.execute_job(reconstructable_job(settings), instance, tags=run_tags,
                           asset_selection=list(step.asset_keys), raise_on_error=False) as result:
        errors = tuple(f"{event.step_key}: {event.step_failure_data.error.message.strip()}"
                       if event.step_failure_data.error else f"{event.step_key}: failed"
                       for event in result.all_events if event.is_step_failure)
        return RunOutcome(step.partition_key, tuple(k.to_user_string() for k in step.asset_keys),
                          result.run_id, result.success, time.perf_counter() - started, errors)


def run_backfill(settings: Settings, instance: dg.DagsterInstance, selection: str | None = None,
                 partitions: Sequence[str] | None = None, parallel: int | None = None,
                 echo: Callable[[str], None] = print,
                 plan: list[Step] | None = None) -> list[RunOutcome]:
    """Materialize a selection (or a ready plan, e.g. :func:`~r3_assets.materialize.stale_plan`'s)
    as a backfill: one run per partition (``r3 materialize``'s plan), up to ``parallel`` runs at
    once (default: two per Celery worker that answers, so a worker always finds a queued step
    while a run waits between two dependent steps; one locally), then the unpartitioned assets
    in one run; each run's steps go to
    ``settings.deployment``'s executor. One progress line per run, in plan order. Stops before
    the unpartitioned run when a partition failed. Returns the outcome of every run started.
    In cluster mode, first checks that a Celery worker answers (:func:`celery_workers`)."""
    from r3_assets.definitions import build_definitions
    from r3_assets.materialize import plan_runs, progress_line, resolve_selection

    if parallel is not None and parallel < 1:
        raise ValueError(f"parallel={parallel}: expected at least 1")
    if plan is None:
        defs = build_definitions(settings)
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
        echo(progress_line(len(outcomes), len(plan), outcome.partition_key, outcome.asset_keys,
                           outcome.success, outcome.seconds))
        for error in outcome.errors:
            echo(f"    {error}")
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
    with ProcessPoolExecutor(max_workers=parallel,
                             mp_context=multiprocessing.get_context("fork")) as pool:
        futures = [pool.submit(_execute, settings, ref, step, tags) for step in partitioned]
        for future in futures:
            report(future.result())
        if all(o.success for o in outcomes):
            for step in rest:
                report(pool.submit(_execute, settings, ref, step, tags).result())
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
