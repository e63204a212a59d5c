"""In-process runs of a plan (:mod:`r3_assets.planning`): one run after another in this
process, one progress line per run."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import dagster as dg

from r3_assets.planning import Step, plan_runs, resolve_selection


QUIET = {"loggers": {"console": {"config": {"log_level": "INFO"}}}}
"""Console logging of in-process runs: the stages' own progress lines, not Dagster's events."""


def progress_line(number: int, total: int, partition_key: str | None,
                  asset_keys: Sequence[str], success: bool, seconds: float) -> str:
    """``[3/14] fmtc/any/expert: raw_logs, logs/point_clouds ... ok (12.3 s)``."""
    return (f"[{number}/{total}] {partition_key or '(all partitions)'}: {', '.join(asset_keys)} "
            f"... {'ok' if success else 'FAILED'} ({seconds:.1f} s)")


def materialize(defs: dg.Definitions, instance: dg.DagsterInstance,
                selection: str | None = None, partitions: Sequence[str] | None = None,
                plan: list[Step] | None = None,
                echo: Callable[[str], None] = print) -> bool:
    """Run a selection (or a ready plan) in-process; one progress line per run."""
    if plan is None:
        plan = plan_runs(defs, resolve_selection(defs, selection), partitions)
    assets = list(defs.assets) + list(defs.asset_checks or [])
    resources = dict(defs.resources or {})
    ok = True
    for number, step in enumerate(plan, start=1):
        started = time.perf_counter()
        result = dg.materialize(assets, selection=list(step.asset_keys), instance=instance,
                                partition_key=step.partition_key, resources=resources,
                                raise_on_error=False, run_config=QUIET,
                                tags={"r3/cli": "materialize"})
        echo(progress_line(number, len(plan), step.partition_key,
                           [k.to_user_string() for k in step.asset_keys], result.success,
                           time.perf_counter() - started))
        if not result.success:
            ok = False
            for event in result.all_events:
                if event.is_step_failure:
                    error = event.step_failure_data.error
                    echo(f"    {event.step_key}: {error.message.strip() if error else 'failed'}")
            break
    return ok
