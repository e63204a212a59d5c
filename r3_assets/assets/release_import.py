"""The release chain's import: ``release/ego_states`` and ``release/tracks`` from the R3 light
release (it enters the pipeline at the tracks level)."""


import dagster as dg

from r3_assets.metadata import describe
from r3_assets.partitions import categories
from r3_assets.resources import Dataset, ReleaseSource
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

    def spec(table: str, description: str) -> dg.AssetSpec:
        return dg.AssetSpec(key=["release", table], code_version=code_version(config),
                            kinds={"parquet"}, description=description, group_name="release",
                            partitions_def=categories, deps=[RELEASE_SOURCE])

    @dg.multi_asset(
        specs=[spec("ego_states", "Ego state, lanes and decision per frame of the R3 light "
                    "release."),
               spec("tracks", "The release's tracked objects (x, y, theta, v, ax, omega, l, w, "
                    "age, id) per frame.")],
        partitions_def=categories,
    )
    def release_import(context: dg.AssetExecutionContext, release_source: ReleaseSource,
                       dataset: Dataset):
        """Every release scenario of the partition, parsed from its frame JSON; both tables
        committed as one unit."""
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
        yield from dataset.commit_partition("release", key, "import", {
            "ego_states": TableStream([ego], names, lambda: describe(ego, **common)),
            "tracks": TableStream([tracks], names, lambda: describe(tracks, **common))})

    return release_import
