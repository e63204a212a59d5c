"""Uncertainty and novelty formulas: MDN epistemic / aleatoric / pi-entropy, ensemble spread and
members' mean uncertainties, reconstruction error, rank fusion, trailing means over frames.
Arrays in, float64 arrays out; definitions in :mod:`r3_ops.learning.scores`' docstring
(REFERENCE §7 and §8).
"""

from __future__ import annotations

import numpy as np

SCORE_NAMES: tuple[str, ...] = (
    "mdn_epistemic", "mdn_aleatoric", "mdn_pi_entropy", "vae_reconstruction",
    "ensemble_disagreement", "ensemble_epistemic", "ensemble_aleatoric", "ensemble_pi_entropy",
    "isolation_forest", "knn_distance",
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


def ensemble_mixture_scores(pi: np.ndarray, mu: np.ndarray, variance: np.ndarray,
                            baseline: bool = False) -> dict[str, np.ndarray]:
    """Each ensemble member's epistemic, aleatoric and pi-entropy scores
    (:func:`mixture_scores`), averaged over the members: ``pi`` (M, n, K), ``mu`` and
    ``variance`` (M, n, K, D). Keys ``ensemble_epistemic``, ``ensemble_aleatoric``,
    ``ensemble_pi_entropy``, float64 arrays (n,)."""
    pi = np.asarray(pi)
    if pi.ndim != 3 or np.shape(mu)[:3] != pi.shape or np.shape(variance) != np.shape(mu):
        raise ValueError(f"ensemble_mixture_scores: pi {pi.shape}, mu {np.shape(mu)}, variance "
                         f"{np.shape(variance)}; expected (M, n, K), (M, n, K, D), (M, n, K, D)")
    members = [mixture_scores(pi[m], mu[m], variance[m], baseline) for m in range(len(pi))]
    return {name.replace("mdn_", "ensemble_"): np.mean([scores[name] for scores in members], axis=0)
            for name in ("mdn_epistemic", "mdn_aleatoric", "mdn_pi_entropy")}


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
    from scipy.stats import rankdata  # keeps this module light for the Dagster definitions

    return np.mean([rankdata(s, method="average") / n for s in scores], axis=0)


class TrailingWindows:
    """Trailing windows over scored frames, for averaging a score over the last frames.

    A row's window holds the row and the rows just before it in time: the same ``scenario``,
    consecutive ``frame`` numbers (10 Hz in the release), at most ``window`` rows. A frame whose
    predecessor is not among the rows (the first scored frame of a scenario or block, a frame
    after a gap) starts a new run, so no window reaches across scenarios, blocks or gaps, and the
    first frames of a run average what there is. Causal: no row reads a later frame.
    """

    def __init__(self, scenario: np.ndarray, frame: np.ndarray) -> None:
        names, codes = np.unique(np.asarray(scenario, dtype=object), return_inverse=True)
        frame = np.asarray(frame, dtype=np.int64)
        if len(codes) != len(frame):
            raise ValueError(f"TrailingWindows: {len(codes)} scenarios and {len(frame)} frames")
        self.order = np.lexsort((frame, codes))
        code, number = codes[self.order], frame[self.order]
        repeated = (code[1:] == code[:-1]) & (number[1:] == number[:-1])
        if repeated.any():
            i = int(np.flatnonzero(repeated)[0])
            raise ValueError(f"TrailingWindows: frame {int(number[i])} of scenario "
                             f"{names[code[i]]!r} appears twice")
        new_run = np.ones(len(code), dtype=bool)
        new_run[1:] = (code[1:] != code[:-1]) | (number[1:] != number[:-1] + 1)
        position = np.arange(len(code))
        self.run_start = np.maximum.accumulate(np.where(new_run, position, 0))
        """Per sorted position: the sorted position of its run's first row."""

    def mean(self, values: np.ndarray, window: int) -> np.ndarray:
        """Mean of ``values`` (one per row, in the rows' order) over each row's window of at most
        ``window`` rows; ``window`` 1 returns the values as float64."""
        if window < 1:
            raise ValueError(f"TrailingWindows.mean: window {window}; expected at least 1")
        values = np.asarray(values, dtype=np.float64)
        if len(values) != len(self.order):
            raise ValueError(f"TrailingWindows.mean: {len(values)} values for "
                             f"{len(self.order)} rows")
        if window == 1:
            return values.copy()
        ordered = values[self.order]
        total, count = ordered.copy(), np.ones(len(ordered))
        back = np.arange(len(ordered)) - self.run_start         # rows before it in its run
        for lag in range(1, min(window, len(ordered))):         # summed lag by lag, not by a
            inside = back[lag:] >= lag                          # running sum, so a row's mean
            total[lag:] += np.where(inside, ordered[:-lag], 0.0)  # reads its own run alone
            count[lag:] += inside
        result = np.empty_like(values)
        result[self.order] = total / count
        return result


def trailing_mean(values: np.ndarray, scenario: np.ndarray, frame: np.ndarray,
                  window: int) -> np.ndarray:
    """Each row's score averaged over its trailing window of at most ``window`` frames
    (:class:`TrailingWindows`)."""
    return TrailingWindows(scenario, frame).mean(values, window)
