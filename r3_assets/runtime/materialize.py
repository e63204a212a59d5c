"""In-process runs of a plan (:mod:`r3_assets.planning`): one run after another in this
process, one progress line per run, every run that can run (a run reading from a failed one is
skipped), then the root cause of each failure."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence

import dagster as dg

from r3_assets.deployment import CONSOLE_RUN_CONFIG, with_console_logger
from r3_assets.planning import Step, failed_dependencies, plan_runs, resolve_selection
from r3_assets.runtime.runs import (RunOutcome, failure_lines, outcome_line, owner_tags, skipped,
                                    summary_lines, warning_lines)


def _in_thread(function: Callable[[], dg.ExecuteInProcessResult]) -> dg.ExecuteInProcessResult:
    """``function()`` in a worker thread, the main thread waiting: Ctrl-C raises
    ``KeyboardInterrupt`` here at once (on the main thread Dagster only notes an interrupt, and
    a run waiting for a pool slot never looks at the note)."""
    done: dict = {}

    def target():
        try:
            done["result"] = function()
        except BaseException as error:  # noqa: BLE001 - re-raised in the caller's thread
            done["error"] = error

    worker = threading.Thread(target=target, name="r3-run", daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(0.2)
    if "error" in done:
        raise done["error"]
    return done["result"]


def run_step(job: dg.JobDefinition, instance: dg.DagsterInstance, step: Step) -> RunOutcome:
    """One run of ``step`` in-process, tagged with its owner (:func:`owner_tags`)."""
    started = time.perf_counter()
    result = _in_thread(lambda: job.execute_in_process(
        instance=instance, asset_selection=list(step.asset_keys),
        partition_key=step.partition_key, raise_on_error=False, run_config=CONSOLE_RUN_CONFIG,
        tags={"r3/cli": "materialize", **owner_tags()}))
    errors = tuple(failure_lines(result.all_events)) or (() if result.success else ("failed",))
    return RunOutcome(step.partition_key, tuple(k.to_user_string() for k in step.asset_keys),
                      result.run_id, not errors, time.perf_counter() - started, errors,
                      warnings=tuple(warning_lines(result.all_events)))


def materialize(defs: dg.Definitions, instance: dg.DagsterInstance,
                selection: str | None = None, partitions: Sequence[str] | None = None,
                plan: list[Step] | None = None,
                echo: Callable[[str], None] = print) -> bool:
    """Run a selection (or a ready plan) in-process; one progress line per run, a run that
    reads from a failed run skipped, then :func:`~r3_assets.runtime.runs.summary_lines`.
    True when every run succeeded."""
    if plan is None:
        plan = plan_runs(defs, resolve_selection(defs, selection), partitions)
    job = with_console_logger(defs.resolve_implicit_global_asset_job_def())
    outcomes: list[RunOutcome] = []
    failed: list[Step] = []
    for number, step in enumerate(plan, start=1):
        needed = failed_dependencies(defs, step, failed)
        outcome = skipped(step, needed) if needed else run_step(job, instance, step)
        if not outcome.success:
            failed.append(step)
        outcomes.append(outcome)
        echo(outcome_line(number, len(plan), outcome))
    for line in summary_lines(outcomes):
        echo(line)
    return not failed
