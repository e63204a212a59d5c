"""The learned vehicle decision (r3_ops.perception.vehicle_classifier, r3_ops.sim.vehicle_training)
and the simulator's other rigs (r3_ops.sim.rig_sweeps).

Real: the simulator casts real scenarios from roof sensors of the catalogue, the detector runs on
them, scikit-learn fits real trees at a small size. The shipped trees' effect on the recorded
sources is in test_lidar_eval.
"""

from __future__ import annotations

import json
from dataclasses import asdict, replace

import numpy as np
import pytest

from r3_ops.core.categories import VEHICLE_CLASSES
from r3_ops.perception import vehicle_classifier
from r3_ops.perception.detect import DEFAULT, detect_frame, rig_config
from r3_ops.perception.rigs import sensor_model
from r3_ops.perception.vehicle_classifier import FEATURES, SHIPPED, TreeEnsemble
from r3_ops.sim import vehicle_training
from r3_ops.sim.presets import preset_scenarios
from r3_ops.sim.rig_sweeps import rig_sweeps

SCENARIOS = ("expert_scenario_002", "abnormal_scenario_001")
"""Two tiny scenarios: a straight FMTC expert drive and an abnormal clip."""


def _spec(name: str, preset: str = "tiny"):
    return next(s for s in preset_scenarios(preset) if s.name == name)


@pytest.fixture(scope="module")
def samples():
    config = replace(vehicle_training.TRAINING, preset="tiny", every=4)
    return vehicle_training.training_samples(config, scenarios=SCENARIOS)


@pytest.mark.parametrize("model", ["HDL-64E", "Pandar40M", "VLP-16"])
def test_a_roof_sensor_sees_the_street_from_its_height(model):
    rig = vehicle_training.TrainingRig(model, z_m=1.85)
    sensors, body, detector_rig = vehicle_training.rig_sensors(rig)
    frames = list(rig_sweeps(_spec("expert_scenario_002"), 3, sensors, body, every=10))
    again = list(rig_sweeps(_spec("expert_scenario_002"), 3, sensors, body, every=10))
    assert len(frames) >= 2 and [f.frame for f in frames] == [f.frame for f in again]
    for frame, same in zip(frames, again):
        np.testing.assert_array_equal(frame.points, same.points)   # seeded: the same points
        z = frame.points[:, 2]
        ground = np.abs(z) < 0.3
        assert ground.mean() > 0.3                                 # base_link: the road at z ~ 0
        assert z.max() < 1.85 + 20.0 and np.isfinite(frame.points).all()
        r = np.hypot(frame.points[:, 0] - 1.35, frame.points[:, 1])
        # nothing from the roof itself: the nearest ground ring is where the lowest beam lands
        lowest = min(sensor_model(model).elevations_deg)
        assert np.percentile(r[ground], 0.5) > 0.8 * 1.85 / np.tan(np.radians(-lowest))
    assert detector_rig.sensor_height_m == pytest.approx(1.85)


def test_every_vehicle_near_a_roof_sensor_returns_points():
    sensors, body, _ = vehicle_training.rig_sensors(vehicle_training.TrainingRig("HDL-64E", z_m=1.73))
    found = 0
    for frame in rig_sweeps(_spec("expert_scenario_002"), 0, sensors, body, every=5):
        t = frame.ground_truth
        vehicle = np.isin(np.asarray(t["vehicle_class"], dtype=str), VEHICLE_CLASSES)
        for x, y, yaw, length, width in zip(t["x"][vehicle], t["y"][vehicle], t["theta"][vehicle],
                                            t["l"][vehicle], t["w"][vehicle]):
            if not 3.0 < np.hypot(x, y) < 20.0:
                continue
            c, s = np.cos(yaw), np.sin(yaw)
            dx, dy = frame.points[:, 0] - x, frame.points[:, 1] - y
            inside = (np.abs(c * dx + s * dy) <= length / 2 + 0.1) & (np.abs(-s * dx + c * dy) <= width / 2 + 0.1) \
                & (frame.points[:, 2] > 0.3)
            found += 1
            assert inside.sum() >= 20, (frame.frame, x, y)
    assert found >= 1


def test_training_samples_cover_every_rig_and_both_classes(samples):
    x, y = samples["x"], samples["y"]
    assert x.shape == (y.size, len(FEATURES)) and np.isfinite(x).all()
    assert 0 < y.sum() < y.size
    assert set(np.unique(samples["rig"])) == {0, 1, 2}      # the project's rig and one roof rig each
    heights = x[:, FEATURES.index("sensor_height_m")]
    assert heights.min() == pytest.approx(0.607, abs=0.01) and heights.max() > 1.7


def test_exported_trees_are_scikit_learns_and_survive_json(samples):
    config = replace(vehicle_training.TRAINING, trees=30)
    ensemble = vehicle_training.fit(samples, config)         # fit() compares with predict_proba itself
    from sklearn.ensemble import GradientBoostingClassifier

    rows = samples["kept"]
    model = GradientBoostingClassifier(n_estimators=30, max_depth=config.depth, learning_rate=config.learning_rate,
                                       subsample=config.subsample, random_state=config.random_state)
    model.fit(samples["x"][rows], samples["y"][rows])
    np.testing.assert_allclose(ensemble.probability(samples["x"]), model.predict_proba(samples["x"])[:, 1],
                               atol=1e-12)
    again = TreeEnsemble.from_json(ensemble.to_json())
    np.testing.assert_array_equal(again.probability(samples["x"]), ensemble.probability(samples["x"]))
    assert ensemble.roots.size == 30 and ensemble.training["samples"] == int(rows.sum())


def test_a_broken_tree_file_is_refused_naming_the_file(tmp_path):
    bad = tmp_path / "trees.json"
    bad.write_text(json.dumps({"format": "r3-vehicle-trees-1", "features": list(FEATURES), "bias": 0.0,
                               "learning_rate": 0.1, "min_probability": 0.1, "roots": [0], "feature": [0], "threshold": [0.0],
                               "left": [5], "right": [6], "value": [0.0]}))
    with pytest.raises(ValueError, match="trees.json: a node points outside"):
        vehicle_classifier.load(bad)
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="trees.json: not a vehicle tree ensemble"):
        vehicle_classifier.load(str(bad))
    with pytest.raises(ValueError, match="missing.json: cannot read"):
        vehicle_classifier.load(tmp_path / "missing.json")


def test_the_shipped_trees_come_from_todays_training_recipe():
    """Changing the recipe (rigs, seed, trees) without retraining fails here:
    ``r3 train-vehicle-classifier`` rewrites the file."""
    shipped = vehicle_classifier.load(SHIPPED)
    assert shipped.features == FEATURES
    assert shipped.training["config"] == json.loads(json.dumps(asdict(vehicle_training.TRAINING)))
    assert shipped.training["rigs"] == [r.name for r in vehicle_training.TRAINING_RIGS]
    assert shipped.training["config"]["seed"] != 0          # not the pipeline's own streets
    assert shipped.roots.size == vehicle_training.TRAINING.trees


@pytest.mark.parametrize("seed", [0, 5])
def test_the_classifier_only_removes_objects_the_rules_keep(seed):
    sensors, body, rig = vehicle_training.rig_sensors(vehicle_training.TrainingRig("Pandar64", z_m=1.95))
    off = rig_config(rig, replace(DEFAULT, vehicle=replace(DEFAULT.vehicle, min_vehicle_probability=0.0)))
    on = rig_config(rig, DEFAULT)
    threshold = vehicle_classifier.load(SHIPPED).min_probability
    assert 0 < threshold < 0.5
    removed = 0
    for frame in rig_sweeps(_spec("abnormal_scenario_001"), seed, sensors, body, every=6):
        d_off, d_on = {}, {}
        a = detect_frame(frame.points, off, diagnostics=d_off)
        b = detect_frame(frame.points, on, diagnostics=d_on)
        assert np.all(d_on["kept"] <= d_off["kept"])
        assert np.all(d_on["vehicle_probability"][d_on["kept"]] >= threshold)
        assert set(zip(b["cx"].round(6), b["cy"].round(6))) <= set(zip(a["cx"].round(6), a["cy"].round(6)))
        removed += int(d_off["kept"].sum() - d_on["kept"].sum())
    assert removed >= 1          # the street's trees and walls give the rules objects the trees drop


def test_an_empty_road_gives_no_objects():
    objects = detect_frame(np.column_stack([np.random.default_rng(1).uniform(-30, 30, (2000, 2)),
                                            np.zeros(2000)]), DEFAULT)
    assert objects["cx"].size == 0


def test_training_picks_the_threshold_on_streets_of_another_seed():
    config = replace(vehicle_training.TRAINING, preset="tiny", every=6, trees=20, max_vehicle_loss=0.05)
    ensemble = vehicle_training.train(config, scenarios=SCENARIOS)
    report = ensemble.training["validation"]
    assert set(report) <= {r.name for r in vehicle_training.TRAINING_RIGS} and report
    vehicles = sum(r["vehicles"] for r in report.values())
    kept = sum(r["vehicles_kept"] for r in report.values())
    assert vehicles > 0 and kept >= (1 - config.max_vehicle_loss) * vehicles - 1
    assert 0 < ensemble.min_probability < 1
    validation = vehicle_training.training_samples(replace(config, seed=config.validation_seed),
                                                   scenarios=SCENARIOS)
    again, _ = vehicle_training.choose_threshold(ensemble, validation, config.max_vehicle_loss)
    assert again == ensemble.min_probability                      # seeded: the same streets, the same choice
    assert TreeEnsemble.from_json(ensemble.to_json()).min_probability == ensemble.min_probability
