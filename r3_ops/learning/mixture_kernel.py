"""The MDN's loss and its gradient in one pass (numba): negative log-likelihood of a diagonal
Gaussian mixture, for :mod:`r3_ops.learning.models`.

One loop over the samples replaces some thirty small array operations per minibatch (each a
separate pass over memory plus the dispatcher's fixed cost, which dominated the single MDN's step);
the arithmetic is the same (float64 inside, float32 gradient out). Imported lazily by ``models``
(numba's import and compilation are paid by training, not by importing the pipeline).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_HALF_LOG_TWO_PI = 0.5 * math.log(2.0 * math.pi)


@njit(cache=True, error_model="numpy")
def mixture_nll(head: np.ndarray, targets: np.ndarray, components: int, sigma_max: float,
                grad: np.ndarray) -> float:
    """Sum over members of the minibatch-mean negative log-likelihood; writes d loss / d head.

    ``head`` (members, batch, K (1 + 2 D)): per sample the mixture logits (K), means (K x D, component
    major) and raw standard deviations (K x D); ``targets`` (members, batch, D); ``grad`` like
    ``head``. ``sigma = softplus(raw) + 1e-3`` (torch's softplus: ``raw`` above 20 passes through)
    if ``sigma_max`` <= 0, else ``sigma_max * sigmoid(raw) + 1e-4``. With responsibilities
    ``g_k = pi_k N_k / sum_j pi_j N_j`` and ``z = (y - mu) / sigma``, the log-likelihood's
    gradient is g - pi by the logits, g z / sigma by mu and g (z^2 - 1) / sigma by sigma.
    """
    members, batch, _ = head.shape
    k_count, d_count = components, targets.shape[2]
    mean_at, raw_at = k_count, k_count + k_count * d_count
    pi = np.empty(k_count)
    joint = np.empty(k_count)
    z = np.empty((k_count, d_count))
    sigma = np.empty((k_count, d_count))
    slope = np.empty((k_count, d_count))
    scale = -1.0 / batch
    total = 0.0
    for m in range(members):
        for b in range(batch):
            row = head[m, b]
            peak = -np.inf
            for k in range(k_count):
                peak = max(peak, float(row[k]))
            norm = 0.0
            for k in range(k_count):
                pi[k] = math.exp(row[k] - peak)
                norm += pi[k]
            log_norm = math.log(norm) + peak
            top = -np.inf
            for k in range(k_count):
                pi[k] /= norm
                value = row[k] - log_norm                                  # log pi_k
                for d in range(d_count):
                    raw = float(row[raw_at + k * d_count + d])
                    if sigma_max > 0.0:
                        squashed = 1.0 / (1.0 + math.exp(-raw))
                        s = sigma_max * squashed + 1e-4
                        slope[k, d] = sigma_max * squashed * (1.0 - squashed)
                    elif raw > 20.0:
                        s = raw + 1e-3
                        slope[k, d] = 1.0 / (1.0 + math.exp(-raw))
                    else:
                        e = math.exp(raw)
                        s = math.log1p(e) + 1e-3
                        slope[k, d] = e / (1.0 + e)                        # sigmoid(raw)
                    zz = (targets[m, b, d] - row[mean_at + k * d_count + d]) / s
                    sigma[k, d], z[k, d] = s, zz
                    value -= math.log(s) + 0.5 * zz * zz
                joint[k] = value
                top = max(top, value)
            mass = 0.0
            for k in range(k_count):
                joint[k] = math.exp(joint[k] - top)
                mass += joint[k]
            total += math.log(mass) + top - d_count * _HALF_LOG_TWO_PI
            out = grad[m, b]
            for k in range(k_count):
                weighted = scale * joint[k] / mass                         # -g_k / batch
                out[k] = weighted - scale * pi[k]
                for d in range(d_count):
                    per_sigma = weighted / sigma[k, d]
                    out[mean_at + k * d_count + d] = per_sigma * z[k, d]
                    out[raw_at + k * d_count + d] = per_sigma * (z[k, d] * z[k, d] - 1.0) * slope[k, d]
    return -total / batch
