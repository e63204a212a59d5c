"""The run launcher of the project's instances: Dagster's default launcher (a run worker process
started by the code server), plus the worker health check that lets the daemon's run monitoring
end a run whose worker was killed.

Dagster's :class:`~dagster._core.launcher.DefaultRunLauncher` cannot tell whether a run's worker
still lives (``supports_check_run_worker_health`` is False), so with it a run whose worker died
by ``kill -9`` stays STARTED for ever and keeps its pool slots. This launcher tags each run with
its host (the code servers of ``workspace.yaml`` are processes of the daemon's or the UI's
host) and answers the health check from the worker's pid recorded in Dagster's engine event
(:func:`~r3_assets.runtime.runs.worker_gone`). The daemon then marks the run failed and, after
``free_slots_after_run_end_seconds``, frees its slots. ``deploy/*dagster.yaml`` select it::

    run_launcher:
      module: r3_assets.runtime.launcher
      class: LocalRunLauncher
"""

from __future__ import annotations

import socket

from dagster._core.launcher import DefaultRunLauncher, LaunchRunContext
from dagster._core.launcher.base import CheckRunHealthResult, WorkerStatus
from dagster._core.storage.dagster_run import DagsterRun

from r3_assets.runtime.runs import HOST_TAG, worker_gone


class LocalRunLauncher(DefaultRunLauncher):
    """:class:`DefaultRunLauncher` whose run workers the daemon's run monitoring can check."""

    def launch_run(self, context: LaunchRunContext) -> None:
        self._instance.add_run_tags(context.dagster_run.run_id, {HOST_TAG: socket.gethostname()})
        super().launch_run(context)

    @property
    def supports_check_run_worker_health(self) -> bool:
        return True

    def check_run_worker_health(self, run: DagsterRun) -> CheckRunHealthResult:
        """FAILED when the run's worker ran on this host and is gone; RUNNING otherwise (also
        when it cannot be told: not recorded yet, or another host's; run monitoring fails a run
        on any other answer)."""
        gone = worker_gone(self._instance, run)
        if gone is None:
            return CheckRunHealthResult(WorkerStatus.RUNNING)
        return CheckRunHealthResult(WorkerStatus.FAILED, f"the run worker (pid {gone.pid} on "
                                                         f"{gone.host}) is gone")
