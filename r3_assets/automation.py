"""Nightly reprocessing (declarative automation) and new-data detection.

- ``nightly_reprocessing``: an automation-condition sensor (stopped by default; switch it on under
  *Automation*). Every materializable asset carries :func:`nightly_condition`: at the first
  evaluation after each tick of ``Settings.nightly_cron`` (default 02:00 UTC) an asset partition
  is requested when it is missing, or when its code version changed or one of its upstream
  partitions got a new data version since it was last requested or updated. The two inputs,
  ``raw_logs`` (with ``R3_RAW``) and ``release/source``, are observable source assets observed
  at the same tick (:func:`observe_condition`); what that observation finds changed is therefore
  picked up at the *next* nightly tick, or at once by ``r3 materialize --stale``, which observes
  first. The UI's *Automation* tab shows per partition which part of the condition was true.
  (It replaces the earlier ``nightly_reprocessing`` cron schedule: one mechanism, not two.)
- ``new_raw_logs``: a sensor that scans the raw folder each tick; with a user's folder it records
  the ``raw_logs`` observations (one data version per partition) and, for logs added, changed or
  removed since the last tick, requests runs of the logs chain for the affected partitions only
  (the cursor remembers the fingerprints). Quarantined files are logged and skipped; files still
  being written wait for a later tick.
"""

import hashlib
import json
from collections.abc import Callable

import dagster as dg

from r3_assets.assets.raw_logs import raw_observations
from r3_assets.partitions import categories
from r3_assets.resources import RawLogs

AUTOMATION_INTERVAL_S = 60
"""s between evaluations of the nightly automation sensor (the nightly gate makes more often
pointless; Dagster's default is 30 s)."""


def nightly_condition(cron: str) -> dg.AutomationCondition:
    """Request at the nightly cron tick what is missing or changed (code version, upstream data
    version) since it was last requested or updated, unless it is already running."""
    handled = (dg.AutomationCondition.newly_requested()
               | dg.AutomationCondition.newly_updated()).with_label("handled")
    changed = ((dg.AutomationCondition.code_version_changed()
                | dg.AutomationCondition.any_deps_updated()).since(handled)
               .with_label("code or upstream changed since handled"))
    return (dg.AutomationCondition.cron_tick_passed(cron, "UTC")
            & (dg.AutomationCondition.missing() | changed)
            & ~dg.AutomationCondition.in_progress()).with_label(f"nightly ({cron} UTC)")


def observe_condition(cron: str) -> dg.AutomationCondition:
    """Observe a source asset at the nightly cron tick."""
    return dg.AutomationCondition.cron_tick_passed(cron, "UTC").with_label(
        f"observe nightly ({cron} UTC)")


def build_nightly_sensor() -> dg.AutomationConditionSensorDefinition:
    """The automation-condition sensor evaluating every asset's condition (stopped by default)."""
    return dg.AutomationConditionSensorDefinition(
        "nightly_reprocessing", target=dg.AssetSelection.all(include_sources=True),
        default_status=dg.DefaultSensorStatus.STOPPED,
        minimum_interval_seconds=AUTOMATION_INTERVAL_S,
        description="Nightly: observes the inputs and requests the asset partitions that are "
                    "missing or whose code or upstream data changed.")


def build_new_logs_sensor(logs_chain: Callable[[], list[dg.AssetKey]],
                          observe: bool) -> dg.SensorDefinition:
    """A sensor on the raw folder; ``logs_chain()`` names the partitioned assets to run for an
    affected partition. ``observe``: the folder is a user's, and each tick records the
    ``raw_logs`` observations."""

    @dg.sensor(name="new_raw_logs", minimum_interval_seconds=60,
               target=dg.AssetSelection.all(), default_status=dg.DefaultSensorStatus.STOPPED,
               description="Notices MCAP logs added to, changed in or removed from the raw "
                           "folder and requests runs for the affected partitions only.")
    def new_raw_logs(context: dg.SensorEvaluationContext, raw: RawLogs):
        before: dict[str, list] = json.loads(context.cursor) if context.cursor else {}
        scan = raw.scan()
        for problem in scan.quarantined:
            context.log.warning(f"quarantined {problem.path}: {problem.reason}")
        now = {log.scenario: [log.partition_key, log.bytes, log.mtime_ns] for log in scan.logs}
        affected = sorted({entry[0] for name, entry in now.items() if before.get(name) != entry}
                          | {entry[0] for name, entry in before.items() if name not in now})
        events = raw_observations(raw, scan) if observe and (affected or not before) else []
        cursor = json.dumps(now, sort_keys=True)
        if not affected:
            return dg.SensorResult(skip_reason=f"no change among {len(now)} logs "
                                               f"({len(scan.quarantined)} quarantined, "
                                               f"{len(scan.pending)} being written)",
                                   cursor=cursor, asset_events=events)
        context.log.info(f"added {sorted(set(now) - set(before))}, removed "
                         f"{sorted(set(before) - set(now))}; partitions {affected}")
        version = hashlib.sha256(cursor.encode()).hexdigest()[:12]
        requests = [dg.RunRequest(run_key=f"{key}:{version}", partition_key=key,
                                  asset_selection=logs_chain(),
                                  tags={"r3/trigger": "new_raw_logs"})
                    for key in affected if key in categories.get_partition_keys()]
        return dg.SensorResult(run_requests=requests, cursor=cursor, asset_events=events)

    return new_raw_logs
