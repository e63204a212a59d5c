"""Anomaly scores per test frame: MDN uncertainties, VAE reconstruction, ensemble, fusion, classical.

REFERENCE §7 and §8. Every score is "higher = more anomalous"; all are computed on inputs
normalised with the statistics stored in the :class:`r3_ops.learning.models.ModelSet`.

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
- ``ensemble_epistemic``, ``ensemble_aleatoric``, ``ensemble_pi_entropy``: the MDN scores above
  computed for each of the five ensemble members and averaged over them: the same uncertainty,
  with the noise of one training seed averaged out (deep-ensemble averaging).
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


import numpy as np
import polars as pl

from r3_ops.core.categories import CATEGORY_NAMES
from r3_ops.learning import features as feature_stage
from r3_ops.learning.uncertainty import SCORE_NAMES, rank_fusion

from r3_ops.learning.models import ModelSet

INDEX_COLUMNS: tuple[str, ...] = ("scenario", "frame", "partition_key", "is_expert", *CATEGORY_NAMES)
"""Leading columns of the scores table (as in ``features.Samples.index``)."""

FUSION_NAME = "fusion_5f"
"""Rank fusion of ``mdn_epistemic_5f`` and ``vae_reconstruction_1f``."""


def score_columns() -> list[str]:
    """The score column names of :func:`score_frames`, in table order."""
    return [f"{name}_{n}f" for name in SCORE_NAMES for n in (1, 5)] + [FUSION_NAME]


def score_frames(models: ModelSet, features: pl.DataFrame, protocol: str) -> pl.DataFrame:
    """Every score for the test frames of ``protocol``: expert test frames and all abnormal frames.

    Rows: frames that end a five-frame test window (``features.sample_arrays``); columns:
    :data:`INDEX_COLUMNS` then :func:`score_columns` (float64).
    """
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
