"""The release chain's import: ``release/ego_states`` and ``release/tracks`` from the R3 light
release (it enters the pipeline at the tracks level)."""


import dagster as dg

from r3_assets.metadata import describe
from r3_assets.partitions import categories
from r3_assets.resources import ReleaseSource
from r3_assets.stages import Stages
from r3_assets.versions import code_version, parameters
from storage.parquet import TableStream

RELEASE_SOURCE = dg.AssetKey(["release", "source"])


def build_release_source(automation_condition: dg.AutomationCondition | None = None):
    """``release/source``: the release archive or folder, observed (its data version is
    :func:`~r3_ops.sources.release.release_fingerprint`: name, size, modification time), so a
    changed release makes the release chain stale."""

    @dg.observable_source_asset(key=RELEASE_SOURCE, group_name="release",
                                automation_condition=automation_condition,
                                description="The R3 light release (R3_RELEASE), observed: "
                                            "name, size and modification time of its files.")
    def release_source_observation(release_source: ReleaseSource) -> dg.DataVersion:
        from r3_ops.sources.release import release_fingerprint

        return dg.DataVersion(release_fingerprint(release_source.path))

    return release_source_observation


def build_release_import(stages: Stages) -> dg.AssetsDefinition:
    """``release/ego_states`` and ``release/tracks`` parsed with ``stages.release``."""
    config = stages.release

    @dg.multi_asset(
        outs={
            "ego_states": dg.AssetOut(key=["release", "ego_states"], code_version=code_version(config),
                                      kinds={"parquet"}, description="Ego state, lanes and decision "
                                      "per frame of the R3 light release."),
            "tracks": dg.AssetOut(key=["release", "tracks"], code_version=code_version(config),
                                  kinds={"parquet"}, description="The release's tracked objects "
                                  "(x, y, theta, v, ax, omega, l, w, age, id) per frame."),
        },
        partitions_def=categories, group_name="release", deps=[RELEASE_SOURCE],
    )
    def release_import(context: dg.AssetExecutionContext, release_source: ReleaseSource):
        """Every release scenario of the partition, parsed from its frame JSON."""
        key = context.partition_key
        opened = release_source.open(config)
        chosen = [s for s in opened.scenarios() if s.partition_key == key]
        ego, tracks = opened.read_scenarios(chosen)
        names = tuple(s.name for s in chosen)
        expected = sum(s.n_frames for s in chosen)
        context.log.info(f"{key}: {len(chosen)} scenarios, {ego.num_rows} frames, "
                         f"{tracks.num_rows} objects")
        common = {"summary_frames": dg.MetadataValue.int(expected),
                  "source_path": dg.MetadataValue.path(release_source.path),
                  "parameters": dg.MetadataValue.json(parameters(config))}
        yield dg.Output(TableStream([ego], names), output_name="ego_states",
                        metadata=describe(ego, **common))
        yield dg.Output(TableStream([tracks], names), output_name="tracks",
                        metadata=describe(tracks, **common))

    return release_import
