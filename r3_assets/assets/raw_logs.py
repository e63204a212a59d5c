"""``raw_logs``: one partition's MCAP logs, simulated (default) or observed in a user's folder."""


import dagster as dg

from r3_assets.partitions import categories
from r3_assets.resources import RawLogs
from r3_assets.settings import Settings
from r3_assets.versions import code_version
from r3_ops.sources.catalogue import logs_fingerprint
from storage.log_folder import replace_partition_logs


def raw_code_version(settings: Settings) -> str:
    """Simulator version, parameters, preset and seed; ``observe-1`` for a user's folder."""
    if not settings.simulate:
        return "observe-1"
    from r3_ops.sim.behaviours import EXPERT, NUISANCE
    from r3_ops.sim.lidar import VLP16_HIRES
    from r3_ops.sim.roads import ROADS
    from r3_ops.sim.simulate import SIMULATOR
    from r3_ops.sim.traffic import TRAFFIC
    from r3_ops.sim.world import EGO

    return code_version(SIMULATOR, ROADS, TRAFFIC, EXPERT, NUISANCE, EGO, VLP16_HIRES,
                        extra=f"{settings.preset}:{settings.seed}")


def build_raw_logs(settings: Settings) -> dg.AssetsDefinition:
    """The ``raw_logs`` asset for these settings (its code version names preset and seed)."""
    return dg.asset(
        key="raw_logs", partitions_def=categories, group_name="raw", kinds={"mcap"},
        code_version=raw_code_version(settings), pool="heavy",
        description="One MCAP log per scenario (SPEC section 3). Default: the simulator writes "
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
    logs = raw.logs_for(key)
    return dg.MaterializeResult(
        data_version=dg.DataVersion(logs_fingerprint(logs)),
        metadata={
            "scenarios": dg.MetadataValue.int(len(logs)),
            "frames": dg.MetadataValue.int(sum(log.n_frames for log in logs)),
            "bytes": dg.MetadataValue.int(sum(log.bytes for log in logs)),
            "mode": "simulated" if raw.simulate else "observed",
            "folder": dg.MetadataValue.path(raw.folder),
            "logs": dg.MetadataValue.md("\n".join(f"- `{log.path.name}` ({log.n_frames} frames)"
                                                  for log in logs) or "(none)"),
        },
    )
