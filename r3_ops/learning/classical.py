"""Classical novelty detectors beside the networks: IsolationForest and k-nearest-neighbour
distance (scikit-learn), fitted on normalised expert training inputs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.ensemble import IsolationForest
from sklearn.neighbors import NearestNeighbors


@dataclass
class ClassicalDetectors:
    """IsolationForest and k-nearest-neighbour distance fitted on normalised expert training inputs.

    Both are rebuilt deterministically from ``reference`` (the training inputs) and the seed, which
    is how :class:`r3_ops.learning.models.ModelSet` stores them (no pickles).
    """

    reference: np.ndarray
    n_neighbours: int = 5
    n_estimators: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        if len(self.reference) <= self.n_neighbours:
            raise ValueError(f"classical detectors: {len(self.reference)} training inputs; need more "
                             f"than n_neighbours={self.n_neighbours}")
        self._forest = IsolationForest(n_estimators=self.n_estimators, random_state=self.seed,
                                       n_jobs=1).fit(self.reference)
        self._neighbours = NearestNeighbors(n_neighbors=self.n_neighbours, algorithm="brute").fit(
            self.reference)

    def score(self, inputs: np.ndarray) -> dict[str, np.ndarray]:
        """``isolation_forest`` and ``knn_distance`` scores (float64, higher = more anomalous)."""
        forest = -self._forest.score_samples(inputs).astype(np.float64)
        distances, _ = self._neighbours.kneighbors(inputs)
        return {"isolation_forest": forest, "knn_distance": distances.mean(axis=1).astype(np.float64)}
