"""The MDN's loss and its gradient in one pass (numba), and the single MDN's whole training step,
for :mod:`r3_ops.learning.models`.

One loop over the samples replaces some thirty small array operations per minibatch (each a
separate pass over memory plus the dispatcher's fixed cost, which dominated the single MDN's step);
the arithmetic is autograd's. The element-wise transcendental functions of the standard deviations
(softplus or sigmoid, logarithm: 60 per sample, most of a scalar loop's time) are computed over the
whole minibatch first (:func:`sigma_parts`, MKL's vector exponential and logarithm); what is left
per sample is the log-sum-exp over the components and the gradient (float64 inside, the gradient
in the inputs' type). Imported lazily by ``models`` (numba's import and compilation are paid by
training, not by importing the pipeline).

The MDN's whole training step is here too (:func:`mdn_step`: every member in turn, one for the
single MDN, five for the ensemble, through :func:`mdn_forward` and :func:`mdn_backward`): the
matrix products as BLAS calls (MKL's, :func:`r3_ops.learning.mkl_kernel.gemm`, into preallocated
arrays), the bias, ReLU, dropout and standard-deviation loops in between compiled, so a minibatch
costs one compiled call instead of some thirty torch operations (each 3-8 us of dispatch at these
sizes, as long as a matrix product). The ensemble ran torch's batched products before, whose fixed
cost its members shared; member by member here it takes a sixth less time (``bench/results.md``,
Models). :func:`mixture_nll` serves the differentiable ``MixtureDensityNetwork.loss``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from r3_ops.learning.mkl_kernel import exp_in_place, gemm, log_in_place

_HALF_LOG_TWO_PI = 0.5 * math.log(2.0 * math.pi)
_EXPONENT_LIMIT = 40.0
"""Largest ``|raw|`` whose ``exp(-|raw|)`` :func:`sigma_parts` computes (see there)."""


@njit(cache=True, error_model="numpy")
def _sample_nll(row: np.ndarray, target: np.ndarray, log_pi: np.ndarray, pi: np.ndarray,
                sigma: np.ndarray, log_sigma: np.ndarray, slope: np.ndarray, scale: float,
                out: np.ndarray, joint: np.ndarray, z: np.ndarray) -> float:
    """Log-likelihood of one sample's ``target`` (D) under the mixture of one head ``row``
    (K (1 + 2 D)); writes ``scale`` times its gradient by the row into ``out``. ``log_pi``,
    ``pi`` (K) and ``sigma``, ``log_sigma``, ``slope`` (K x D) as in :func:`mixture_nll`;
    ``joint`` (K) and ``z`` (K, D) are scratch."""
    k_count, d_count = log_pi.shape[0], target.shape[0]
    mean_at, raw_at = k_count, k_count + k_count * d_count
    top = -np.inf
    for k in range(k_count):
        value = float(log_pi[k])
        for d in range(d_count):
            j = k * d_count + d
            zz = (target[d] - row[mean_at + j]) / sigma[j]
            z[k, d] = zz
            value -= log_sigma[j] + 0.5 * zz * zz
        joint[k] = value
        top = max(top, value)
    mass = 0.0
    for k in range(k_count):
        joint[k] = math.exp(joint[k] - top)
        mass += joint[k]
    for k in range(k_count):
        weighted = scale * joint[k] / mass                         # -g_k / batch
        out[k] = weighted - scale * pi[k]
        for d in range(d_count):
            j = k * d_count + d
            per_sigma = weighted / sigma[j]
            out[mean_at + j] = per_sigma * z[k, d]
            out[raw_at + j] = per_sigma * (z[k, d] * z[k, d] - 1.0) * slope[j]
    return math.log(mass) + top - d_count * _HALF_LOG_TWO_PI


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
    joint = np.empty(k_count)
    z = np.empty((k_count, d_count))
    total = 0.0
    for m in range(members):
        for b in range(batch):
            total += _sample_nll(head[m, b], targets[m, b], log_pi[m, b], pi[m, b], sigma[m, b],
                                 log_sigma[m, b], slope[m, b], -1.0 / batch, grad[m, b], joint, z)
    return -total / batch


@njit(cache=True, error_model="numpy")
def _dense_relu(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, mask: np.ndarray,
                out: np.ndarray) -> None:
    """``out = relu(x weight + bias)``, times ``mask`` (dropout) unless it is empty."""
    gemm(x, weight, out)
    dropout = mask.shape[0] > 0
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            value = max(out[i, j] + bias[j], 0.0)
            out[i, j] = value * mask[i, j] if dropout else value


@njit(cache=True, error_model="numpy")
def _relu_backward(grad: np.ndarray, activation: np.ndarray, mask: np.ndarray) -> None:
    """Gradient through :func:`_dense_relu`'s ReLU and dropout, in place: zero where the layer's
    output ``activation`` is zero, times ``mask`` elsewhere."""
    dropout = mask.shape[0] > 0
    for i in range(grad.shape[0]):
        for j in range(grad.shape[1]):
            if activation[i, j] <= 0.0:
                grad[i, j] = 0.0
            elif dropout:
                grad[i, j] *= mask[i, j]


@njit(cache=True, error_model="numpy")
def _bias_gradient(grad: np.ndarray, out: np.ndarray) -> None:
    """``out`` = the sum of ``grad`` over its rows (the minibatch)."""
    out[:] = 0.0
    for i in range(grad.shape[0]):
        for j in range(grad.shape[1]):
            out[j] += grad[i, j]


@njit(cache=True, error_model="numpy")
def sigma_parts(raw: np.ndarray, sigma_max: float | None, sigma: np.ndarray, log_sigma: np.ndarray,
                slope: np.ndarray) -> None:
    """The standard deviations of raw head values ``raw`` (n, K x D), their logarithms and
    d sigma / d raw, into ``sigma``, ``log_sigma`` and ``slope`` (n, K x D): ``sigma = softplus(raw)
    + 1e-3`` (``sigma_max`` None) or ``sigma_max sigmoid(raw) + 1e-4``.

    In float64, from ``e = exp(-|raw|)``, which never overflows: ``softplus = max(raw, 0) +
    log(1 + e)``, ``sigmoid = 1 / (1 + e)`` for raw >= 0 and ``e / (1 + e)`` below; the
    exponentials and logarithms of the whole minibatch in one MKL vector call each. ``|raw|`` is
    held at 40 at most (e >= 4e-18), so that no exponential underflows (results below the smallest
    normal number take an exponential ten times as long): there 1 + e is already 1 in float64, so
    sigma is unchanged, and the sigmoid's slope is off by less than 4e-18."""
    rows, columns = raw.shape
    work = np.empty(rows * columns)
    for i in range(rows):
        for j in range(columns):
            work[i * columns + j] = -min(abs(float(raw[i, j])), _EXPONENT_LIMIT)
    exp_in_place(work)
    for i in range(rows):
        for j in range(columns):
            e = work[i * columns + j]
            squashed = 1.0 / (1.0 + e) if raw[i, j] >= 0.0 else e / (1.0 + e)
            if sigma_max is None:
                slope[i, j] = squashed                           # d softplus / d raw
                work[i * columns + j] = 1.0 + e
            else:
                slope[i, j] = sigma_max * squashed * (1.0 - squashed)
                work[i * columns + j] = sigma_max * squashed + 1e-4
    if sigma_max is None:
        log_in_place(work)
        for i in range(rows):
            for j in range(columns):
                work[i * columns + j] += max(float(raw[i, j]), 0.0) + 1e-3
    for i in range(rows):
        for j in range(columns):
            sigma[i, j] = work[i * columns + j]
    log_in_place(work)
    for i in range(rows):
        for j in range(columns):
            log_sigma[i, j] = work[i * columns + j]


@njit(cache=True, error_model="numpy")
def mdn_forward(x: np.ndarray, w1: np.ndarray, b1: np.ndarray, w2: np.ndarray, b2: np.ndarray,
                w3: np.ndarray, b3: np.ndarray, mask1: np.ndarray, mask2: np.ndarray,
                h1: np.ndarray, h2: np.ndarray, head: np.ndarray, sigma_max: float | None,
                sigma: np.ndarray, log_sigma: np.ndarray, slope: np.ndarray) -> None:
    """One MDN member's forward pass on a minibatch ``x`` (batch, n_in): hidden outputs ``h1``,
    ``h2`` (batch, hidden; after ReLU and dropout by ``mask1``, ``mask2``, or none if empty), the
    head ``head`` (batch, K (1 + 2 D)) and, from its last K x D columns, :func:`sigma_parts`
    (``sigma``, ``log_sigma``, ``slope``: batch, K x D). Weights (in, out), biases (out)."""
    _dense_relu(x, w1, b1, mask1, h1)
    _dense_relu(h1, w2, b2, mask2, h2)
    gemm(h2, w3, head)
    for i in range(head.shape[0]):
        for j in range(head.shape[1]):
            head[i, j] += b3[j]
    sigma_parts(head[:, head.shape[1] - sigma.shape[1]:], sigma_max, sigma, log_sigma, slope)


@njit(cache=True, error_model="numpy")
def mdn_backward(x: np.ndarray, y: np.ndarray, w2: np.ndarray, w3: np.ndarray,
                 mask1: np.ndarray, mask2: np.ndarray, h1: np.ndarray, h2: np.ndarray,
                 head: np.ndarray, sigma: np.ndarray, log_sigma: np.ndarray, slope: np.ndarray,
                 gw1: np.ndarray, gb1: np.ndarray, gw2: np.ndarray, gb2: np.ndarray,
                 gw3: np.ndarray, gb3: np.ndarray, grad: np.ndarray, g2: np.ndarray,
                 g1: np.ndarray, components: int) -> float:
    """The single MDN's minibatch-mean negative log-likelihood of ``y`` (batch, D) after
    :func:`mdn_forward`, with every weight and bias gradient written (``gw*``, ``gb*``; ``grad``,
    ``g2``, ``g1`` are scratch of the head's and the hidden layers' shapes). ``sigma``,
    ``log_sigma``, ``slope`` (batch, K x D) as in :func:`mixture_nll`; the log-softmax of the
    logits is computed here."""
    batch = head.shape[0]
    log_pi, pi = np.empty(components), np.empty(components)
    joint, z = np.empty(components), np.empty((components, y.shape[1]))
    total = 0.0
    for b in range(batch):
        row = head[b]
        top = -np.inf
        for k in range(components):
            top = max(top, float(row[k]))
        mass = 0.0
        for k in range(components):
            pi[k] = math.exp(row[k] - top)
            mass += pi[k]
        log_mass = math.log(mass) + top
        for k in range(components):
            log_pi[k] = row[k] - log_mass
            pi[k] /= mass
        total += _sample_nll(row, y[b], log_pi, pi, sigma[b], log_sigma[b], slope[b], -1.0 / batch,
                             grad[b], joint, z)
    gemm(h2.T, grad, gw3)
    _bias_gradient(grad, gb3)
    gemm(grad, w3.T, g2)
    _relu_backward(g2, h2, mask2)
    gemm(h1.T, g2, gw2)
    _bias_gradient(g2, gb2)
    gemm(g2, w2.T, g1)
    _relu_backward(g1, h1, mask1)
    gemm(x.T, g1, gw1)
    _bias_gradient(g1, gb1)
    return -total / batch


@njit(cache=True, error_model="numpy")
def mdn_step(x: np.ndarray, y: np.ndarray, w1: np.ndarray, b1: np.ndarray, w2: np.ndarray,
             b2: np.ndarray, w3: np.ndarray, b3: np.ndarray, masks1: np.ndarray,
             masks2: np.ndarray, no_mask: np.ndarray, sigma_max: float | None,
             gw1: np.ndarray, gb1: np.ndarray, gw2: np.ndarray, gb2: np.ndarray, gw3: np.ndarray,
             gb3: np.ndarray, h1: np.ndarray, h2: np.ndarray, head: np.ndarray,
             sigma: np.ndarray, log_sigma: np.ndarray, slope: np.ndarray, grad: np.ndarray,
             g2: np.ndarray, g1: np.ndarray, components: int) -> float:
    """One minibatch through every member of an MDN (one for the single MDN, five for the
    ensemble), one member after the other: :func:`mdn_forward` and :func:`mdn_backward`; returns
    the sum over members of the minibatch-mean negative log-likelihood, every gradient written.

    ``x`` (members, batch, n_in), ``y`` (members, batch, D); weights (members, in, out), biases
    (members, 1, out) and their gradients ``gw*``, ``gb*`` alike; dropout masks ``masks1``,
    ``masks2`` (members, batch, hidden), or empty (0, 0, 0) without dropout, with ``no_mask`` an
    empty (0, 0) array; ``h1`` ... ``g1`` one member's scratch (as in :func:`mdn_backward`), reused
    by the next."""
    total = 0.0
    for m in range(x.shape[0]):
        mask1 = masks1[m] if masks1.shape[0] > 0 else no_mask
        mask2 = masks2[m] if masks2.shape[0] > 0 else no_mask
        mdn_forward(x[m], w1[m], b1[m, 0], w2[m], b2[m, 0], w3[m], b3[m, 0], mask1, mask2, h1, h2,
                    head, sigma_max, sigma, log_sigma, slope)
        total += mdn_backward(x[m], y[m], w2[m], w3[m], mask1, mask2, h1, h2, head, sigma,
                              log_sigma, slope, gw1[m], gb1[m, 0], gw2[m], gb2[m, 0], gw3[m],
                              gb3[m, 0], grad, g2, g1, components)
    return total
