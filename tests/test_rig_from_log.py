"""The detector's rig comes from the log (issue 12): a simulated log whose LiDARs sit 1.9 m high
(a roof mount) instead of about 0.6 m is detected as well as the standard one, with no detector
parameter touched, because ``logs/object_lists`` configures the detector from the log's
``/tf_static``; assuming the standard mount height on it loses near vehicles."""

from __future__ import annotations

from dataclasses import replace
from types import MappingProxyType

import dagster as dg
import numpy as np
import polars as pl
import pytest

from r3_assets.assets.logs_chain import log_detection_config
from r3_assets.resources import RawLogs
from r3_ops.perception import detect, detection_quality, rigs
from r3_ops.sim.lidar import DEFAULT_RIG, SensorRig
from r3_ops.sim.presets import preset_scenarios
from r3_ops.sim.simulate import write_scenario
from r3_ops.sources.ingest import read_extrinsics, read_log

ROOF_M = 1.9
"""m, a roof mount (KITTI's HDL-64E sits 1.73 m above the ground, PandaSet's Pandar64 about
1.8 m): three times the project's 0.58-0.62 m."""
KEY = "urban/any/expert"


def _mounted_at(height_m: float) -> SensorRig:
    mounts = {}
    for name, pose in DEFAULT_RIG.mounts.items():
        moved = np.array(pose, dtype=np.float64)
        moved[2, 3] = height_m
        mounts[name] = moved
    return SensorRig(body=DEFAULT_RIG.body, mounts=MappingProxyType(mounts))


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """One 15-frame urban drive, simulated with the standard and with the roof mount (same
    traffic: same scenario and seed)."""
    spec = replace(next(s for s in preset_scenarios("tiny") if s.partition_key == KEY),
                   n_frames=15)
    paths = {}
    for name, rig in (("standard", DEFAULT_RIG), ("roof", _mounted_at(ROOF_M))):
        folder = tmp_path_factory.mktemp(name)
        paths[name] = write_scenario(spec, 0, folder / KEY / f"{spec.name}.mcap", "tiny", rig=rig)
    return spec.name, paths


def _quality(path, config) -> dict[str, dict[str, float]]:
    """Precision and recall (centre matching) per range bin, and within 30 m."""
    points, _, truth, _ = read_log(path)
    points, truth = pl.from_arrow(points), pl.from_arrow(truth)
    counts = detection_quality.scenario_counts(pl.from_arrow(detect.detect(points, config)),
                                               truth, [points])
    counts = counts.filter(pl.col("matching") == "centre")
    near = detection_quality.quality_by(counts.filter(pl.col("range_bin") != "30-50"),
                                        ["matching"]).with_columns(range_bin=pl.lit("0-30"))
    table = pl.concat([detection_quality.quality_by(counts, ["matching", "range_bin"]), near],
                      how="diagonal_relaxed")
    return {row["range_bin"]: row for row in table.iter_rows(named=True)}


def test_the_rig_read_from_tf_static_is_where_the_simulator_mounted_the_sensors(logs):
    _, paths = logs
    for name, height in (("standard", 0.6067), ("roof", ROOF_M)):
        rig = rigs.log_rig(read_extrinsics(paths[name]))
        assert rig.sensor_height_m == pytest.approx(height, abs=1e-3)
        assert {s.model.name for s in rig.sensors} == {"VLP-16 Hi-Res"}
        assert rig.body == DEFAULT_RIG.body


@pytest.fixture(scope="module")
def more_logs(tmp_path_factory):
    """The same drive at seeds 1 and 2 (other streets and traffic), both mounts."""
    spec = replace(next(s for s in preset_scenarios("tiny") if s.partition_key == KEY),
                   n_frames=15)
    out = {}
    for seed in (1, 2):
        for name, rig in (("standard", DEFAULT_RIG), ("roof", _mounted_at(ROOF_M))):
            folder = tmp_path_factory.mktemp(f"{name}{seed}")
            out[seed, name] = write_scenario(spec, seed, folder / KEY / f"{spec.name}.mcap", "tiny", rig=rig)
    return out


def _pooled(rows: list[dict]) -> dict[str, float]:
    tp, fp, fn = (sum(r[k] for r in rows) for k in ("tp", "fp", "fn"))
    return {"tp": tp, "fp": fp, "fn": fn, "recall": tp / max(tp + fn, 1), "precision": tp / max(tp + fp, 1)}


def test_a_roof_mounted_rig_is_detected_as_well_without_touching_a_parameter(logs, more_logs):
    """Pooled over three streets (seeds 0, 1, 2): seed 0's street alone puts two parked cars
    under low tree crowns that the roof sensors see joined to them (recall 0.87 there)."""
    scenario, paths = logs
    every = {(0, name): path for name, path in paths.items()} | more_logs
    results: dict[str, list] = {"standard": [], "roof": []}
    assumed, roof_near = [], []
    for (seed, name), path in sorted(every.items()):
        raw = RawLogs(folder=str(path.parents[3]), simulate=False)
        found = {log.scenario: log for log in raw.logs_for(KEY)}
        config, described = log_detection_config(found, scenario, detect.DEFAULT, "test")
        assert described["sensor_height_m"] == pytest.approx(
            rigs.log_rig(read_extrinsics(path)).sensor_height_m, abs=1e-3)
        quality = _quality(path, config)
        results[name].append(quality["0-30"])
        if name == "roof":
            roof_near.append(quality["0-15"])
            # the same log with the standard mount height assumed: near vehicles are lost
            assumed.append(_quality(path, detect.DEFAULT)["0-15"])
    roof, standard = _pooled(results["roof"]), _pooled(results["standard"])
    assert roof["recall"] >= 0.9 and roof["precision"] >= 0.85, roof
    assert roof["recall"] >= standard["recall"] - 0.05, (roof, standard)
    assert _pooled(assumed)["recall"] < _pooled(roof_near)["recall"] - 0.1, (assumed, roof_near)


def test_a_scenario_without_its_raw_log_is_named(logs, tmp_path):
    scenario, _ = logs
    with pytest.raises(ValueError, match=f"{scenario}.*no raw log.*tf_static"):
        log_detection_config(
            {log.scenario: log for log in RawLogs(folder=str(tmp_path), simulate=False)
             .logs_for(KEY)}, scenario, detect.DEFAULT, "logs/object_lists")


OTHER_CAR = """
# a van with three HDL-32E (written by its owner: models and body; the poses come from the logs)
name = "test_van_hdl32e"
frame = "base_link"
ground_z_m = 0.0
sources = []
vehicle_categories = ["car", "suv", "truck"]
body_m = [-1.0, 4.2, -1.0, 1.0, -0.2, 2.1]

[[sensor]]
name = "front_left"
model = "HDL-32E"
position_m = [0.0, 0.0, 0.0]

[[sensor]]
name = "front_right"
model = "HDL-32E"
position_m = [0.0, 0.0, 0.0]

[[sensor]]
name = "rear"
model = "HDL-32E"
position_m = [0.0, 0.0, 0.0]
"""


def test_another_cars_rig_file_gives_the_detector_its_sensor_models_and_body(logs, tmp_path,
                                                                             monkeypatch):
    """``R3_RIG`` names the recording car: the detector takes its sensors' beam layout and its
    body from that file, the poses still from each log's ``/tf_static``, and detection's code
    version changes with the file (its partitions rerun)."""
    from r3_assets.definitions import build_definitions
    from r3_assets.settings import load_settings

    scenario, paths = logs
    rig_file = tmp_path / "van.toml"
    rig_file.write_text(OTHER_CAR)
    raw = RawLogs(folder=str(paths["roof"].parents[3]), simulate=False, rig_file=str(rig_file))
    found = {log.scenario: log for log in raw.logs_for(KEY)}
    config, described = log_detection_config(found, scenario, detect.DEFAULT, "test",
                                              raw.rig_file)
    standard, _ = log_detection_config(found, scenario, detect.DEFAULT, "test")
    assert described["rig"] == "test_van_hdl32e"
    assert described["models"] == dict.fromkeys(("front_left", "front_right", "rear"), "HDL-32E")
    assert described["sensor_height_m"] == pytest.approx(ROOF_M, abs=1e-3)  # from /tf_static
    assert config.elevations_deg != standard.elevations_deg
    assert min(config.elevations_deg) == pytest.approx(-30.67)
    assert config.ego_body == (-1.0, 4.2, -1.0, 1.0, -0.2, 2.1)

    def object_lists_version(**env: str) -> str:
        for name in ("R3_RIG",):
            monkeypatch.delenv(name, raising=False)
        for name, value in env.items():
            monkeypatch.setenv(name, value)
        defs = build_definitions(load_settings())
        return defs.resolve_assets_def(["logs", "object_lists"]).code_versions_by_key[
            dg.AssetKey(["logs", "object_lists"])]

    assert object_lists_version(R3_RIG=str(rig_file)) != object_lists_version()
    monkeypatch.setenv("R3_RIG", str(tmp_path / "missing.toml"))
    with pytest.raises(ValueError, match="R3_RIG=.*missing.toml.*no such rig file"):
        load_settings()
