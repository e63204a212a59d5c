"""Training the vehicle classifier (:mod:`r3_ops.perception.vehicle_classifier`) on simulated streets only.

Data: the ``small`` preset's scenarios at a training seed of their own (:data:`TRAINING_SEED`,
not the pipeline's default seed 0, so the pipeline's own detection quality is measured on streets
the trees never saw), cast by :func:`r3_ops.sim.rig_sweeps.rig_sweeps` from each rig of
:data:`TRAINING_RIGS`: the project's three low VLP-16 Hi-Res and roof-mounted sensors of the
catalogue (:data:`r3_ops.perception.rigs.SENSOR_MODELS`) at roof heights of common research cars
(KITTI's 1.73 m; 1.8-2.0 m for a sensor on a roof rack over a 1.45-1.6 m car). Every candidate the
detector fits (before its rules) is one sample; it is a vehicle when its box centre lies within
``match_m`` of a vehicle's ground-truth centre (any of the eight classes, parked or not), as the
recorded sources are scored (``r3 evaluate-lidar``: centre within 2 m).

Model: scikit-learn's ``GradientBoostingClassifier`` (log-loss, shallow trees, fixed
``random_state``), exported node by node into a :class:`~r3_ops.perception.vehicle_classifier.TreeEnsemble`.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np

from r3_ops.config.sim import VLP16_HIRES as SIM_VLP16_HIRES
from r3_ops.core.categories import VEHICLE_CLASSES
from r3_ops.perception import rigs
from r3_ops.perception.detect import DEFAULT, DetectionConfig, detect_frame, rig_config
from r3_ops.perception.vehicle_classifier import FEATURES, TreeEnsemble, candidate_features
from r3_ops.sim.lidar import DEFAULT_RIG, mount_pose
from r3_ops.sim.presets import preset_scenarios
from r3_ops.sim.rig_sweeps import SimulatedSensor, rig_sweeps

TRAINING_SEED = 7
"""Simulator seed of the training streets (the pipeline's default is 0)."""

VALIDATION_SEED = 8
"""Simulator seed of the streets the threshold is chosen on (neither trained on nor the pipeline's)."""


@dataclass(frozen=True)
class TrainingRig:
    """A rig to cast the training streets from: one sensor model at a position on the ego car
    (``x`` forward of the rear axle, ``z`` above the ground, m), or the project's own rig."""

    model: str
    x_m: float = 1.35
    z_m: float = 1.9

    @property
    def name(self) -> str:
        return "project (3 x VLP-16 Hi-Res)" if self.model == "project" else f"{self.model} at {self.z_m:g} m"


TRAINING_RIGS: tuple[TrainingRig, ...] = (
    TrainingRig("project"),
    TrainingRig("HDL-64E", z_m=1.73),       # KITTI: HDL-64E 1.73 m above the road
    TrainingRig("Pandar64", z_m=1.95),
    TrainingRig("Pandar40M", z_m=1.85),
    TrainingRig("Pandar40P", z_m=1.8),
    TrainingRig("VLP-32C", z_m=1.9),
    TrainingRig("HDL-32E", z_m=2.0),
    TrainingRig("OS1-64", z_m=1.8),
    TrainingRig("OS1-128", z_m=1.9),
    TrainingRig("VLP-16", z_m=1.9),
)
"""The rigs the training streets are cast from: every scenario by the project's rig (the first) and
by one roof rig (scenario i by roof rig i mod 9)."""


@dataclass(frozen=True)
class ClassifierTraining:
    """What :func:`train` does."""

    version: str = "1"
    preset: str = "small"
    seed: int = TRAINING_SEED
    validation_seed: int = VALIDATION_SEED
    max_vehicle_loss: float = 0.02
    """The threshold is the largest vehicle probability that drops at most this share of the
    validation streets' vehicles the rules keep."""
    every: int = 5
    """Every how many frames of a scenario one is cast."""
    match_m: float = 2.0
    rule_kept_only: bool = True
    """Fit on the candidates the rules keep (what the classifier then judges), not all of them."""
    trees: int = 200
    depth: int = 4
    learning_rate: float = 0.1
    subsample: float = 0.8
    random_state: int = 0


TRAINING = ClassifierTraining()


def rig_sensors(rig: TrainingRig) -> tuple[list[SimulatedSensor], tuple[float, ...], rigs.Rig]:
    """The simulator's sensors and ego body box for :func:`~r3_ops.sim.rig_sweeps.rig_sweeps`,
    and the detector's rig (:func:`~r3_ops.perception.detect.rig_config`), of ``rig``."""
    body = DEFAULT_RIG.body
    if rig.model == "project":
        sensors = [SimulatedSensor(SIM_VLP16_HIRES, pose) for pose in DEFAULT_RIG.mounts.values()]
        return sensors, body, rigs.load_rig(rigs.PROJECT_RIG_FILE)
    model = rigs.sensor_model(rig.model)
    lidar = replace(SIM_VLP16_HIRES, elevations_deg=tuple(model.elevations_deg),
                    max_range_m=min(model.max_range_m, SIM_VLP16_HIRES.max_range_m * 1.2))
    sensors = [SimulatedSensor(lidar, mount_pose(rig.x_m, 0.0, rig.z_m, 0.0))]
    # the roof sensor sees over the body; its own roof (up to just below the sensor) is filtered
    roof_body = (*body[:5], rig.z_m - 0.15)
    return sensors, body, rigs.Rig(rig.model, "base_link", 0.0,
                                   (rigs.MountedSensor("roof", model, (rig.x_m, 0.0, rig.z_m)),),
                                   body=roof_body)


def training_samples(config: ClassifierTraining = TRAINING, detection: DetectionConfig = DEFAULT,
                     progress: Callable[[str], None] | None = None,
                     scenarios: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Features ``x`` (n, F), labels ``y`` (n,) bool, ``kept`` (n,) whether the rules keep the
    candidate, ``rig`` (n,) index into
    :data:`TRAINING_RIGS` and ``frame`` (n,) running frame number, of every candidate of the
    training streets (only the named ``scenarios`` when given)."""
    detection = replace(detection, vehicle=replace(detection.vehicle, min_vehicle_probability=0.0))
    specs = preset_scenarios(config.preset)
    if scenarios is not None:
        specs = [s for s in specs if s.name in set(scenarios)]
    xs, ys, kept, rig_of, frame_of = [], [], [], [], []
    frames = 0
    for i, spec in enumerate(specs):
        for r in (0, 1 + i % (len(TRAINING_RIGS) - 1)):
            sensors, body, rig = rig_sensors(TRAINING_RIGS[r])
            detector = rig_config(rig, detection)
            started, n_before = time.perf_counter(), len(ys)
            for rf in rig_sweeps(spec, config.seed, sensors, body, config.every):
                diagnostics: dict[str, np.ndarray] = {}
                detect_frame(rf.points, detector, diagnostics=diagnostics)
                if not diagnostics or diagnostics["cx"].size == 0:
                    continue
                truth = rf.ground_truth
                vehicle = np.isin(np.asarray(truth["vehicle_class"], dtype=str), VEHICLE_CLASSES)
                gx, gy = truth["x"][vehicle], truth["y"][vehicle]
                cx, cy = diagnostics["cx"], diagnostics["cy"]
                near = (np.hypot(cx[:, None] - gx[None], cy[:, None] - gy[None]).min(axis=1)
                        if gx.size else np.full(cx.size, np.inf))
                xs.append(candidate_features(diagnostics, rig.sensor_height_m))
                ys.append(near <= config.match_m)
                kept.append(diagnostics["kept"].astype(bool))
                rig_of.append(np.full(cx.size, r))
                frame_of.append(np.full(cx.size, frames))
                frames += 1
            if progress is not None:
                progress(f"{spec.name} x {TRAINING_RIGS[r].name}: {len(ys) - n_before} frames, "
                         f"{time.perf_counter() - started:.1f} s")
    if not xs:
        raise ValueError("training_samples: the training streets gave no candidates")
    return {"x": np.vstack(xs), "y": np.concatenate(ys), "kept": np.concatenate(kept),
            "rig": np.concatenate(rig_of),
            "frame": np.concatenate(frame_of)}


def fit(samples: dict[str, np.ndarray], config: ClassifierTraining = TRAINING) -> TreeEnsemble:
    """Gradient-boosted trees on ``samples`` (:func:`training_samples`), exported."""
    import sklearn
    from sklearn.ensemble import GradientBoostingClassifier

    rows = samples["kept"] if config.rule_kept_only else np.ones(samples["y"].size, bool)
    x, y = samples["x"][rows], samples["y"][rows].astype(np.int64)
    if len(np.unique(y)) < 2:
        raise ValueError("fit: the samples hold only one class")
    model = GradientBoostingClassifier(n_estimators=config.trees, max_depth=config.depth,
                                       learning_rate=config.learning_rate, subsample=config.subsample,
                                       random_state=config.random_state).fit(x, y)
    prior = float(np.clip(y.mean(), 1e-6, 1 - 1e-6))
    feature, threshold, left, right, value, roots = [], [], [], [], [], []
    offset = 0
    for estimator in model.estimators_[:, 0]:
        tree = estimator.tree_
        roots.append(offset)
        leaf = tree.children_left < 0
        feature.append(np.where(leaf, -1, tree.feature))
        threshold.append(np.where(leaf, 0.0, tree.threshold))
        left.append(np.where(leaf, -1, tree.children_left + offset))
        right.append(np.where(leaf, -1, tree.children_right + offset))
        value.append(tree.value[:, 0, 0])
        offset += tree.node_count
    training = {"config": asdict(config), "rigs": [r.name for r in TRAINING_RIGS],
                "samples": int(y.size), "vehicles": int(y.sum()),
                "frames": int(np.unique(samples["frame"]).size),
                "scikit_learn": sklearn.__version__, "python": platform.python_version()}
    ensemble = TreeEnsemble(FEATURES, float(np.log(prior / (1 - prior))), config.learning_rate,
                            np.concatenate(feature).astype(np.int64), np.concatenate(threshold),
                            np.concatenate(left).astype(np.int64), np.concatenate(right).astype(np.int64),
                            np.concatenate(value), np.asarray(roots, np.int64), 0.0, training)
    check = ensemble.probability(x[:512])
    expected = model.predict_proba(x[:512])[:, 1]
    if not np.allclose(check, expected, atol=1e-9):
        raise RuntimeError("fit: the exported trees disagree with scikit-learn's "
                           f"(largest difference {np.abs(check - expected).max():.3g})")
    return ensemble


def choose_threshold(ensemble: TreeEnsemble, validation: dict[str, np.ndarray],
                     max_vehicle_loss: float) -> tuple[float, dict]:
    """The largest probability threshold that drops at most ``max_vehicle_loss`` of the vehicles
    the rules keep in ``validation`` (:func:`training_samples`), and what it does there per rig."""
    kept, vehicle = validation["kept"], validation["y"]
    if not (kept & vehicle).any():
        raise ValueError("choose_threshold: the validation streets hold no vehicle the rules keep")
    p = ensemble.probability(validation["x"])
    ranked = np.sort(p[kept & vehicle])
    threshold = float(ranked[int(np.floor(max_vehicle_loss * ranked.size))])
    report = {}
    for r, rig in enumerate(TRAINING_RIGS):
        mine = kept & (validation["rig"] == r)
        if not mine.any():
            continue
        passed = mine & (p >= threshold)
        report[rig.name] = {"vehicles": int((mine & vehicle).sum()), "vehicles_kept": int((passed & vehicle).sum()),
                            "others": int((mine & ~vehicle).sum()), "others_kept": int((passed & ~vehicle).sum())}
    return threshold, report


def train(config: ClassifierTraining = TRAINING, detection: DetectionConfig = DEFAULT,
          progress: Callable[[str], None] | None = None,
          scenarios: Sequence[str] | None = None) -> TreeEnsemble:
    """:func:`training_samples` of the training seed, :func:`fit`, then the threshold chosen on
    the validation seed's samples (:func:`choose_threshold`), recorded with the trees."""
    ensemble = fit(training_samples(config, detection, progress, scenarios), config)
    validation = training_samples(replace(config, seed=config.validation_seed), detection, progress, scenarios)
    threshold, report = choose_threshold(ensemble, validation, config.max_vehicle_loss)
    return replace(ensemble, min_probability=threshold,
                   training={**ensemble.training, "validation": report})


__all__ = ["TRAINING_SEED", "VALIDATION_SEED", "TrainingRig", "TRAINING_RIGS", "ClassifierTraining",
           "TRAINING", "rig_sensors", "training_samples", "fit", "choose_threshold", "train"]
