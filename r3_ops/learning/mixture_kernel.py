"""The MDN's loss and its gradient in one pass (numba): negative log-likelihood of a diagonal
Gaussian mixture, for :mod:`r3_ops.learning.models`.

One loop over the samples replaces some thirty small array operations per minibatch (each a
separate pass over memory plus the dispatcher's fixed cost, which dominated the single MDN's step);
the arithmetic is autograd's. The element-wise transcendental functions of the head
(log-softmax, softplus or sigmoid, logarithm: about 80 per sample, most of a scalar loop's time)
come in from torch's vectorised float32 kernels, computed by the caller over the whole minibatch;
what is left here is the per-sample log-sum-exp over the components and the gradient (float64
inside, float32 gradient out). Imported lazily by ``models``
(numba's import and compilation are paid by training, not by importing the pipeline).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_HALF_LOG_TWO_PI = 0.5 * math.log(2.0 * math.pi)


@njit(cache=True, error_model="numpy")
def mixture_nll(head: np.ndarray, targets: np.ndarray, log_pi: np.ndarray, pi: np.ndarray,
                sigma: np.ndarray, log_sigma: np.ndarray, slope: np.ndarray,
                grad: np.ndarray) -> float:
    """Sum over members of the minibatch-mean negative log-likelihood; writes d loss / d head.

    ``head`` (members, batch, K (1 + 2 D)): per sample the mixture logits (K), means (K x D, component
    major) and raw standard deviations (K x D); ``targets`` (members, batch, D); ``grad`` like
    ``head``. The element-wise transcendental parts come in precomputed (vectorised by the caller):
    ``log_pi`` and ``pi`` (members, batch, K) the log-softmax of the logits and its exponential;
    ``sigma``, ``log_sigma`` and ``slope`` (members, batch, K x D) the standard deviations, their
    logarithms and d sigma / d raw. With responsibilities ``g_k = pi_k N_k / sum_j pi_j N_j`` and
    ``z = (y - mu) / sigma``, the log-likelihood's gradient is g - pi by the logits, g z / sigma by
    mu and g (z^2 - 1) / sigma by sigma.
    """
    members, batch, _ = head.shape
    k_count, d_count = log_pi.shape[2], targets.shape[2]
    mean_at, raw_at = k_count, k_count + k_count * d_count
    joint = np.empty(k_count)
    z = np.empty((k_count, d_count))
    scale = -1.0 / batch
    total = 0.0
    for m in range(members):
        for b in range(batch):
            row = head[m, b]
            top = -np.inf
            for k in range(k_count):
                value = float(log_pi[m, b, k])
                for d in range(d_count):
                    j = k * d_count + d
                    zz = (targets[m, b, d] - row[mean_at + j]) / sigma[m, b, j]
                    z[k, d] = zz
                    value -= log_sigma[m, b, j] + 0.5 * zz * zz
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
                out[k] = weighted - scale * pi[m, b, k]
                for d in range(d_count):
                    j = k * d_count + d
                    per_sigma = weighted / sigma[m, b, j]
                    out[mean_at + j] = per_sigma * z[k, d]
                    out[raw_at + j] = per_sigma * (z[k, d] * z[k, d] - 1.0) * slope[m, b, j]
    return -total / batch
