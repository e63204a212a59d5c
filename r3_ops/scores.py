"""Anomaly scores per test frame: MDN uncertainties, VAE reconstruction, ensemble, fusion, classical.

SPEC sections 7 and 8. Every score is "higher = more anomalous"; all are computed on inputs
normalised with the statistics stored in the :class:`r3_ops.models.ModelSet`.

Score definitions (``D`` = 2 action dimensions, ``K`` mixture components, normalised action units):

- ``mdn_epistemic``: ``sum_j pi_j ||mu_j - sum_k pi_k mu_k||^2`` (summed over the action dims).
- ``mdn_aleatoric``: ``sum_j pi_j tr(Sigma_j)`` (diagonal variances summed over the action dims).
- ``mdn_pi_entropy``: ``- sum_j pi_j log pi_j``.
- baseline scoring (``TrainingConfig(baseline=True)``, the authors' public experiment code): the
  mixture weights are first flattened as ``pi' = softmax(0.1 * pi)`` (applied to the weights
  themselves, as the code does), epistemic and aleatoric are taken per action dimension, square
  rooted, and the maximum over the two dimensions is the score; the entropy uses ``pi'``.
- ``vae_reconstruction``: mean squared error between the normalised model input (the 33-d state, or
  the 173-d five-frame window) and its reconstruction decoded from the posterior mean ``z = mu(x)``
  (deterministic; no sampling at scoring time).
- ``ensemble_disagreement``: five MDNs trained from different seeds (and different minibatch
  orders); each member's predictive mean ``m_i = sum_k pi_ik mu_ik``; the score is the spread of the
  members' means, ``(1/M) sum_i ||m_i - (1/M) sum_l m_l||^2`` (the deep-ensemble epistemic term).
- ``isolation_forest``: ``-IsolationForest.score_samples`` (scikit-learn), fitted on the normalised
  expert training inputs.
- ``knn_distance``: mean Euclidean distance to the ``k`` nearest normalised expert training inputs
  (scikit-learn ``NearestNeighbors``, exact brute-force search, k = ``TrainingConfig.knn_neighbours``).
- ``fusion`` (reported with frames = 5): the combination the paper recommends, 5-frame epistemic
  with 1-frame reconstruction. Each of the two scores is replaced by its rank among the scored
  frames, divided by the number of frames (average rank for ties, so values in (0, 1]); the fusion
  is the mean of the two normalised ranks. Ranking is transductive over the scored set (expert test
  plus abnormal frames) but uses no labels; it makes the two scores' different scales comparable.

Frames: every row of :func:`score_frames` is a frame that ends a five-frame window (the test
samples of ``features.sample_arrays(..., n_frames=5, split="test")``); its 1-frame scores are those
of the same frame's single-frame sample, so 1- and 5-frame rows cover exactly the same frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import polars as pl
from scipy.stats import rankdata
from sklearn.ensemble import IsolationForest
from sklearn.neighbors import NearestNeighbors

from r3_ops.categories import CATEGORY_NAMES

if TYPE_CHECKING:
    from r3_ops.models import ModelSet

INDEX_COLUMNS: tuple[str, ...] = ("scenario", "frame", "partition_key", "is_expert", *CATEGORY_NAMES)
"""Leading columns of the scores table (as in ``features.Samples.index``)."""

SCORE_NAMES: tuple[str, ...] = (
    "mdn_epistemic", "mdn_aleatoric", "mdn_pi_entropy", "vae_reconstruction",
    "ensemble_disagreement", "isolation_forest", "knn_distance",
)
"""Per-model scores, each computed for 1 and 5 frames (columns ``<name>_1f``, ``<name>_5f``)."""

FUSION_NAME = "fusion_5f"
"""Rank fusion of ``mdn_epistemic_5f`` and ``vae_reconstruction_1f``."""


def score_columns() -> list[str]:
    """The score column names of :func:`score_frames`, in table order."""
    return [f"{name}_{n}f" for name in SCORE_NAMES for n in (1, 5)] + [FUSION_NAME]


def mixture_scores(pi: np.ndarray, mu: np.ndarray, variance: np.ndarray,
                   baseline: bool = False) -> dict[str, np.ndarray]:
    """Epistemic, aleatoric and pi-entropy scores of a diagonal Gaussian mixture.

    ``pi``: (n, K) mixture weights; ``mu`` and ``variance``: (n, K, D). Returns float64 arrays (n,)
    under the keys ``mdn_epistemic``, ``mdn_aleatoric``, ``mdn_pi_entropy``. ``baseline`` switches to
    the public baseline's scoring (module docstring).
    """
    pi = np.asarray(pi, dtype=np.float64)
    mu = np.asarray(mu, dtype=np.float64)
    variance = np.asarray(variance, dtype=np.float64)
    if baseline:
        logits = 0.1 * pi
        logits -= logits.max(axis=1, keepdims=True)
        pi = np.exp(logits)
        pi /= pi.sum(axis=1, keepdims=True)
    weights = pi[:, :, None]
    mean = np.sum(weights * mu, axis=1, keepdims=True)                 # (n, 1, D)
    epistemic_per_dim = np.sum(weights * (mu - mean) ** 2, axis=1)      # (n, D)
    aleatoric_per_dim = np.sum(weights * variance, axis=1)              # (n, D)
    entropy = -np.sum(pi * np.log(np.clip(pi, 1e-30, None)), axis=1)
    if baseline:
        epistemic = np.sqrt(epistemic_per_dim).max(axis=1)
        aleatoric = np.sqrt(aleatoric_per_dim).max(axis=1)
    else:
        epistemic = epistemic_per_dim.sum(axis=1)
        aleatoric = aleatoric_per_dim.sum(axis=1)
    return {"mdn_epistemic": epistemic, "mdn_aleatoric": aleatoric, "mdn_pi_entropy": entropy}


def ensemble_disagreement(member_means: np.ndarray) -> np.ndarray:
    """Spread of ensemble members' predictive means: ``member_means`` (M, n, D) -> (n,)."""
    means = np.asarray(member_means, dtype=np.float64)
    centre = means.mean(axis=0, keepdims=True)
    return np.sum((means - centre) ** 2, axis=2).mean(axis=0)


def reconstruction_error(inputs: np.ndarray, reconstructions: np.ndarray) -> np.ndarray:
    """Mean squared error per row between normalised inputs and reconstructions: (n, d) -> (n,)."""
    difference = np.asarray(inputs, dtype=np.float64) - np.asarray(reconstructions, dtype=np.float64)
    return np.mean(difference ** 2, axis=1)


def rank_fusion(*scores: np.ndarray) -> np.ndarray:
    """Mean of rank-normalised scores (average rank / n, in (0, 1]); all arrays of length n."""
    if not scores:
        raise ValueError("rank_fusion needs at least one score")
    n = len(scores[0])
    if any(len(s) != n for s in scores):
        raise ValueError(f"rank_fusion: scores of different lengths {[len(s) for s in scores]}")
    return np.mean([rankdata(s, method="average") / n for s in scores], axis=0)


@dataclass
class ClassicalDetectors:
    """IsolationForest and k-nearest-neighbour distance fitted on normalised expert training inputs.

    Both are rebuilt deterministically from ``reference`` (the training inputs) and the seed, which
    is how :class:`r3_ops.models.ModelSet` stores them (no pickles).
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


def score_frames(models: ModelSet, features: pl.DataFrame, protocol: str) -> pl.DataFrame:
    """Every score for the test frames of ``protocol``: expert test frames and all abnormal frames.

    Rows: frames that end a five-frame test window (``features.sample_arrays``); columns:
    :data:`INDEX_COLUMNS` then :func:`score_columns` (float64).
    """
    from r3_ops import features as feature_stage

    if protocol != models.protocol:
        raise ValueError(f"score_frames: models were trained for protocol {models.protocol!r}, "
                         f"asked to score protocol {protocol!r}")
    window = feature_stage.sample_arrays(features, 5, protocol, "test")
    single = feature_stage.sample_arrays(features, 1, protocol, "test")
    if len(window.inputs) == 0:
        raise ValueError(f"score_frames: protocol {protocol!r} has no five-frame test windows")
    keys = window.index.select("scenario", "frame").with_row_index("window_row")
    rows = (single.index.select("scenario", "frame").with_row_index("single_row")
            .join(keys, on=["scenario", "frame"], how="inner").sort("window_row"))
    if len(rows) != len(keys):
        missing = keys.join(rows, on=["scenario", "frame"], how="anti").head(3).rows()
        raise ValueError(f"score_frames: frames {missing} end a five-frame window but have no "
                         f"single-frame test sample")
    single_inputs = single.inputs[rows["single_row"].to_numpy()]
    return scores_table(models, window.index, single_inputs, window.inputs)


def scores_table(models: ModelSet, index: pl.DataFrame, single_inputs: np.ndarray,
                 window_inputs: np.ndarray) -> pl.DataFrame:
    """The scores table for given raw (unnormalised) inputs of the same frames.

    ``index``: one row per frame with :data:`INDEX_COLUMNS`; ``single_inputs`` (n, 33) and
    ``window_inputs`` (n, 173) the frame's single-frame state and five-frame window.
    """
    if not (len(index) == len(single_inputs) == len(window_inputs)):
        raise ValueError(f"scores_table: {len(index)} index rows, {len(single_inputs)} single-frame "
                         f"and {len(window_inputs)} five-frame inputs; expected equal counts")
    missing = [c for c in INDEX_COLUMNS if c not in index.columns]
    if missing:
        raise ValueError(f"scores_table: index lacks columns {missing}")
    by_frames = {1: models.score_inputs(1, single_inputs), 5: models.score_inputs(5, window_inputs)}
    columns = {f"{name}_{n}f": by_frames[n][name] for name in SCORE_NAMES for n in (1, 5)}
    columns[FUSION_NAME] = rank_fusion(by_frames[5]["mdn_epistemic"], by_frames[1]["vae_reconstruction"])
    return index.select(INDEX_COLUMNS).with_columns(
        [pl.Series(name, values, dtype=pl.Float64) for name, values in columns.items()])
