"""The ``Definitions`` object: every asset, check, schedule, sensor and resource.

``build_definitions(settings)`` makes them for explicit settings (tests use temporary roots);
``defs`` is built from the environment (``r3_assets.settings``) for the UI and the CLI.
"""

from __future__ import annotations

from pathlib import Path

import dagster as dg

from r3_assets import logs, release
from r3_assets.learning import build_learning_assets, training_config
from r3_assets.published import build_published_assets, published_config
from r3_assets.automation import build_new_logs_sensor, build_nightly_schedule
from r3_assets.checks import ingest_checks, learning_checks, perception_checks
from r3_assets.deployment import executor_for
from r3_assets.raw import build_raw_logs
from r3_assets.resources import Dataset, RawLogs, ReleaseSource
from r3_assets.settings import Settings, load_settings
from storage.io_managers import ArtefactIOManager, ParquetIOManager
from storage.layout import DataRoot


def build_assets(settings: Settings, stages: logs.LogStages = logs.LogStages()) -> list:
    """All asset definitions, in chain order."""
    training = training_config(settings.training)
    return [build_raw_logs(settings), *logs.build_logs_assets(stages),
            *build_learning_assets("logs", training),
            release.release_import, *build_learning_assets("release", training),
            *build_published_assets("release", published_config(settings.training),
                                    settings.paper_table_path)]


def build_checks() -> list:
    """Every asset check."""
    return [*ingest_checks(), *perception_checks(), *learning_checks("logs"),
            *learning_checks("release")]


def build_resources(settings: Settings) -> dict:
    root = settings.data_root
    raw_folder = settings.raw_folder or str(Path(DataRoot(root).raw_dir()))
    return {
        "io_manager": ParquetIOManager(root=root),
        "artefact_io_manager": ArtefactIOManager(root=root),
        "raw": RawLogs(folder=raw_folder, simulate=settings.simulate, preset=settings.preset,
                       seed=settings.seed),
        "release_source": ReleaseSource(path=settings.release_path),
        "dataset": Dataset(root=root),
    }


def build_definitions(settings: Settings | None = None,
                      stages: logs.LogStages = logs.LogStages()) -> dg.Definitions:
    """The pipeline's definitions for ``settings`` (default: from the environment) and the
    logs chain's stage configs ``stages``."""
    settings = settings or load_settings()
    assets = build_assets(settings, stages)

    def logs_chain(observe: bool) -> list[dg.AssetKey]:
        keys = [key for a in assets for key in a.keys
                if key.path[0] == "logs" and a.partitions_def is not None]
        return ([dg.AssetKey("raw_logs")] if observe else []) + keys

    resources = build_resources(settings)
    return dg.Definitions(
        assets=assets, asset_checks=build_checks(), resources=resources,
        schedules=[build_nightly_schedule(assets, resources)],
        sensors=[build_new_logs_sensor(logs_chain, observe=not settings.simulate)],
        executor=executor_for(settings),
    )


defs = build_definitions()
