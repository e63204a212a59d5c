"""The ``Definitions`` object: every asset, check, sensor and resource.

``build_definitions(settings)`` makes them for explicit settings (tests use temporary roots);
``defs`` is built from the environment (``r3_assets.settings``) for the UI and the CLI.
"""

from __future__ import annotations

from pathlib import Path

import dagster as dg

from r3_assets.assets.learning_chain import build_learning_assets, features_config
from r3_assets.assets.logs_chain import build_logs_assets
from r3_assets.assets.release_import import build_release_import, build_release_source
from r3_assets.automation import (build_new_logs_sensor, build_nightly_sensor, nightly_condition,
                                  observe_condition)
from r3_assets.assets.published_chain import build_published_assets
from r3_assets.checks import ingest_checks, learning_checks, perception_checks
from r3_assets.deployment import executor_for
from r3_assets.assets.raw_logs import build_raw_logs
from r3_assets.resources import Dataset, RawLogs, ReleaseSource, TableIOManager
from r3_assets.settings import Settings, load_settings
from r3_assets.stages import Stages, stages_for
from r3_ops.config.perception import PROJECT_RIG_FILE
from storage.io_managers import ArtefactIOManager
from storage.layout import DataRoot


def build_assets(settings: Settings, stages: Stages) -> list:
    """All asset definitions, in chain order, with their automation conditions (the observable
    inputs observed, everything else reprocessed, at the nightly cron tick)."""
    observe = observe_condition(settings.nightly_cron)
    nightly = nightly_condition(settings.nightly_cron)
    assets = [build_raw_logs(settings, observe if not settings.simulate else None),
              *build_logs_assets(stages, recording_rig(settings)), *build_learning_assets("logs", stages),
              build_release_source(observe), build_release_import(stages),
              *build_learning_assets("release", stages),
              *build_published_assets("release", stages, settings.paper_table_path)]
    return [a.with_attributes(automation_condition=nightly)
            if isinstance(a, dg.AssetsDefinition) and a.is_materializable else a
            for a in assets]


def build_checks(stages: Stages) -> list:
    """Every asset check."""
    return [*ingest_checks(), *perception_checks(),
            *learning_checks("logs", features_config("logs", stages).warmup_frames),
            *learning_checks("release", features_config("release", stages).warmup_frames)]


def recording_rig(settings: Settings) -> str:
    """The rig file of the car that recorded the raw logs: ``R3_RIG``, else the project's car."""
    return settings.rig_file or str(PROJECT_RIG_FILE)


def build_resources(settings: Settings) -> dict:
    root = settings.data_root
    raw_folder = settings.raw_folder or str(Path(DataRoot(root).raw_dir()))
    return {
        "io_manager": TableIOManager(root=root, allow_shrink=settings.allow_shrink),
        "artefact_io_manager": ArtefactIOManager(root=root),
        "raw": RawLogs(folder=raw_folder, simulate=settings.simulate, preset=settings.preset,
                       seed=settings.seed, rig_file=recording_rig(settings)),
        "release_source": ReleaseSource(path=settings.release_path),
        "dataset": Dataset(root=root, allow_shrink=settings.allow_shrink),
    }


def build_definitions(settings: Settings | None = None,
                      stages: Stages | None = None) -> dg.Definitions:
    """The pipeline's definitions for ``settings`` (default: from the environment) and the
    stage configs ``stages`` (default: :func:`~r3_assets.stages.stages_for` the settings)."""
    settings = settings or load_settings()
    stages = stages or stages_for(settings)
    assets = build_assets(settings, stages)

    def logs_chain() -> list[dg.AssetKey]:
        return [key for a in assets if isinstance(a, dg.AssetsDefinition) for key in a.keys
                if key.path[0] == "logs" and a.partitions_def is not None]

    resources = build_resources(settings)
    return dg.Definitions(
        assets=assets, asset_checks=build_checks(stages), resources=resources,
        sensors=[build_nightly_sensor(),
                 build_new_logs_sensor(logs_chain, observe=not settings.simulate)],
        executor=executor_for(settings),
    )


defs = build_definitions()
