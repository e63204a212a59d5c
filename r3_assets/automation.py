"""Scheduled reprocessing and new-data detection.

- ``nightly_reprocessing``: a cron schedule (``Settings.nightly_cron``, default 02:00 every day) that
  asks Dagster which asset partitions are stale or missing and requests one run per partition
  for exactly those (plus one run for stale unpartitioned assets).
- ``new_raw_logs``: a sensor that fingerprints the raw folder's MCAP logs each tick; for logs
  added, changed or removed since the last tick it requests runs of the logs chain for the
  affected partitions only (the cursor remembers the fingerprints).
"""

import hashlib
import json
import os
from collections.abc import Callable

import dagster as dg

from r3_assets.planning import stale_plan
from r3_assets.partitions import categories
from r3_assets.resources import RawLogs
from r3_ops.sources.catalogue import discover_logs


def build_nightly_schedule(assets: list, resources: dict, cron: str) -> dg.ScheduleDefinition:
    """The nightly schedule over ``assets`` (run requests for stale or missing partitions),
    ticking at ``cron`` (UTC; ``Settings.nightly_cron``)."""

    @dg.schedule(name="nightly_reprocessing", cron_schedule=cron,
                 target=dg.AssetSelection.all(), execution_timezone="UTC",
                 default_status=dg.DefaultScheduleStatus.STOPPED,
                 description="Reprocess the asset partitions Dagster reports stale or missing.")
    def nightly_reprocessing(context: dg.ScheduleEvaluationContext):
        plan = stale_plan(dg.Definitions(assets=assets, resources=resources), context.instance)
        if not plan:
            return dg.SkipReason("nothing is stale or missing")
        stamp = context.scheduled_execution_time.strftime("%Y%m%dT%H%M")
        return [dg.RunRequest(run_key=f"{stamp}:{step.partition_key or 'all'}",
                              partition_key=step.partition_key,
                              asset_selection=list(step.asset_keys),
                              tags={"r3/trigger": "nightly"})
                for step in plan]

    return nightly_reprocessing


def build_new_logs_sensor(logs_chain: Callable[[bool], list[dg.AssetKey]],
                          observe: bool) -> dg.SensorDefinition:
    """A sensor on the raw folder; ``logs_chain(observe)`` names the partitioned assets to run
    for an affected partition (``raw_logs`` included when it only observes the folder)."""

    @dg.sensor(name="new_raw_logs", minimum_interval_seconds=60,
               target=dg.AssetSelection.all(), default_status=dg.DefaultSensorStatus.STOPPED,
               description="Notices MCAP logs added to, changed in or removed from the raw "
                           "folder and requests runs for the affected partitions only.")
    def new_raw_logs(context: dg.SensorEvaluationContext, raw: RawLogs):
        before: dict[str, list] = json.loads(context.cursor) if context.cursor else {}
        logs = discover_logs(raw.folder) if os.path.isdir(raw.folder) else []
        now = {log.scenario: [log.partition_key, log.bytes, log.mtime_ns] for log in logs}
        affected = sorted({entry[0] for name, entry in now.items() if before.get(name) != entry}
                          | {entry[0] for name, entry in before.items() if name not in now})
        context.update_cursor(json.dumps(now, sort_keys=True))
        if not affected:
            return dg.SkipReason(f"no change among {len(now)} logs")
        added = sorted(set(now) - set(before))
        removed = sorted(set(before) - set(now))
        context.log.info(f"added {added}, removed {removed}; partitions {affected}")
        selection = logs_chain(observe)
        version = hashlib.sha256(json.dumps(now, sort_keys=True).encode()).hexdigest()[:12]
        return [dg.RunRequest(run_key=f"{key}:{version}",
                              partition_key=key, asset_selection=selection,
                              tags={"r3/trigger": "new_raw_logs"})
                for key in affected if key in categories.get_partition_keys()]

    return new_raw_logs
