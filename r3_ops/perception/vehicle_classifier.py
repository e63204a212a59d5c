"""The learned part of the vehicle decision (issue 12): is a candidate cluster a vehicle?

The rule filter (:func:`r3_ops.perception.detect.filter_vehicles`) keeps what has a vehicle's
size, height and shape; what still passes it on real streets is mostly bushes, tree bases, walls
and fences. A small gradient-boosted tree ensemble scores every candidate from the same
measurements the rules use (:data:`FEATURES`, one row per candidate, all from the detector's
diagnostics plus the rig's sensor height) and the detector drops those it gives a vehicle
probability below the threshold stored with the trees (chosen on simulated streets they were not
trained on; ``VehicleFilter.min_vehicle_probability`` overrides it, 0 switches the classifier off).

It is trained only on data the project makes itself: the simulator's streets cast from the
project's rig and from roof-mounted sensors of the rig catalogue (:mod:`r3_ops.sim.vehicle_training`,
``r3 train-vehicle-classifier``), never on the recorded sweeps it is judged on. The trees ship as
a JSON file (:data:`SHIPPED`) with how they were trained; its digest is part of the detection
stage's version, so new trees rebuild detection like any other parameter change. Evaluation
needs numpy and numba only (no scikit-learn, no pickle).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from r3_ops.config.perception import VehicleFilter

SHIPPED = VehicleFilter().classifier_file
"""The trained ensemble the detector uses."""

FEATURES: tuple[str, ...] = (
    "length_m", "width_m", "rms_m", "log_points", "bottom_m", "top_m", "bottom_gap_m", "range_m",
    "observed_long_m", "observed_short_m", "tall", "interior_fraction", "sensor_height_m")
"""Per candidate: fitted box length and width (m), outline fit RMS (m), log of its point count,
lowest and highest point above the local ground (m), lowest point minus the lowest height a laser
can see there (m), range (m), longer and shorter observed hull extent along the box axes (m),
tall flag (0/1), share of points deep inside the box, and the rig's sensor height above the
ground (m)."""

GAP_LIMIT_M = 5.0
"""``bottom_gap_m`` is clipped to +-this, m (no laser may see the ground there: infinite)."""


@dataclass(frozen=True)
class TreeEnsemble:
    """Binary gradient-boosted regression trees: probability = sigmoid(bias + rate * sum of leaves)."""

    features: tuple[str, ...]
    bias: float
    """Initial log-odds."""
    learning_rate: float
    feature: np.ndarray
    """(nodes,) int64 feature index per node, -1 at leaves; nodes of all trees concatenated."""
    threshold: np.ndarray
    """(nodes,) float64: go left when the feature is <= the threshold."""
    left: np.ndarray
    """(nodes,) int64 global index of the left child (-1 at leaves)."""
    right: np.ndarray
    """(nodes,) int64 global index of the right child (-1 at leaves)."""
    value: np.ndarray
    """(nodes,) float64 leaf values."""
    roots: np.ndarray
    """(trees,) int64 global index of each tree's root."""
    min_probability: float
    """The vehicle probability below which the detector drops an object (chosen on validation
    streets, :func:`r3_ops.sim.vehicle_training.train`)."""
    training: dict
    """How it was trained (rigs, scenarios, seeds, sample counts, library versions)."""

    def probability(self, x: np.ndarray) -> np.ndarray:
        """Vehicle probability (K,) of feature rows x (K, len(features))."""
        # the trees were grown on float32 features (scikit-learn's trees compare in float32)
        x = np.ascontiguousarray(np.asarray(x, dtype=np.float32), dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != len(self.features):
            raise ValueError(f"TreeEnsemble: expected (K, {len(self.features)}) features, got {x.shape}")
        return _probability(x, self.feature, self.threshold, self.left, self.right, self.value,
                            self.roots, self.bias, self.learning_rate)

    def to_json(self) -> str:
        return json.dumps({
            "format": "r3-vehicle-trees-1", "features": list(self.features), "bias": self.bias,
            "learning_rate": self.learning_rate, "min_probability": self.min_probability,
            "roots": self.roots.tolist(),
            "feature": self.feature.tolist(), "threshold": [float(t) for t in self.threshold],
            "left": self.left.tolist(), "right": self.right.tolist(),
            "value": [float(v) for v in self.value], "training": self.training}, indent=1) + "\n"

    @classmethod
    def from_json(cls, text: str, where: str = "vehicle classifier") -> TreeEnsemble:
        try:
            data = json.loads(text)
            if data.get("format") != "r3-vehicle-trees-1":
                raise ValueError(f"format {data.get('format')!r}, expected 'r3-vehicle-trees-1'")
            ensemble = cls(tuple(data["features"]), float(data["bias"]), float(data["learning_rate"]),
                           np.asarray(data["feature"], np.int64), np.asarray(data["threshold"], np.float64),
                           np.asarray(data["left"], np.int64), np.asarray(data["right"], np.int64),
                           np.asarray(data["value"], np.float64), np.asarray(data["roots"], np.int64),
                           float(data["min_probability"]), dict(data.get("training", {})))
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as error:
            raise ValueError(f"{where}: not a vehicle tree ensemble ({error})") from None
        n = ensemble.feature.size
        if not (ensemble.threshold.size == ensemble.left.size == ensemble.right.size
                == ensemble.value.size == n) or ensemble.roots.size == 0:
            raise ValueError(f"{where}: node arrays of different lengths or no trees")
        inner = ensemble.feature >= 0
        if (ensemble.feature[inner] >= len(ensemble.features)).any() \
                or (ensemble.left[inner] < 0).any() or (ensemble.left[inner] >= n).any() \
                or (ensemble.right[inner] < 0).any() or (ensemble.right[inner] >= n).any() \
                or (ensemble.roots < 0).any() or (ensemble.roots >= n).any():
            raise ValueError(f"{where}: a node points outside the ensemble")
        return ensemble


@njit(cache=True)
def _probability(x, feature, threshold, left, right, value, roots, bias, rate):
    out = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        total = 0.0
        for root in roots:
            node = root
            while feature[node] >= 0:
                node = left[node] if x[i, feature[node]] <= threshold[node] else right[node]
            total += value[node]
        out[i] = 1.0 / (1.0 + math.exp(-(bias + rate * total)))
    return out


@functools.lru_cache(maxsize=4)
def load(path: str | Path = SHIPPED) -> TreeEnsemble:
    """The ensemble in ``path`` (default: the shipped one), read once per process."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise ValueError(f"{path}: cannot read the vehicle classifier ({error.strerror})") from None
    ensemble = TreeEnsemble.from_json(text, str(path))
    if ensemble.features != FEATURES:
        raise ValueError(f"{path}: trained on features {list(ensemble.features)}, the detector "
                         f"computes {list(FEATURES)}; retrain (r3 train-vehicle-classifier)")
    return ensemble


def candidate_features(diagnostics: dict[str, np.ndarray], sensor_height_m: float) -> np.ndarray:
    """:data:`FEATURES` rows (K, F) of the candidates in ``diagnostics`` (as
    :func:`r3_ops.perception.detect.detect_frame` fills it)."""
    d = diagnostics
    along, across = np.asarray(d["observed_along_m"]), np.asarray(d["observed_across_m"])
    return np.column_stack([
        d["length"], d["width"], d["rms_m"], np.log(np.maximum(np.asarray(d["point_count"], float), 1.0)),
        d["bottom_m"], d["top_m"],
        np.clip(np.asarray(d["bottom_m"]) - np.asarray(d["lowest_visible_m"]), -GAP_LIMIT_M, GAP_LIMIT_M),
        d["range_m"], np.maximum(along, across), np.minimum(along, across),
        np.asarray(d["tall"], float), d["interior_fraction"],
        np.full(along.size, float(sensor_height_m))]).astype(np.float64)


__all__ = ["SHIPPED", "FEATURES", "GAP_LIMIT_M", "TreeEnsemble", "load", "candidate_features"]
