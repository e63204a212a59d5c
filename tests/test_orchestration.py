"""Automation and staleness of the inputs: the nightly automation conditions, the new-logs
sensor, and ``--stale`` seeing changed logs and a changed release (issue 17)."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path
from datetime import datetime, timedelta, timezone

import dagster as dg
import pytest

from r3_assets.definitions import build_definitions
from r3_assets.planning import observe_sources, stale_plan
from r3_assets.settings import Settings
from r3_ops.core.categories import PARTITION_KEYS
from r3_ops.logformat.writer import LogWriter
from r3_ops.sim.simulate import simulate

CROSS = "fmtc/crossroad/near_collision"
HIGHWAY = "highway/any/expert"
INGEST = "logs/point_clouds,logs/ego_states,logs/ground_truth"


def _settings(tmp_path, raw_folder=None, release=None) -> Settings:
    return Settings(data_root=str(tmp_path / "data"), raw_folder=raw_folder, preset="tiny",
                    seed=0, release_path=str(release or tmp_path / "release"), training="quick")


@pytest.fixture(scope="module")
def tiny_logs(tmp_path_factory):
    """The tiny preset's logs of two partitions (simulated once, copied by each test)."""
    root = tmp_path_factory.mktemp("tiny_logs")
    simulate("tiny", 0, root, partition_keys=[CROSS, HIGHWAY])
    return root


def _materialize(defs, instance, selection: str, partition: str | None) -> None:
    keys = [dg.AssetKey.from_user_string(k) for k in selection.split(",")]
    result = dg.materialize(list(defs.assets), selection=keys, instance=instance,
                            partition_key=partition, resources=defs.resources)
    assert result.success


def _planned(defs, instance, selection: str, partitions=None) -> set[str | None]:
    """Partitions of the stale-or-missing plan for ``selection`` after observing the inputs."""
    observe_sources(defs, instance)
    return {step.partition_key for step in stale_plan(defs, instance, selection, partitions)}


def _touch(path, seconds: float = 5.0) -> None:
    stat = path.stat()
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + int(seconds * 1e9)))


def _extra_log(path, name: str) -> None:
    """A finished log with expert highway metadata (the catalogue reads only the metadata)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with LogWriter(path, {"data_name": name, "data_type": "expert", "n_frames": 1,
                          "location": {"FMTC": False, "highway": True, "urban": False}}) as log:
        log.decision(1_700_000_000_000_000_000, 1)


def test_touching_adding_and_removing_logs_makes_exactly_those_partitions_stale(
        tmp_path, dagster_instance, tiny_logs):
    folder = tmp_path / "my_logs"
    shutil.copytree(tiny_logs, folder)
    empty = folder / "broken" / "empty.mcap"
    empty.parent.mkdir()
    empty.write_bytes(b"")
    os.utime(empty, (1_000_000_000, 1_000_000_000))  # long finished: quarantined, not pending
    defs = build_definitions(_settings(tmp_path, raw_folder=str(folder)))
    others = set(PARTITION_KEYS) - {CROSS, HIGHWAY}  # never built: missing
    assert _planned(defs, dagster_instance, INGEST) == set(PARTITION_KEYS)
    for key in (CROSS, HIGHWAY):  # the bad file stops neither
        _materialize(defs, dagster_instance, INGEST, key)
    assert _planned(defs, dagster_instance, INGEST) == others
    observation = _last_observation(dagster_instance, CROSS)
    assert observation.metadata["quarantined_files"].value == 1
    assert f"`{empty}`" in observation.metadata["quarantine"].value
    assert "empty file (0 bytes)" in observation.metadata["quarantine"].value

    cross_logs = sorted((folder / "fmtc/crossroad/near_collision").glob("*.mcap"))
    _touch(cross_logs[0])
    assert _planned(defs, dagster_instance, INGEST) == others | {CROSS}
    _materialize(defs, dagster_instance, INGEST, CROSS)
    assert _planned(defs, dagster_instance, INGEST) == others

    extra = folder / "mine" / "drive.mcap"
    _extra_log(extra, "expert_scenario_900")
    assert _planned(defs, dagster_instance, INGEST) == others | {HIGHWAY}
    extra.unlink()  # back to the logs it was built from: fresh again
    assert _planned(defs, dagster_instance, INGEST) == others

    for log in cross_logs:
        log.unlink()
    assert _planned(defs, dagster_instance, INGEST) == others | {CROSS}
    assert _last_observation(dagster_instance, CROSS).metadata["scenarios"].value == 0


def _last_observation(instance, partition: str) -> dg.AssetObservation:
    return instance.fetch_observations(
        dg.AssetRecordsFilter(asset_key=dg.AssetKey("raw_logs"), asset_partitions=[partition]),
        limit=1).records[0].asset_observation


def test_a_changed_release_makes_the_release_chain_stale(tmp_path, dagster_instance,
                                                        release_archive):
    release = tmp_path / "release"
    release.mkdir()
    subprocess.run(["tar", "-xzf", str(release_archive), "-C", str(release),
                    "dataset/abnormal/scenario_001", "dataset/abnormal/scenario_009"], check=True)
    defs = build_definitions(_settings(tmp_path, release=release))
    selection = "release/ego_states,release/tracks"
    key = next(s.partition_key for s in defs.resources["release_source"].open().scenarios())
    observe_sources(defs, dagster_instance)  # as `r3 materialize --stale` does before its runs
    _materialize(defs, dagster_instance, selection, key)
    assert _planned(defs, dagster_instance, selection) == set(PARTITION_KEYS) - {key}
    assert _planned(defs, dagster_instance, "release/*") == set(PARTITION_KEYS) | {None}
    # --partition restricts --stale to the named keys (and the fan-in they feed)
    assert _planned(defs, dagster_instance, selection, [key]) == set()
    assert _planned(defs, dagster_instance, selection, [CROSS, key]) == {CROSS} - {key}
    assert _planned(defs, dagster_instance, "release/*", [CROSS]) == {CROSS, None}
    with pytest.raises(ValueError, match="'nowhere/any/expert' is not a partition key"):
        _planned(defs, dagster_instance, selection, ["nowhere/any/expert"])
    _touch(release / "dataset/abnormal/scenario_009/data/000001.json")
    assert _planned(defs, dagster_instance, selection) == set(PARTITION_KEYS)
    _materialize(defs, dagster_instance, selection, key)
    assert key not in _planned(defs, dagster_instance, selection)
    # R3_RELEASE pointed at another release (here: a smaller extract elsewhere)
    other = tmp_path / "other_release"
    other.mkdir()
    subprocess.run(["tar", "-xzf", str(release_archive), "-C", str(other),
                    "dataset/abnormal/scenario_001"], check=True)
    moved = build_definitions(_settings(tmp_path, release=other))
    assert _planned(moved, dagster_instance, selection) == set(PARTITION_KEYS)


def test_nightly_automation_requests_the_missing_and_the_changed_partitions_at_the_cron_tick(
        tmp_path, dagster_instance, tiny_logs):
    folder = tmp_path / "my_logs"
    shutil.copytree(tiny_logs, folder)
    defs = build_definitions(_settings(tmp_path, raw_folder=str(folder)))
    sensor = defs.get_sensor_def("nightly_reprocessing")
    assert isinstance(sensor, dg.AutomationConditionSensorDefinition)
    assert sensor.default_status == dg.DefaultSensorStatus.STOPPED
    observe_sources(defs, dagster_instance)
    for key in (CROSS, HIGHWAY):
        _materialize(defs, dagster_instance, INGEST, key)
    point_clouds = dg.AssetKey(["logs", "point_clouds"])
    day = datetime(2026, 12, 13, tzinfo=timezone.utc)

    def evaluate(at: timedelta, cursor):
        return dg.evaluate_automation_conditions(defs, dagster_instance, cursor=cursor,
                                                 evaluation_time=day + at)

    result = evaluate(timedelta(hours=1), None)
    assert result.total_requested == 0  # before the nightly tick nothing runs
    _touch(sorted((folder / "fmtc/crossroad/near_collision").glob("*.mcap"))[0])
    observe_sources(defs, dagster_instance)  # e.g. the new_raw_logs sensor
    result = evaluate(timedelta(hours=1, minutes=30), result.cursor)
    assert result.total_requested == 0  # remembered, not run yet
    result = evaluate(timedelta(hours=2, seconds=30), result.cursor)
    assert result.get_requested_partitions(point_clouds) == set(PARTITION_KEYS) - {HIGHWAY}
    assert result.get_requested_partitions(dg.AssetKey(["logs", "models"])) == {None}
    result = evaluate(timedelta(hours=2, minutes=1), result.cursor)
    assert result.total_requested == 0  # once per night


def test_sensor_observes_the_folder_and_requests_runs_for_changed_partitions(
        tmp_path, dagster_instance, tiny_logs):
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

    shutil.copytree(tiny_logs / "fmtc/crossroad", folder / "fmtc/crossroad")
    recording = folder / "recorder" / "live.mcap"
    recording.parent.mkdir()
    recording.write_bytes(b"\x89MCAP0\r\n partial")  # still being written: waits
    result, cursor = tick(cursor)
    assert [r.partition_key for r in result.run_requests] == [CROSS]
    selection = {k.to_user_string() for k in result.run_requests[0].asset_selection}
    assert {"logs/point_clouds", "logs/tracks", "logs/features"} <= selection
    assert "raw_logs" not in selection  # observed by the sensor itself
    observed = {e.partition: e for e in result.asset_events}
    assert set(observed) == set(PARTITION_KEYS)
    assert observed[CROSS].metadata["scenarios"].value > 0
    assert "live.mcap" in observed[CROSS].metadata["being_written"].value

    result, cursor = tick(cursor)
    assert not result.run_requests  # nothing changed since

    bad = folder / "bad" / "unknown_flags.mcap"
    bad.parent.mkdir()
    with LogWriter(bad, {"data_name": "abnormal_scenario_950", "data_type": "abnormal",
                         "road": {"straight": True}, "hazard": {"meteor_strike": True}}) as log:
        log.decision(1_700_000_000_000_000_000, 1)
    result, cursor = tick(cursor)
    assert not result.run_requests  # quarantined, not a change of any partition

    for log in folder.rglob("*.mcap"):
        log.unlink()
    result, cursor = tick(cursor)
    assert [r.partition_key for r in result.run_requests] == [CROSS]


def test_after_a_plain_r3_materialize_nothing_is_stale(tmp_path, release_archive):
    """``r3 materialize`` observes the inputs before its runs as ``--stale`` does, so its
    outputs record the release's data version (unobserved, the next ``--stale`` reran the import
    and everything after it: a whole retraining after ``make demo``)."""
    home = tmp_path / "home"
    home.mkdir()
    repo = Path(__file__).resolve().parents[1]
    shutil.copy(repo / "deploy" / "dagster.yaml", home / "dagster.yaml")
    env = {**os.environ, "DAGSTER_HOME": str(home), "R3_DATA": str(tmp_path / "data"),
           "R3_RELEASE": str(release_archive), "R3_DEPLOYMENT": "local", "PYTHONPATH": str(repo)}
    command = [sys.executable, "-m", "r3_assets.runtime.cli", "materialize", "--select",
               "release/ego_states", "--partition", "unknown/any/expert"]
    first = subprocess.run(command, env=env, cwd=repo, capture_output=True, text=True)
    assert first.returncode == 0 and "release/ego_states" in first.stdout, first.stderr
    again = subprocess.run([*command, "--stale"], env=env, cwd=repo, capture_output=True,
                           text=True)
    assert again.returncode == 0, again.stderr
    assert "nothing is stale or missing" in again.stdout, again.stdout


def test_partition_runs_go_largest_first_by_preset_frames_or_log_bytes(tmp_path, tiny_logs):
    """The partition runs are planned longest first (LPT): by the preset's frames when simulating,
    by the bytes of each partition's logs in a user's folder; the unpartitioned run stays last."""
    from r3_assets.planning import Step, largest_first, partition_weights
    from r3_ops.sim.presets import preset_scenarios

    for preset in ("tiny", "paper"):
        weights = partition_weights(dataclasses.replace(_settings(tmp_path), preset=preset))
        frames = {key: sum(s.n_frames for s in preset_scenarios(preset) if s.partition_key == key)
                  for key in PARTITION_KEYS}
        assert weights == {key: float(n) for key, n in frames.items() if n}
    plan = [Step(key, ()) for key in PARTITION_KEYS] + [Step(None, ())]
    ordered = largest_first(plan, weights)
    assert [s.partition_key for s in ordered[:-1]] == sorted(PARTITION_KEYS, key=lambda k: -weights[k])
    assert ordered[-1].partition_key is None and len(ordered) == len(plan)
    assert largest_first(plan, {}) == plan                        # nothing known: plan order
    # a user's folder: two partitions' logs, the crossroad's made the larger
    folder = tmp_path / "raw"
    shutil.copytree(tiny_logs, folder)
    log = next((folder / CROSS).glob("*.mcap"))
    log.write_bytes(log.read_bytes() * 3)
    weights = partition_weights(_settings(tmp_path, raw_folder=str(folder)))
    assert set(weights) == {CROSS, HIGHWAY} and weights[CROSS] > weights[HIGHWAY] > 0
    assert weights[CROSS] == sum(p.stat().st_size for p in (folder / CROSS).glob("*.mcap"))
    ordered = largest_first([Step(HIGHWAY, ()), Step(CROSS, ()), Step(None, ())], weights)
    assert [s.partition_key for s in ordered] == [CROSS, HIGHWAY, None]
