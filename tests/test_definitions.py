"""The Definitions load, validate with Dagster's CLI, and use one partitions definition."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from dagster import AssetKey, AssetSelection

from r3_assets.definitions import build_definitions
from r3_assets.partitions import categories
from r3_assets.settings import Settings
from r3_ops.core.categories import PARTITION_KEYS, partition_key

REPO = Path(__file__).resolve().parents[1]


def _settings(tmp_path) -> Settings:
    return Settings(data_root=str(tmp_path), raw_folder=None, preset="tiny", seed=0,
                    release_path=str(tmp_path / "release"), training="quick")


def test_dagster_validates_the_workspace(tmp_path):
    env = {**os.environ, "DAGSTER_HOME": str(tmp_path), "R3_DATA": str(tmp_path / "data")}
    (tmp_path / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    result = subprocess.run([str(Path(sys.executable).with_name("dagster")), "definitions",
                             "validate", "-w", "workspace.yaml"], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Validation successful" in result.stdout + result.stderr


def test_every_partitioned_asset_uses_the_one_category_partitioning(tmp_path):
    defs = build_definitions(_settings(tmp_path))
    graph = defs.resolve_asset_graph()
    partitioned = [graph.get(k).partitions_def for k in graph.get_all_asset_keys()
                   if graph.get(k).partitions_def is not None]
    assert len(partitioned) >= 10
    assert all(p == categories for p in partitioned)
    assert categories.get_partition_keys() == list(PARTITION_KEYS)


def test_both_chains_end_in_a_metric_table(tmp_path):
    defs = build_definitions(_settings(tmp_path))
    graph = defs.resolve_asset_graph()
    for source, start in (("logs", "raw_logs"), ("release", "release/tracks")):
        chain = AssetSelection.assets(AssetKey([source, "metric_table"])).upstream() \
            .resolve(graph)
        names = {k.to_user_string() for k in chain}
        assert start in names
        assert {f"{source}/features", f"{source}/models", f"{source}/scores"} <= names


def test_summary_maps_to_its_partition_key():
    expert = {"data_type": "expert", "location": {"highway": True, "urban": False, "FMTC": True}}
    assert partition_key(expert) == "fmtc/any/expert"
    assert partition_key({"data_type": "expert", "location": {}}) == "unknown/any/expert"
    abnormal = {"data_type": "abnormal", "road": {"straight": False, "cross": True},
                "hazard": {"near_collision": True, "unstable_driving": False}}
    assert partition_key(abnormal) == "fmtc/crossroad/near_collision"
    flattened = {"data_type": "abnormal", "road.straight": "true", "road.cross": "false",
                 "hazard.dangerous_lane_changing": "true", "hazard.near_collision": "true"}
    assert partition_key(flattened) == "fmtc/straight/dangerous_lane_changing+near_collision"
