"""The VAE's whole training step for one minibatch in one compiled call (numba), for
:mod:`r3_ops.learning.models`.

As for the single MDN (:mod:`r3_ops.learning.mixture_kernel`): the six matrix products of the
forward pass and the eleven of the backward pass as BLAS calls into preallocated arrays, the
bias, ReLU, reparametrisation and loss loops between them compiled, instead of some forty torch
operations whose dispatch cost at these sizes (128 samples, layers of 128-256) is as long as the
arithmetic. The noise of the reparametrisation is drawn by the caller from torch's generator (the
same draw as ``VariationalAutoEncoder.loss``). Weights in ``nn.Linear``'s layout (out, in).
Imported lazily by ``models`` (numba's import and compilation are paid by training only).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from r3_ops.learning.mkl_kernel import gemm
from r3_ops.learning.mixture_kernel import _bias_gradient, _relu_backward


@njit(cache=True, error_model="numpy")
def _linear(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, relu: bool, out: np.ndarray) -> None:
    """``out = x weight^T + bias`` (then ReLU if ``relu``)."""
    gemm(x, weight.T, out)
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            value = out[i, j] + bias[j]
            out[i, j] = max(value, 0.0) if relu else value


@njit(cache=True, error_model="numpy")
def _linear_backward(x: np.ndarray, grad: np.ndarray, weight: np.ndarray, grad_weight: np.ndarray,
                     grad_bias: np.ndarray, grad_input: np.ndarray, activation: bool) -> None:
    """Weight and bias gradients of :func:`_linear` from its output's gradient ``grad``; the input's
    gradient into ``grad_input`` unless it is empty, through the ReLU whose output ``x`` was if
    ``activation``."""
    gemm(grad.T, x, grad_weight)
    _bias_gradient(grad, grad_bias)
    if grad_input.shape[0] > 0:
        gemm(grad, weight, grad_input)
        if activation:
            _relu_backward(grad_input, x, grad_input[:0])


@njit(cache=True, error_model="numpy")
def vae_step(x: np.ndarray, noise: np.ndarray, weights: tuple, biases: tuple, grad_weights: tuple,
             grad_biases: tuple, hidden: tuple, encoded: np.ndarray, latent: np.ndarray,
             decoded: np.ndarray, grad_hidden: tuple, grad_encoded: np.ndarray,
             grad_latent: np.ndarray, no_input: np.ndarray) -> float:
    """One minibatch ``x`` (batch, n_in) through the VAE (encoder ``n_in -> h -> h -> 2 z``, decoder
    ``z -> h -> h -> n_in``, ReLU between); returns its loss with every gradient written.

    With ``noise`` (batch, z) the plain VAE: ``z = mean + exp(log_var / 2) noise``, loss the
    minibatch mean of ``0.5 |x_hat - x|^2 + KL(q(z|x) || N(0, I))``; with ``noise`` empty the
    baseline: ``z = mean``, loss the mean squared error over all elements. ``weights`` etc. are the
    six layers' tuples (encoder then decoder); ``hidden`` the four hidden outputs (batch, h) and
    ``grad_hidden`` two scratch arrays like them; ``no_input`` an empty (0, 0) array."""
    batch, n_in = x.shape
    z_count = latent.shape[1]
    kl = noise.shape[0] > 0
    h1, h2, d1, d2 = hidden
    _linear(x, weights[0], biases[0], True, h1)
    _linear(h1, weights[1], biases[1], True, h2)
    _linear(h2, weights[2], biases[2], False, encoded)
    for i in range(batch):
        for j in range(z_count):
            mean = encoded[i, j]
            latent[i, j] = mean + math.exp(0.5 * encoded[i, z_count + j]) * noise[i, j] if kl else mean
    _linear(latent, weights[3], biases[3], True, d1)
    _linear(d1, weights[4], biases[4], True, d2)
    _linear(d2, weights[5], biases[5], False, decoded)
    squared, divergence = 0.0, 0.0
    scale = 1.0 / batch if kl else 2.0 / (batch * n_in)
    for i in range(batch):
        for j in range(n_in):
            error = decoded[i, j] - x[i, j]
            squared += error * error
            decoded[i, j] = error * scale                     # now d loss / d x_hat
    g_a, g_b = grad_hidden
    _linear_backward(d2, decoded, weights[5], grad_weights[5], grad_biases[5], g_a, True)
    _linear_backward(d1, g_a, weights[4], grad_weights[4], grad_biases[4], g_b, True)
    _linear_backward(latent, g_b, weights[3], grad_weights[3], grad_biases[3], grad_latent, False)
    for i in range(batch):
        for j in range(z_count):
            mean, log_var = encoded[i, j], encoded[i, z_count + j]
            if kl:
                variance = math.exp(log_var)
                divergence += mean * mean + variance - 1.0 - log_var
                grad_encoded[i, j] = grad_latent[i, j] + mean / batch
                grad_encoded[i, z_count + j] = (0.5 * grad_latent[i, j] * noise[i, j] * math.sqrt(variance)
                                                + 0.5 * (variance - 1.0) / batch)
            else:
                grad_encoded[i, j] = grad_latent[i, j]
                grad_encoded[i, z_count + j] = 0.0
    _linear_backward(h2, grad_encoded, weights[2], grad_weights[2], grad_biases[2], g_a, True)
    _linear_backward(h1, g_a, weights[1], grad_weights[1], grad_biases[1], g_b, True)
    _linear_backward(x, g_b, weights[0], grad_weights[0], grad_biases[0], no_input, False)
    if kl:
        return (0.5 * squared + 0.5 * divergence) / batch
    return squared / (batch * n_in)
