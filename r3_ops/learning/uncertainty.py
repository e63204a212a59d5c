"""Uncertainty and novelty formulas: MDN epistemic / aleatoric / pi-entropy, ensemble spread,
reconstruction error, rank fusion. Arrays in, float64 arrays out; definitions in
:mod:`r3_ops.learning.scores`' docstring (REFERENCE §7 and §8).
"""

from __future__ import annotations

import numpy as np
from scipy.stats import rankdata

SCORE_NAMES: tuple[str, ...] = (
    "mdn_epistemic", "mdn_aleatoric", "mdn_pi_entropy", "vae_reconstruction",
    "ensemble_disagreement", "isolation_forest", "knn_distance",
)
"""Per-model scores, each computed for 1 and 5 frames (columns ``<name>_1f``, ``<name>_5f``)."""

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
