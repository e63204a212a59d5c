"""What ``R3_DEPLOYMENT=cluster`` changes: the executor and the instance.

``local`` (default): the multiprocess executor, the instance in ``$DAGSTER_HOME`` (SQLite,
``deploy/dagster.yaml``), data under a local folder.

``cluster``: every step is a Celery task (``dagster-celery``'s ``celery_executor``) on a Redis
broker (``R3_BROKER``, result backend the same URL), picked up by however many workers listen on
the ``dagster`` queue (``deploy/cluster/cluster.sh up`` starts two on this machine); run and
event storage in PostgreSQL with a queued run coordinator (``deploy/cluster/dagster.yaml``,
``R3_POSTGRES_URL``); data anywhere ``storage.layout.DataRoot`` reaches (a shared folder or
``s3://bucket/prefix`` with ``AWS_ENDPOINT_URL`` for non-AWS servers).

Workers need only the code and the broker / database URLs, not the same environment as the
submitter: a worker rebuilds the job from the submitting process's settings. How a backfill is run on it lives in :mod:`r3_assets.runtime.backfill`. The assets themselves
are the same in both modes.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import dagster as dg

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


STEP_MODULES: tuple[str, ...] = (
    "r3_ops.sim.simulate", "r3_ops.sources.ingest", "r3_ops.sources.release",
    "r3_ops.perception.detect", "r3_ops.perception.detection_quality", "r3_ops.perception.rigs",
    "r3_ops.tracking.track", "r3_ops.tracking.tracking_quality", "r3_ops.learning.models",
    "r3_ops.learning.scores", "r3_ops.learning.plots", "r3_ops.learning.published",
    "r3_ops.learning.paper_report", "r3_ops.learning.bootstrap", "r3_ops.learning.declared")
"""The stage modules the asset bodies import (torch, numba, scikit-learn, scipy, the simulator):
not imported by the definitions, preloaded by the multiprocess executor's fork server."""


def executor_for(settings: Settings) -> dg.ExecutorDefinition:
    """The executor of ``settings.deployment``: multiprocess (one process per step, at most one
    per core) or Celery on ``settings.broker``.

    Step processes are forked from a server that has imported the pipeline once (``forkserver``
    preloading ``r3_assets.definitions`` and the :data:`STEP_MODULES`): a spawned process would
    import dagster, torch, numba and scikit-learn again for every step, about 5 s each. The
    definitions themselves do not import the stages (docs/ARCHITECTURE.md, Start-up), so the
    server preloads them by name."""
    if settings.deployment == "local":
        preload = ["r3_assets.definitions", *STEP_MODULES]
        return dg.multiprocess_executor.configured({
            "max_concurrent": os.cpu_count() or 2,
            "start_method": {"forkserver": {"preload_modules": preload}}})
    if settings.deployment == "cluster":
        from dagster_celery import celery_executor

        config = celery_config(settings.broker)
        source = {k: v for k, v in config.items() if k not in ("broker_url", "result_backend")}
        return celery_executor.configured({"broker": settings.broker, "backend": settings.broker,
                                           "config_source": source})
    raise ValueError(f"deployment {settings.deployment!r}: expected local or cluster")

CONSOLE_LEVEL = "INFO"
"""Console level of runs: the stages' own progress lines (``context.log.info``), not Dagster's
DEBUG events."""

_SUMMARIZED = ("STEP_FAILURE", "PIPELINE_FAILURE")
"""Dagster events whose console record (the whole traceback, once per step and again for the
run) ``r3 materialize`` replaces by its one-line summary of the root cause."""


class _DropSummarized(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        event = (getattr(record, "dagster_meta", None) or {}).get("dagster_event")
        return event is None or event.event_type_value not in _SUMMARIZED


@dg.logger(description="Dagster's console logger at INFO, without the step and run failure "
                       "tracebacks (r3 materialize prints each failure's root cause).")
def console_logger(init_context: dg.InitLoggerContext) -> logging.Logger:
    from dagster._utils.log import create_console_logger

    logger = create_console_logger("dagster", CONSOLE_LEVEL)
    for handler in logger.handlers:
        handler.addFilter(_DropSummarized())
    return logger


def with_console_logger(job: dg.JobDefinition) -> dg.JobDefinition:
    """``job`` logging to :func:`console_logger` (the runs ``r3 materialize`` executes)."""
    return job.with_logger_defs({"console": console_logger})


CONSOLE_RUN_CONFIG = {"loggers": {"console": {}}}
"""Run config that switches :func:`console_logger` on (Dagster instantiates a job's loggers
only when the run config names them)."""


def instance_yaml(deployment: str) -> Path:
    """The ``dagster.yaml`` template of a deployment (copy it into ``$DAGSTER_HOME``)."""
    if deployment not in ("local", "cluster"):
        raise ValueError(f"deployment {deployment!r}: expected local or cluster")
    return REPO / "deploy" / "dagster.yaml" if deployment == "local" else CLUSTER_INSTANCE_YAML
