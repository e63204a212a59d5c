"""In-process runs of a plan (:mod:`r3_assets.planning`): the partition runs up to ``parallel``
at once, each in a process forked from this one (they share nothing: every partition's chain
is its own), then the unpartitioned run here; one progress line per run in plan order, every
run that can run (a run reading from a failed one is skipped), then the root cause of each
failure."""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor

import dagster as dg

from r3_assets.deployment import CONSOLE_RUN_CONFIG, with_console_logger
from r3_assets.planning import Step, failed_dependencies, plan_runs, resolve_selection
from r3_assets.runtime.runs import (RunOutcome, failure_lines, outcome_line, owner_tags, skipped,
                                    stop_run_processes, summary_lines, warning_lines)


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


def run_step(job: dg.JobDefinition, instance: dg.DagsterInstance, step: Step,
             cli_pid: int | None = None) -> RunOutcome:
    """One run of ``step`` in-process, tagged with its owner (:func:`owner_tags`; ``cli_pid``:
    the ``r3`` process that launched it, default this one)."""
    started = time.perf_counter()
    result = _in_thread(lambda: job.execute_in_process(
        instance=instance, asset_selection=list(step.asset_keys),
        partition_key=step.partition_key, raise_on_error=False, run_config=CONSOLE_RUN_CONFIG,
        tags={"r3/cli": "materialize", **owner_tags(cli_pid)}))
    errors = tuple(failure_lines(result.all_events)) or (() if result.success else ("failed",))
    return RunOutcome(step.partition_key, tuple(k.to_user_string() for k in step.asset_keys),
                      result.run_id, not errors, time.perf_counter() - started, errors,
                      warnings=tuple(warning_lines(result.all_events)))


_FORKED: dict = {}
"""What the forked run processes read (set before they are forked: a job definition does not
pickle): the job, the instance's ref, the plan and the launching process's pid."""


def _run_forked(index: int) -> RunOutcome:
    """Plan step ``index`` in a forked process, against its own connection to the instance."""
    with dg.DagsterInstance.from_ref(_FORKED["instance_ref"]) as instance:
        return run_step(_FORKED["job"], instance, _FORKED["plan"][index], _FORKED["cli_pid"])


STOP_GRACE_S = 10.0
"""Seconds a forked run process gets to end its run after Ctrl-C before it is killed."""


def _partition_outcomes(job: dg.JobDefinition, instance: dg.DagsterInstance, plan: list[Step],
                        indices: list[int], parallel: int):
    """Outcomes of the partition runs ``plan[i]`` for ``i`` in ``indices``, in that order, as
    they become available: one after another here (``parallel`` 1), else up to ``parallel`` at
    once in forked processes."""
    if parallel < 2 or len(indices) < 2:
        for i in indices:
            yield run_step(job, instance, plan[i])
        return
    _FORKED.update(job=job, instance_ref=instance.get_ref(), plan=plan, cli_pid=os.getpid())
    pool = ProcessPoolExecutor(max_workers=min(parallel, len(indices)),
                               mp_context=multiprocessing.get_context("fork"))
    finished = False
    try:
        futures = [pool.submit(_run_forked, i) for i in indices]
        for count, future in enumerate(futures, start=1):
            outcome = future.result()
            if count == len(futures):  # before the last yield: the caller may not come back
                pool.shutdown(wait=True)
                finished = True
            yield outcome
    except BaseException:  # Ctrl-C, or the caller gave up early: no run process outlives it
        if not finished:
            stop_run_processes(pool, STOP_GRACE_S)
        raise
    finally:
        _FORKED.clear()


def materialize(defs: dg.Definitions, instance: dg.DagsterInstance,
                selection: str | None = None, partitions: Sequence[str] | None = None,
                plan: list[Step] | None = None,
                echo: Callable[[str], None] = print, parallel: int = 1) -> bool:
    """Run a selection (or a ready plan) in-process: the partition runs ``parallel`` at a time
    (forked processes when above 1), then the unpartitioned run; one progress line per run, a
    run that reads from a failed run skipped, then :func:`~r3_assets.runtime.runs.summary_lines`.
    True when every run succeeded."""
    if plan is None:
        plan = plan_runs(defs, resolve_selection(defs, selection), partitions)
    job = with_console_logger(defs.resolve_implicit_global_asset_job_def())
    outcomes: list[RunOutcome] = []
    failed: list[Step] = []
    # partition runs read only from their own partition (planning: one run per partition, then
    # the fan-in run), so they can go side by side
    independent = [i for i, step in enumerate(plan) if step.partition_key is not None
                   and not failed_dependencies(defs, step, [s for s in plan if s is not step])]
    ready = _partition_outcomes(job, instance, plan, independent, parallel)
    for number, step in enumerate(plan, start=1):
        if number - 1 in independent:
            outcome = next(ready)
        else:
            needed = failed_dependencies(defs, step, failed)
            outcome = skipped(step, needed) if needed else run_step(job, instance, step)
        if not outcome.success:
            failed.append(step)
        outcomes.append(outcome)
        echo(outcome_line(number, len(plan), outcome))
    for line in summary_lines(outcomes):
        echo(line)
    return not failed
