"""Schedules and sensors: the nightly schedule's run requests and the new-logs sensor."""

from __future__ import annotations

import shutil
from datetime import datetime, timezone

import dagster as dg

from r3_assets.definitions import build_definitions
from r3_assets.settings import Settings
from r3_ops.core.categories import PARTITION_KEYS
from r3_ops.sim.simulate import simulate


def _settings(tmp_path, raw_folder=None) -> Settings:
    return Settings(data_root=str(tmp_path / "data"), raw_folder=raw_folder, preset="tiny",
                    seed=0, release_path=str(tmp_path / "release"), training="quick")


def test_nightly_schedule_requests_every_missing_partition_once(tmp_path, dagster_instance):
    defs = build_definitions(_settings(tmp_path))
    schedule = defs.get_schedule_def("nightly_reprocessing")
    assert schedule.cron_schedule == "0 2 * * *"
    context = dg.build_schedule_context(
        instance=dagster_instance, repository_def=defs.get_repository_def(),
        scheduled_execution_time=datetime(2026, 12, 13, 2, 0, tzinfo=timezone.utc))
    requests = schedule.evaluate_tick(context).run_requests
    partitions = [r.partition_key for r in requests if r.partition_key]
    assert sorted(partitions) == sorted(PARTITION_KEYS)
    unpartitioned = [r for r in requests if not r.partition_key]
    assert len(unpartitioned) == 1
    names = {k.to_user_string() for k in unpartitioned[0].asset_selection}
    assert {"logs/metric_table", "release/metric_table", "logs/models"} <= names
    for request in requests:
        if request.partition_key:
            assert dg.AssetKey(["logs", "tracks"]) in request.asset_selection


def test_sensor_requests_runs_for_the_partitions_of_new_and_removed_logs(tmp_path,
                                                                         dagster_instance):
    folder = tmp_path / "my_logs"
    folder.mkdir()
    defs = build_definitions(_settings(tmp_path, raw_folder=str(folder)))
    sensor = defs.get_sensor_def("new_raw_logs")
    resources = {"raw": defs.resources["raw"]}

    def tick(cursor):
        context = dg.build_sensor_context(instance=dagster_instance, cursor=cursor,
                                          resources=resources,
                                          repository_def=defs.get_repository_def())
        result = sensor.evaluate_tick(context)
        return result, result.cursor

    result, cursor = tick(None)
    assert not result.run_requests  # empty folder

    staging = tmp_path / "sim"
    simulate("tiny", 0, staging, partition_keys=["fmtc/crossroad/near_collision"])
    shutil.copytree(staging, folder, dirs_exist_ok=True)
    result, cursor = tick(cursor)
    assert [r.partition_key for r in result.run_requests] == ["fmtc/crossroad/near_collision"]
    selection = {k.to_user_string() for k in result.run_requests[0].asset_selection}
    assert {"raw_logs", "logs/point_clouds", "logs/tracks", "logs/features"} <= selection

    result, cursor = tick(cursor)
    assert not result.run_requests  # nothing changed since

    for log in folder.rglob("*.mcap"):
        log.unlink()
    result, cursor = tick(cursor)
    assert [r.partition_key for r in result.run_requests] == ["fmtc/crossroad/near_collision"]
