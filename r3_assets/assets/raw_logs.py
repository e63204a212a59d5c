"""``raw_logs``: one partition's MCAP logs, simulated (default) or observed in a user's folder.

With ``R3_RAW`` set, ``raw_logs`` is an *observable source asset*: observing it scans the folder
(:func:`r3_ops.sources.catalogue.scan_logs`) and records one data version per partition, the
fingerprint of its logs (names, sizes, modification times), so adding, touching or removing a
log makes exactly that partition's downstream stale. Bad files are quarantined (skipped, listed
in the observation's ``quarantine`` table); logs still being written wait for the next scan.
"""


import dagster as dg
from dagster._core.definitions.data_version import DATA_VERSION_TAG

from r3_assets.partitions import categories
from r3_assets.resources import RawLogs
from r3_assets.settings import Settings
from r3_assets.versions import code_version
from r3_ops.config.sim import EGO, EXPERT, NUISANCE, ROADS, SIMULATOR, TRAFFIC, VLP16_HIRES
from r3_ops.sources.catalogue import LogFile, LogScan, logs_fingerprint
from storage.log_folder import replace_partition_logs

RAW_LOGS = dg.AssetKey("raw_logs")


def raw_code_version(settings: Settings) -> str:
    """Simulator version, parameters, preset and seed; ``observe-1`` for a user's folder."""
    if not settings.simulate:
        return "observe-1"
    return code_version(SIMULATOR, ROADS, TRAFFIC, EXPERT, NUISANCE, EGO, VLP16_HIRES,
                        extra=f"{settings.preset}:{settings.seed}")


def build_raw_logs(settings: Settings,
                   automation_condition: dg.AutomationCondition | None = None):
    """The ``raw_logs`` asset for these settings: simulated (its code version names preset and
    seed) or, with a user's folder, the observable source asset :func:`observe_raw_logs`."""
    if not settings.simulate:
        return dg.observable_source_asset(
            key=RAW_LOGS, partitions_def=categories, group_name="raw",
            automation_condition=automation_condition,
            description="A user's MCAP logs (R3_RAW), observed: one data version per partition "
                        "(fingerprint of its logs); bad files are quarantined.",
        )(observe_raw_logs)
    return dg.asset(
        key="raw_logs", partitions_def=categories, group_name="raw", kinds={"mcap"},
        code_version=raw_code_version(settings), pool="heavy",
        automation_condition=automation_condition,
        description="One MCAP log per scenario (REFERENCE §3). Default: the simulator writes "
                    "the partition's scenarios; with R3_RAW set, a user's logs are observed.",
    )(raw_logs)


def raw_logs(context: dg.AssetExecutionContext, raw: RawLogs) -> dg.MaterializeResult:
    """Simulate (or observe) the partition's logs."""
    key = context.partition_key
    if raw.simulate:
        from r3_ops.sim.simulate import simulate

        def write(staging_root):
            simulate(raw.preset, raw.seed, staging_root, partition_keys=[key],
                     progress=context.log.info)

        replace_partition_logs(raw.folder, key, write)
    scan = raw.scan()
    logs = [log for log in scan.logs if log.partition_key == key]
    return dg.MaterializeResult(data_version=dg.DataVersion(logs_fingerprint(logs)),
                                metadata=_describe(raw, scan, logs))


def _describe(raw: RawLogs, scan: LogScan, logs: list[LogFile]) -> dict:
    """Metadata of one partition's logs, with the folder's quarantined and pending files."""
    return {
        "scenarios": dg.MetadataValue.int(len(logs)),
        "frames": dg.MetadataValue.int(sum(log.n_frames for log in logs)),
        "bytes": dg.MetadataValue.int(sum(log.bytes for log in logs)),
        "mode": "simulated" if raw.simulate else "observed",
        "folder": dg.MetadataValue.path(raw.folder),
        "logs": dg.MetadataValue.md("\n".join(f"- `{log.path.name}` ({log.n_frames} frames)"
                                              for log in logs) or "(none)"),
        "quarantined_files": dg.MetadataValue.int(len(scan.quarantined)),
        "quarantine": dg.MetadataValue.md(scan.quarantine_markdown()),
        "being_written": dg.MetadataValue.md("\n".join(f"- `{p}`" for p in scan.pending)
                                             or "(none)"),
    }


def raw_observations(raw: RawLogs, scan: LogScan) -> list[dg.AssetObservation]:
    """One ``raw_logs`` observation per partition: its data version (the fingerprint of its
    logs) and the scan's metadata. Used by the observable asset and the ``new_raw_logs`` sensor."""
    observations = []
    for key in categories.get_partition_keys():
        logs = [log for log in scan.logs if log.partition_key == key]
        observations.append(dg.AssetObservation(
            asset_key=RAW_LOGS, partition=key, metadata=_describe(raw, scan, logs),
            tags={DATA_VERSION_TAG: logs_fingerprint(logs)}))
    return observations


def observe_raw_logs(context: dg.OpExecutionContext, raw: RawLogs) -> dg.DataVersionsByPartition:
    """Scan the folder; log one observation per partition (data version and metadata), or only
    the run's partition's when it has one (the nightly automation observes per partition)."""
    scan = raw.scan()
    for problem in scan.quarantined:
        context.log.warning(f"quarantined {problem.path}: {problem.reason}")
    only = context.partition_key if context.has_partition_key else None
    for observation in raw_observations(raw, scan):
        if only is None or observation.partition == only:
            context.log_event(observation)
    return dg.DataVersionsByPartition({})  # the observations above carry the versions
