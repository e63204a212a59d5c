"""Anomaly models of REFERENCE §7: MDN, VAE, a deep ensemble of MDNs, classical detectors.

For one protocol, :func:`train_models` trains every model on the expert training samples only:

- ``mdn_1f`` / ``mdn_5f``: mixture density network, K = 10 diagonal Gaussians, two hidden layers of
  128 (ReLU), state (33 values, or the 173-value five-frame window) -> action (2 values).
- ``vae_1f`` / ``vae_5f``: variational auto-encoder of the same model input (state or window),
  encoder and decoder of two hidden layers (128 for one frame, 256 for five), latent size 32.
  It reconstructs the normalised model input (not the action); loss = 0.5 * squared error summed
  over the input dims + KL to N(0, I) (baseline: mean squared error only).
- ``ensemble_1f`` / ``ensemble_5f``: five MDNs as above from different seeds, trained side by side
  as one batched network (each member its own initialisation and minibatch order).
- classical detectors (``isolation_forest``, ``knn_distance``) on the same normalised inputs.

Training (TrainingConfig): Adam (torch's update, as one compiled loop), lr 1e-3, weight decay 1e-4
(Adam's L2 term), batch 128, 100 epochs, lr 9e-4 from epoch 50 on (0-based), the loss the per-member
mean over the minibatch. Reproducible: each network's initialisation, dropout and minibatch order
come from seeds derived from ``TrainingConfig.seed``, torch runs with deterministic algorithms, and
``threads`` (if given) fixes the number of intra-op threads.

How a step runs (issue 15: at these sizes, 128 samples through layers of 128-256, each torch
operation's fixed cost outweighed its arithmetic; main's autograd step made about 420 operator calls
per MDN minibatch and ran 7-11x above its matrix-product floor): each epoch gathers its samples once
in minibatch order (a minibatch is then a slice); each network's ``gradient_step`` runs the forward
and the backward pass by hand. The MDNs (single and ensemble, member by member) and the VAE run
theirs as compiled numba functions (:mod:`r3_ops.learning.mixture_kernel`,
:mod:`r3_ops.learning.autoencoder_kernel`): the matrix products as calls into MKL, the BLAS torch
itself uses (:mod:`r3_ops.learning.mkl_kernel`), into preallocated buffers, the bias, ReLU, dropout,
loss and reparametrisation loops between them compiled, the MDN's standard deviations (softplus or
sigmoid, logarithm) from MKL's vector exponential and logarithm over the whole minibatch; only the
random draws (dropout masks, the VAE's noise) come from torch's generator, in the order autograd's
step draws them. An MDN's epoch hands numpy slices straight to its step
(:meth:`MixtureDensityNetwork.minibatch_steps`). Adam is one compiled loop over every parameter
(:class:`_Adam`, :mod:`r3_ops.learning.adam_kernel`: torch's update, about half the time of torch's
fused kernel). The arithmetic is autograd's: ``tests/test_models.py`` checks the gradients against
autograd of ``torch.distributions``' mixture likelihood and of :meth:`VariationalAutoEncoder.loss`,
and the updates against ``torch.optim.Adam``; ``bench/bench_models_equivalence.py`` compares scores
of the old and new step over seeds. The differentiable ``loss`` methods stay for use outside
training. Speed against the floor: ``bench/results.md``.

Normalisation: inputs and targets are standardised (mean, standard deviation per dimension; a
constant dimension gets standard deviation 1) with statistics of the expert training samples
(``normalisation="expert_train"``, default) or of expert training plus all abnormal samples
(``"expert_abnormal"``, as the public baseline did). The statistics are stored with the models and
all scores are in normalised units.

Published baseline options (``baseline=True``; REFERENCE §7): MDN hidden ReLU with dropout 0.25,
standard deviations ``sig_max * sigmoid(.)`` with ``sig_max = 1`` instead of ``softplus(.) + 1e-3``,
baseline scoring (see :mod:`r3_ops.learning.scores`), VAE trained on reconstruction only.

Serialisation (:meth:`ModelSet.to_bytes`): one ``torch.save`` payload of tensors, numbers, strings,
lists and dicts (loaded with ``weights_only=True``, no pickled code): the config, protocol, state
dicts, normalisation statistics, training curves and seconds, and the normalised training inputs
from which the classical detectors are refitted deterministically on load.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import sys
import time
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import polars as pl
import torch
from torch import nn

from r3_ops.learning import features as feature_stage
from r3_ops.learning import uncertainty
from r3_ops.learning.classical import ClassicalDetectors
from r3_ops.learning.parallel import run_on_cores, worker_count
from r3_ops.config.learning import TrainingConfig

ACTION_DIM = 2
"""Action values: ego longitudinal acceleration and yaw rate."""

INPUT_DIMS: dict[int, int] = {1: 33, 5: 5 * 33 + 4 * ACTION_DIM}
"""Model input size per frames count (REFERENCE §6)."""

FRAMES: tuple[int, ...] = (1, 5)

_SEED_OFFSETS: dict[str, int] = {"mdn": 11, "vae": 23, "ensemble": 37, "classical": 53}
"""Per-model seed offsets, so each network's seed is distinct but fixed by ``TrainingConfig.seed``."""

_FORMAT = "r3-modelset-1"


@dataclass(frozen=True)
class Normalisation:
    """Per-dimension standardisation of model inputs and targets (float32 arrays)."""

    input_mean: np.ndarray
    input_std: np.ndarray
    target_mean: np.ndarray
    target_std: np.ndarray

    @classmethod
    def fit(cls, inputs: np.ndarray, targets: np.ndarray) -> Normalisation:
        """Statistics of ``inputs`` (n, d) and ``targets`` (n, 2); constant dims get std 1."""
        def stats(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            a = np.asarray(a, dtype=np.float64)
            std = a.std(axis=0)
            std[std < 1e-8] = 1.0
            return a.mean(axis=0).astype(np.float32), std.astype(np.float32)
        return cls(*stats(inputs), *stats(targets))

    def inputs(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, dtype=np.float32) - self.input_mean) / self.input_std).astype(np.float32)

    def targets(self, y: np.ndarray) -> np.ndarray:
        return ((np.asarray(y, dtype=np.float32) - self.target_mean) / self.target_std).astype(np.float32)


class _EnsembleLinear(nn.Module):
    """``members`` independent linear layers applied to (members, batch, in) with one batched matmul;
    with one member also to (batch, in) with one plain matmul (the single MDN)."""

    def __init__(self, members: int, n_in: int, n_out: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(n_in)      # nn.Linear's default initialisation range
        self.weight = nn.Parameter(torch.empty(members, n_in, n_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, n_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:       # views, not indexing: a view's backward is a view, not a scatter
            return torch.addmm(self.bias.view(1, -1), x, self.weight.squeeze(0))
        return torch.baddbmm(self.bias, x, self.weight)


_Dense = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
"""A linear layer as the hand-written training step sees it: weight (in, out) (``nn.Linear``,
transposed) or (members, in, out) (``_EnsembleLinear``), bias (out) or (members, 1, out), and the
same views of their gradients."""


def _dense(layer: nn.Module) -> _Dense:
    """:data:`_Dense` views of an ``nn.Linear`` or ``_EnsembleLinear`` (gradients allocated on first
    use; the training step overwrites them at every step)."""
    if layer.weight.grad is None:
        layer.weight.grad, layer.bias.grad = torch.zeros_like(layer.weight), torch.zeros_like(layer.bias)
    weight, bias, grad_weight, grad_bias = layer.weight, layer.bias, layer.weight.grad, layer.bias.grad
    if isinstance(layer, nn.Linear):
        return weight.T, bias, grad_weight.T, grad_bias
    return weight, bias, grad_weight, grad_bias


def _mixture_nll(head: torch.Tensor, targets: torch.Tensor, components: int,
                 sigma_max: float | None) -> tuple[float, torch.Tensor]:
    """The MDN loss of a minibatch and its gradient by the head output.

    ``head`` (members, batch, K (1 + 2 D)): mixture logits (K), means (K x D), raw standard
    deviations (K x D); ``targets`` (members, batch, D). Loss ``-sum_m mean_b log sum_k pi_k
    N(y | mu_k, diag sigma_k^2)`` with ``pi = softmax(logits)`` and sigma from
    :func:`r3_ops.learning.mixture_kernel.sigma_parts`, in the log-sum-exp form: the softmax by
    torch, the rest by numba kernels (:func:`r3_ops.learning.mixture_kernel.mixture_nll`)."""
    from r3_ops.learning import mixture_kernel      # numba: imported and compiled by training only
    head = head.detach().contiguous()
    log_pi = torch.log_softmax(head[..., :components], dim=-1)
    raw = head[..., components * (1 + ACTION_DIM):].numpy()       # (members, batch, K x D)
    rows = raw.reshape(-1, raw.shape[-1])
    sigma, log_sigma, slope = (np.empty(rows.shape, dtype=rows.dtype) for _ in range(3))
    mixture_kernel.sigma_parts(rows, sigma_max, sigma, log_sigma, slope)
    grad = torch.empty(head.shape, dtype=head.dtype)
    loss = mixture_kernel.mixture_nll(head.numpy(), targets.detach().numpy(), log_pi.numpy(),
                                      torch.exp(log_pi).numpy(), sigma.reshape(raw.shape),
                                      log_sigma.reshape(raw.shape), slope.reshape(raw.shape),
                                      grad.numpy())
    return loss, grad


def _buffer(shape: tuple[int, ...], dtype: torch.dtype) -> np.ndarray:
    """An uninitialised array of the compiled steps' scratch, as a numpy view of a torch tensor."""
    return torch.empty(shape, dtype=dtype).numpy()


class _MDNStep:
    """Buffers of the MDN's compiled training step (:func:`r3_ops.learning.mixture_kernel.mdn_step`)
    for one minibatch size and dtype, one member's (the members run in turn), and numpy views of
    the parameters and their gradients."""

    def __init__(self, members: int, batch: int, hidden: int, n_head: int, n_raw: int,
                 dtype: torch.dtype) -> None:
        self.h1, self.h2, self.g1, self.g2 = (_buffer((batch, hidden), dtype) for _ in range(4))
        self.head, self.grad = _buffer((batch, n_head), dtype), _buffer((batch, n_head), dtype)
        self.sigma, self.log_sigma, self.slope = (_buffer((batch, n_raw), dtype) for _ in range(3))
        self.no_mask, self.no_masks = _buffer((0, 0), dtype), _buffer((0, 0, 0), dtype)
        self.mask_shape, self.dtype = (members, batch, hidden), dtype
        self.layers: list[_Dense] | None = None
        self.views: list[np.ndarray] = []

    def run(self, layers: list[_Dense], xs: np.ndarray, ys: np.ndarray, dropout: float,
            components: int, sigma_max: float | None) -> float:
        """Loss of the minibatch ``xs`` (members, batch, n_in), ``ys`` (members, batch, D), summed
        over members, with every gradient written."""
        from r3_ops.learning import mixture_kernel      # numba: imported and compiled by training only
        if layers is not self.layers:       # numpy views of the parameters and their gradients
            self.layers = layers            # (the optimiser updates them in place)
            weights = [t.detach().numpy() for layer in layers for t in layer[:2]]
            self.views = weights + [t.numpy() for layer in layers for t in layer[2:]]
        masks = [self.no_masks, self.no_masks]
        if dropout > 0:      # as nn.Dropout draws them on CPU: Bernoulli(1 - p) / (1 - p), in order
            masks = [torch.empty(self.mask_shape, dtype=self.dtype).bernoulli_(1.0 - dropout)
                     .div_(1.0 - dropout).numpy() for _ in range(2)]
        return mixture_kernel.mdn_step(
            xs, ys, *self.views[:6], *masks, self.no_mask, sigma_max, *self.views[6:], self.h1,
            self.h2, self.head, self.sigma, self.log_sigma, self.slope, self.grad, self.g2,
            self.g1, components)


class _MixtureNegativeLogLikelihood(torch.autograd.Function):
    """:func:`_mixture_nll` for autograd (``MixtureDensityNetwork.loss``)."""

    @staticmethod
    def forward(ctx, head: torch.Tensor, targets: torch.Tensor, components: int,
                sigma_max: float | None) -> torch.Tensor:
        loss, grad = _mixture_nll(head, targets, components, sigma_max)
        ctx.save_for_backward(grad)
        return torch.tensor(loss, dtype=head.dtype)

    @staticmethod
    def backward(ctx, grad_loss: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        (grad,) = ctx.saved_tensors
        return grad * grad_loss, None, None, None


class MixtureDensityNetwork(nn.Module):
    """``members`` MDNs (state -> diagonal Gaussian mixture over the action), batched.

    ``forward(x)`` with x (members, batch, n_in) returns mixture weights (members, batch, K), means
    and variances (members, batch, K, D). With one member the layers run as plain matrix products.
    """

    def __init__(self, n_in: int, members: int, components: int, hidden: int,
                 dropout: float, sigma_max: float | None) -> None:
        super().__init__()
        self.components, self.sigma_max = components, sigma_max
        self.hidden = nn.ModuleList([_EnsembleLinear(members, n_in, hidden),
                                     _EnsembleLinear(members, hidden, hidden)])
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.head = _EnsembleLinear(members, hidden, components * (1 + 2 * ACTION_DIM))
        self._steps: dict[tuple[int, torch.dtype], _MDNStep] = {}   # by minibatch size, dtype

    def _head(self, x: torch.Tensor) -> torch.Tensor:
        """Head output of x (members, batch, n_in): (members, batch, K (1 + 2 D))."""
        if x.shape[0] == 1:
            x = x[0]
        for layer in self.hidden:
            x = self.dropout(torch.relu_(layer(x)))
        out = self.head(x)
        return out.unsqueeze(0) if out.dim() == 2 else out

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out = self._head(x)
        k, d = self.components, ACTION_DIM
        logits = out[..., :k]
        mu = out[..., k:k + k * d].unflatten(-1, (k, d))
        raw = out[..., k + k * d:].unflatten(-1, (k, d))
        if self.sigma_max is None:
            sigma = nn.functional.softplus(raw) + 1e-3
        else:
            sigma = self.sigma_max * torch.sigmoid(raw) + 1e-4
        return torch.softmax(logits, dim=-1), mu, sigma ** 2

    def loss(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Negative log-likelihood of y (members, batch, D), mean over batch, summed over members."""
        return _MixtureNegativeLogLikelihood.apply(self._head(x), y, self.components, self.sigma_max)

    def dense_layers(self) -> list[_Dense]:
        """The layers as :meth:`gradient_step` takes them (allocates the gradients)."""
        return [_dense(layer) for layer in (*self.hidden, self.head)]

    @torch.no_grad()
    def gradient_step(self, x: torch.Tensor, y: torch.Tensor, layers: list[_Dense]) -> float:
        """:meth:`loss` of x (members, batch, n_in) and y (members, batch, D), with its gradient
        written into every parameter's ``grad`` (forward and backward by hand: the same arithmetic
        as autograd's, without its per-operation bookkeeping, in the compiled step of
        :class:`_MDNStep`); ``layers`` from :meth:`dense_layers`."""
        return self._step(x.shape[1], x.dtype, layers).run(
            layers, x.numpy(), y.numpy(), self._dropout_rate(), self.components, self.sigma_max)

    def minibatch_steps(self, x: torch.Tensor, y: torch.Tensor, layers: list[_Dense],
                        batch_size: int) -> Iterator[float]:
        """:meth:`gradient_step` of consecutive minibatches of x (members, n, n_in) and y (members,
        n, D); yields each minibatch's loss with its gradient written (the caller updates the
        parameters before resuming). Numpy slices straight into the compiled step (a torch slice
        and the step's lookup took some 20 us a minibatch, a twentieth of the single MDN's step)."""
        n = x.shape[1]
        xs, ys = x.numpy(), y.numpy()
        dropout, components, sigma_max = self._dropout_rate(), self.components, self.sigma_max
        full = self._step(min(batch_size, n), x.dtype, layers)
        for start in range(0, n, batch_size):
            stop = start + batch_size
            step = full if stop <= n else self._step(n - start, x.dtype, layers)
            yield step.run(layers, xs[:, start:stop], ys[:, start:stop], dropout, components,
                           sigma_max)

    def _dropout_rate(self) -> float:
        return self.dropout.p if isinstance(self.dropout, nn.Dropout) and self.training else 0.0

    def _step(self, batch: int, dtype: torch.dtype, layers: list[_Dense]) -> _MDNStep:
        """The compiled step's buffers for one minibatch size (made on first use)."""
        key = (batch, dtype)
        if key not in self._steps:
            members, _, hidden = layers[0][0].shape
            self._steps[key] = _MDNStep(members, batch, hidden, layers[2][0].shape[-1],
                                        self.components * ACTION_DIM, dtype)
        return self._steps[key]


class VariationalAutoEncoder(nn.Module):
    """Gaussian-latent auto-encoder of the normalised model input."""

    def __init__(self, n_in: int, hidden: int, latent: int, kl: bool) -> None:
        super().__init__()
        self.kl = kl
        self.encoder = nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(),
                                     nn.Linear(hidden, hidden), nn.ReLU(),
                                     nn.Linear(hidden, 2 * latent))
        self.decoder = nn.Sequential(nn.Linear(latent, hidden), nn.ReLU(),
                                     nn.Linear(hidden, hidden), nn.ReLU(),
                                     nn.Linear(hidden, n_in))
        self._steps: dict[tuple[int, torch.dtype], _VAEStep] = {}      # by minibatch size, dtype

    def reconstruct(self, x: torch.Tensor) -> torch.Tensor:
        """Decoding of the posterior mean (deterministic)."""
        mean, _ = self.encoder(x).chunk(2, dim=-1)
        return self.decoder(mean)

    def loss(self, x: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """0.5 squared error summed over dims + KL (plain), or mean squared error (baseline)."""
        mean, log_var = self.encoder(x).chunk(2, dim=-1)
        if not self.kl:
            return ((self.decoder(mean) - x) ** 2).mean()
        z = mean + torch.exp(0.5 * log_var) * torch.randn_like(mean)
        reconstruction = 0.5 * ((self.decoder(z) - x) ** 2).sum(-1)
        kl = 0.5 * (mean ** 2 + log_var.exp() - 1.0 - log_var).sum(-1)
        return (reconstruction + kl).mean()

    def linear_layers(self) -> list[nn.Linear]:
        """The six linear layers, encoder then decoder."""
        return [layer for layer in (*self.encoder, *self.decoder) if isinstance(layer, nn.Linear)]

    def dense_layers(self) -> list[_Dense]:
        """The layers (encoder, then decoder) as :meth:`gradient_step` takes them (allocates the
        gradients)."""
        return [_dense(layer) for layer in self.linear_layers()]

    @torch.no_grad()
    def gradient_step(self, x: torch.Tensor, layers: list[_Dense]) -> float:
        """:meth:`loss` of x (batch, n_in) with its gradient written into every parameter's ``grad``
        (forward and backward by hand in one compiled call,
        :func:`r3_ops.learning.autoencoder_kernel.vae_step`; the same noise draw as :meth:`loss`);
        ``layers`` from :meth:`dense_layers` (it allocates the gradients)."""
        key = (x.shape[0], x.dtype)
        if key not in self._steps:
            self._steps[key] = _VAEStep(self, x.shape[0], x.dtype)
        return self._steps[key].run(self, x, layers)


class _VAEStep:
    """Buffers of the VAE's compiled training step for one minibatch size and dtype, as numpy
    views, and numpy views of the parameters and their gradients."""

    def __init__(self, network: VariationalAutoEncoder, batch: int, dtype: torch.dtype) -> None:
        linear = network.linear_layers()
        hidden, latent = linear[0].out_features, linear[3].in_features
        self.hidden = tuple(_buffer((batch, hidden), dtype) for _ in range(4))
        self.grad_hidden = tuple(_buffer((batch, hidden), dtype) for _ in range(2))
        self.encoded, self.grad_encoded = (_buffer((batch, 2 * latent), dtype) for _ in range(2))
        self.latent, self.grad_latent = (_buffer((batch, latent), dtype) for _ in range(2))
        self.decoded = _buffer((batch, linear[-1].out_features), dtype)
        self.no_noise, self.latent_shape, self.dtype = _buffer((0, 0), dtype), (batch, latent), dtype
        self.layers: list[_Dense] | None = None
        self.views: tuple[tuple[np.ndarray, ...], ...] = ()

    def run(self, network: VariationalAutoEncoder, x: torch.Tensor, layers: list[_Dense]) -> float:
        from r3_ops.learning import autoencoder_kernel   # numba: imported and compiled by training only
        if layers is not self.layers:       # the optimiser updates parameters and gradients in place
            self.layers = layers
            linear = network.linear_layers()
            self.views = tuple(tuple(getattr(layer, name).detach().numpy() for layer in linear)
                               for name in ("weight", "bias"))
            self.views += tuple(tuple(getattr(layer, name).grad.numpy() for layer in linear)
                                for name in ("weight", "bias"))
        noise = (torch.randn(self.latent_shape, dtype=self.dtype).numpy() if network.kl
                 else self.no_noise)
        return autoencoder_kernel.vae_step(
            x.numpy(), noise, *self.views, self.hidden, self.encoded, self.latent, self.decoded,
            self.grad_hidden, self.grad_encoded, self.grad_latent, self.no_noise)


def _use_deterministic_algorithms(mode: bool) -> None:
    """``torch.use_deterministic_algorithms(mode)`` without the compiler import it makes.

    The public function first imports ``torch._inductor.config`` (with ``torch._dynamo``: 1.3-1.9 s
    on a 2-core machine, once per process) to set the flag ``torch.compile`` reads, then sets
    the eager flag with ``torch._C._set_deterministic_algorithms``. Nothing in the project
    compiles, so the eager flag is set alone; where the compiler configuration is loaded anyway,
    the public function sets both. (torch is pinned to one version, whose setter this follows.)"""
    if "torch._inductor.config" in sys.modules:
        torch.use_deterministic_algorithms(mode)
    else:
        torch._C._set_deterministic_algorithms(mode, warn_only=False)


@contextlib.contextmanager
def torch_settings(threads: int | None) -> Iterator[None]:
    """Deterministic algorithms (and a thread count) for the duration of a block.

    ``threads`` limits torch's intra-op threads, and with them MKL's, through which torch and the
    compiled training steps multiply (:mod:`r3_ops.learning.mkl_kernel`); numpy's and scipy's
    OpenBLAS run one thread throughout. Training used to multiply through OpenBLAS (numba's
    ``np.dot``), which starts a thread per core and spins on matrices of 128 rows: two protocols
    trained side by side on two cores spent twice their CPU time (the ``paper`` preset's training,
    30 CPU min for about 10 of work), and beside torch's own threads a step took nine times as
    long; numpy's and scikit-learn's products (normalisation, the classical detectors) still go
    through it."""
    from threadpoolctl import threadpool_limits

    deterministic = torch.are_deterministic_algorithms_enabled()
    previous_threads = torch.get_num_threads()
    _use_deterministic_algorithms(True)
    if threads is not None:
        torch.set_num_threads(threads)
    import scipy.linalg.cython_blas  # noqa: F401  (scikit-learn's kNN BLAS: loaded now, so it is limited)
    limits = threadpool_limits(limits=1, user_api="blas")
    try:
        yield
    finally:
        limits.restore_original_limits()
        _use_deterministic_algorithms(deterministic)
        if threads is not None:
            torch.set_num_threads(previous_threads)


def _network(kind: str, n_frames: int, config: TrainingConfig) -> nn.Module:
    """An untrained network of ``kind`` (mdn, ensemble, vae) for ``n_frames`` input."""
    n_in = INPUT_DIMS[n_frames]
    sigma_max = config.sigma_max if config.baseline else None
    dropout = config.dropout if config.baseline else 0.0
    if kind == "mdn":
        return MixtureDensityNetwork(n_in, 1, config.components, config.mdn_hidden, dropout, sigma_max)
    if kind == "ensemble":
        return MixtureDensityNetwork(n_in, config.ensemble_size, config.components, config.mdn_hidden,
                                     dropout, sigma_max)
    if kind == "vae":
        hidden = config.vae_hidden[0 if n_frames == 1 else 1]
        return VariationalAutoEncoder(n_in, hidden, config.latent, kl=not config.baseline)
    raise ValueError(f"unknown model kind {kind!r}; expected mdn, ensemble or vae")


def _seed(kind: str, n_frames: int, config: TrainingConfig) -> int:
    return config.seed * 1000 + _SEED_OFFSETS[kind] + n_frames


class _Adam:
    """Adam for one parameter group (torch's update: :mod:`r3_ops.learning.adam_kernel`), over
    numpy views of the parameters, their gradients and moments, in one compiled call a step.

    State as ``torch.optim.Adam`` starts it (zero moments, step 0). Every parameter must be
    contiguous and have its gradient tensor allocated before the first step and updated in place
    afterwards (true of these networks' ``dense_layers``); a parameter whose gradient tensor was
    replaced is refused. ``tests/test_models.py`` checks the updates against ``torch.optim.Adam``.
    """

    def __init__(self, parameters: Iterator[nn.Parameter], lr: float, weight_decay: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.parameters = list(parameters)
        self.lr, self.weight_decay, self.betas, self.eps = lr, weight_decay, betas, eps
        self.exp_avgs = [torch.zeros_like(p) for p in self.parameters]
        self.exp_avg_sqs = [torch.zeros_like(p) for p in self.parameters]
        self.step_count = 0
        self._gradients: list[torch.Tensor] = []
        self._views: tuple[tuple[np.ndarray, ...], ...] = ()

    def _flat_views(self) -> tuple[tuple[np.ndarray, ...], ...]:
        gradients = [p.grad for p in self.parameters]
        if len(self._gradients) == len(gradients) and all(
                mine is theirs for mine, theirs in zip(self._gradients, gradients)):
            return self._views
        if self._gradients:
            raise RuntimeError("Adam: a parameter's gradient tensor was replaced after the first step")
        for index, (parameter, gradient) in enumerate(zip(self.parameters, gradients)):
            if gradient is None or not (parameter.is_contiguous() and gradient.is_contiguous()):
                raise ValueError(f"Adam: parameter {index} needs a contiguous gradient and layout")
        self._gradients = gradients
        self._views = tuple(tuple(t.detach().numpy().reshape(-1) for t in tensors) for tensors in
                            (self.parameters, gradients, self.exp_avgs, self.exp_avg_sqs))
        return self._views

    def step(self) -> None:
        from r3_ops.learning import adam_kernel     # numba: imported and compiled by training only
        views = self._flat_views()
        self.step_count += 1
        beta1, beta2 = self.betas
        constants = np.array([beta1, 1.0 - beta1, beta2, 1.0 - beta2, self.eps, self.weight_decay,
                              self.lr / (1.0 - beta1 ** self.step_count),
                              math.sqrt(1.0 - beta2 ** self.step_count)], dtype=views[0][0].dtype)
        adam_kernel.adam_step(*views, constants)


def _train_epoch(network: nn.Module, optimiser: _Adam, x: torch.Tensor, y: torch.Tensor,
                 order: torch.Tensor, config: TrainingConfig) -> list[float]:
    """One pass over the samples in ``order`` (members, n); returns the minibatch losses.

    The epoch's samples are gathered once, in minibatch order, so each minibatch is a slice, not a
    gather (``index_select``: a quarter of advanced indexing's time); each step is the network's
    hand-written ``gradient_step`` (the MDNs': ``minibatch_steps``) and one Adam update."""
    members, n = order.shape
    inputs = x.index_select(0, order.reshape(-1))
    if isinstance(network, MixtureDensityNetwork):
        targets = y.index_select(0, order.reshape(-1)).view(members, n, -1)
        steps = network.minibatch_steps(inputs.view(members, n, -1), targets, network.dense_layers(),
                                        config.batch_size)
    else:
        layers = network.dense_layers()
        steps = (network.gradient_step(inputs[start:start + config.batch_size], layers)
                 for start in range(0, n, config.batch_size))
    losses = []
    with torch.no_grad():
        for loss in steps:
            losses.append(loss)
            if config.gradient_clip_norm is not None:
                nn.utils.clip_grad_norm_(optimiser.parameters, config.gradient_clip_norm)
            optimiser.step()
    return losses


def train_network(kind: str, n_frames: int, inputs: np.ndarray, targets: np.ndarray,
                  config: TrainingConfig, progress: Callable[[str], None] | None = None,
                  ) -> tuple[nn.Module, list[float]]:
    """Train one network on normalised ``inputs`` (n, d) and ``targets`` (n, 2).

    Returns the network (eval mode) and its training curve: the mean minibatch loss per epoch
    (per member for the ensemble: the summed loss divided by the ensemble size).
    """
    name = f"{kind}_{n_frames}f"
    n = len(inputs)
    if n < 2:
        raise ValueError(f"{name}: {n} training samples; need at least 2")
    if inputs.shape[1] != INPUT_DIMS[n_frames]:
        raise ValueError(f"{name}: inputs have {inputs.shape[1]} columns; expected {INPUT_DIMS[n_frames]}")
    seed = _seed(kind, n_frames, config)
    with torch_settings(config.threads):
        torch.manual_seed(seed)
        network = _network(kind, n_frames, config)
        members = network.head.weight.shape[0] if isinstance(network, MixtureDensityNetwork) else 1
        x = torch.from_numpy(np.ascontiguousarray(inputs, dtype=np.float32))
        y = torch.from_numpy(np.ascontiguousarray(targets, dtype=np.float32))
        generator = torch.Generator().manual_seed(seed)
        optimiser = _Adam(network.parameters(), config.learning_rate, config.weight_decay)
        curve: list[float] = []
        network.train()
        for epoch in range(config.epochs):
            optimiser.lr = config.learning_rate if epoch < config.late_epoch else config.late_learning_rate
            order = torch.stack([torch.randperm(n, generator=generator) for _ in range(members)])
            losses = _train_epoch(network, optimiser, x, y, order, config)
            curve.append(sum(loss / members for loss in losses) / len(losses))
            if not math.isfinite(curve[-1]):
                raise ValueError(f"{name}: training loss became {curve[-1]} at epoch {epoch}")
            if progress is not None and ((epoch + 1) % 10 == 0 or epoch + 1 == config.epochs):
                progress(f"{name}: epoch {epoch + 1}/{config.epochs} loss {curve[-1]:.4f}")
        for parameter in network.parameters():
            parameter.grad = None                  # the step's gradient buffers, not part of the model
        network.eval()
    return network, curve


def payload_bytes(payload: dict) -> bytes:
    """A model artefact's payload (tensors, numbers, strings) as ``torch.save`` bytes."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return buffer.getvalue()


def read_payload(data: bytes, expected_format: str, what: str) -> dict:
    """Inverse of :func:`payload_bytes` (tensors only, no pickled code); ``what`` names the
    artefact in the error raised when its ``format`` entry is not ``expected_format``."""
    payload = torch.load(io.BytesIO(data), weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != expected_format:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"{what}: format {found!r}; expected {expected_format!r}")
    return payload


@dataclass
class ModelSet:
    """Every trained model of one protocol, with its normalisation, curves and training times."""

    config: TrainingConfig
    protocol: str
    normalisations: dict[int, Normalisation]
    networks: dict[str, nn.Module]
    reference_inputs: dict[int, np.ndarray]
    """Normalised expert training inputs per frames count (the classical detectors' data)."""
    training_curves: dict[str, list[float]] = field(default_factory=dict)
    """Mean training loss per epoch, per network (``mdn_1f``, ``vae_5f``, ``ensemble_1f`` ...)."""
    training_seconds: dict[str, float] = field(default_factory=dict)
    """Wall-clock training (fitting) seconds per model, classical detectors included."""
    classical: dict[int, ClassicalDetectors] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.classical:
            self.classical = {n: self._fit_classical(n) for n in FRAMES}

    def _fit_classical(self, n_frames: int) -> ClassicalDetectors:
        return ClassicalDetectors(
            self.reference_inputs[n_frames], n_neighbours=self.config.knn_neighbours,
            n_estimators=self.config.isolation_forest_estimators,
            seed=_seed("classical", n_frames, self.config))

    def score_inputs(self, n_frames: int, inputs: np.ndarray) -> dict[str, np.ndarray]:
        """Every per-model score (:data:`r3_ops.learning.uncertainty.SCORE_NAMES`) of raw inputs (n, d)."""
        if inputs.ndim != 2 or inputs.shape[1] != INPUT_DIMS[n_frames] or len(inputs) == 0:
            raise ValueError(f"score_inputs: inputs of shape {inputs.shape} for {n_frames} frame(s); "
                             f"expected (n >= 1, {INPUT_DIMS[n_frames]})")
        x = self.normalisations[n_frames].inputs(inputs)
        mdn = self.networks[f"mdn_{n_frames}f"]
        vae = self.networks[f"vae_{n_frames}f"]
        ensemble = self.networks[f"ensemble_{n_frames}f"]
        parts: dict[str, list[np.ndarray]] = {}
        with torch_settings(self.config.threads), torch.inference_mode():
            for start in range(0, len(x), self.config.score_batch):
                chunk = torch.from_numpy(x[start:start + self.config.score_batch])
                pi, mu, variance = (t[0].double().numpy() for t in mdn(chunk.unsqueeze(0)))
                batch = uncertainty.mixture_scores(pi, mu, variance, baseline=self.config.baseline)
                batch["vae_reconstruction"] = uncertainty.reconstruction_error(
                    chunk.numpy(), vae.reconstruct(chunk).numpy())
                members = chunk.unsqueeze(0).expand(ensemble.head.weight.shape[0], -1, -1)
                pi_e, mu_e, variance_e = (t.double() for t in ensemble(members.contiguous()))
                means = (pi_e.unsqueeze(-1) * mu_e).sum(dim=2)
                batch["ensemble_disagreement"] = uncertainty.ensemble_disagreement(means.numpy())
                batch.update(uncertainty.ensemble_mixture_scores(
                    pi_e.numpy(), mu_e.numpy(), variance_e.numpy(), baseline=self.config.baseline))
                for key, values in batch.items():
                    parts.setdefault(key, []).append(values)
        result = {key: np.concatenate(values) for key, values in parts.items()}
        result.update(self.classical[n_frames].score(x))
        return {name: result[name] for name in uncertainty.SCORE_NAMES}

    def to_bytes(self) -> bytes:
        """The whole model set as bytes (module docstring: what is stored)."""
        payload = {
            "format": _FORMAT,
            "config": dataclasses.asdict(self.config),
            "protocol": self.protocol,
            "normalisations": {str(n): {k: torch.from_numpy(np.asarray(v)) for k, v in
                                        dataclasses.asdict(norm).items()}
                               for n, norm in self.normalisations.items()},
            "networks": {name: net.state_dict() for name, net in self.networks.items()},
            "reference_inputs": {str(n): torch.from_numpy(a) for n, a in self.reference_inputs.items()},
            "training_curves": self.training_curves,
            "training_seconds": self.training_seconds,
        }
        return payload_bytes(payload)

    @classmethod
    def from_bytes(cls, data: bytes) -> ModelSet:
        """Inverse of :meth:`to_bytes`."""
        payload = read_payload(data, _FORMAT, "model set bytes")
        raw = dict(payload["config"])
        raw["vae_hidden"] = tuple(raw["vae_hidden"])
        config = TrainingConfig(**raw)
        networks: dict[str, nn.Module] = {}
        for name, state in payload["networks"].items():
            kind, frames = name.rsplit("_", 1)
            network = _network(kind, int(frames.rstrip("f")), config)
            network.load_state_dict(state)
            networks[name] = network.eval()
        normalisations = {int(n): Normalisation(**{k: v.numpy() for k, v in norm.items()})
                          for n, norm in payload["normalisations"].items()}
        return cls(config=config, protocol=payload["protocol"], normalisations=normalisations,
                   networks=networks,
                   reference_inputs={int(n): a.numpy() for n, a in payload["reference_inputs"].items()},
                   training_curves={k: list(v) for k, v in payload["training_curves"].items()},
                   training_seconds=dict(payload["training_seconds"]))


def train_on_arrays(train: dict[int, tuple[np.ndarray, np.ndarray]], protocol: str,
                    config: TrainingConfig, abnormal: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
                    progress: Callable[[str], None] | None = None) -> ModelSet:
    """Every model from raw expert training arrays ``{1: (inputs, targets), 5: (inputs, targets)}``.

    ``abnormal`` (same layout) is used only for ``normalisation="expert_abnormal"``.
    """
    for n_frames in FRAMES:
        if n_frames not in train:
            raise ValueError(f"train_on_arrays: no {n_frames}-frame training samples")
    if config.normalisation == "expert_abnormal" and abnormal is None:
        raise ValueError("train_on_arrays: normalisation 'expert_abnormal' needs abnormal samples")
    normalisations: dict[int, Normalisation] = {}
    networks: dict[str, nn.Module] = {}
    curves: dict[str, list[float]] = {}
    seconds: dict[str, float] = {}
    reference: dict[int, np.ndarray] = {}
    for n_frames in FRAMES:
        inputs, targets = train[n_frames]
        if config.normalisation == "expert_abnormal":
            extra_inputs, extra_targets = abnormal[n_frames]
            stats_inputs = np.concatenate([inputs, extra_inputs])
            stats_targets = np.concatenate([targets, extra_targets])
        else:
            stats_inputs, stats_targets = inputs, targets
        norm = Normalisation.fit(stats_inputs, stats_targets)
        normalisations[n_frames] = norm
        x, y = norm.inputs(inputs), norm.targets(targets)
        reference[n_frames] = x
        for kind in ("mdn", "vae", "ensemble"):
            name = f"{kind}_{n_frames}f"
            if progress is not None:
                progress(f"{protocol}: training {name} on {len(x)} samples")
            started = time.perf_counter()
            networks[name], curves[name] = train_network(kind, n_frames, x, y, config, progress)
            seconds[name] = time.perf_counter() - started
    started = time.perf_counter()
    models = ModelSet(config=config, protocol=protocol, normalisations=normalisations,
                      networks=networks, reference_inputs=reference, training_curves=curves,
                      training_seconds=seconds)
    models.training_seconds["classical"] = time.perf_counter() - started
    return models


def train_models(features: pl.DataFrame, protocol: str, config: TrainingConfig,
                 progress: Callable[[str], None] | None = None) -> ModelSet:
    """Every model for one protocol (``paper`` or ``blocked``) from the features table.

    Trains on the expert training samples of ``features.sample_arrays`` (1 and 5 frames).
    """
    train: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    abnormal: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for n_frames in FRAMES:
        samples = feature_stage.sample_arrays(features, n_frames, protocol, "train", expert_only=True)
        train[n_frames] = (samples.inputs, samples.targets)
        if config.normalisation == "expert_abnormal":
            test = feature_stage.sample_arrays(features, n_frames, protocol, "test")
            rows = ~test.index["is_expert"].to_numpy()
            abnormal[n_frames] = (test.inputs[rows], test.targets[rows])
    return train_on_arrays(train, protocol, config, abnormal or None, progress)


def pack_model_sets(sets: dict[str, ModelSet]) -> bytes:
    """Model sets per protocol in one zip artefact (``<protocol>.bin`` members)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
        for protocol, model_set in sets.items():
            archive.writestr(f"{protocol}.bin", model_set.to_bytes())
    return buffer.getvalue()


def unpack_model_sets(payload: bytes) -> dict[str, ModelSet]:
    """The model sets of a :func:`pack_model_sets` artefact, by protocol."""
    with zipfile.ZipFile(io.BytesIO(payload)) as archive:
        return {name.removesuffix(".bin"): ModelSet.from_bytes(archive.read(name))
                for name in archive.namelist()}


def _train_protocol(features_ipc: bytes, protocol: str,
                    training: TrainingConfig) -> bytes:
    """One protocol's models, in a worker process (one torch thread per process)."""
    table = pl.read_ipc(io.BytesIO(features_ipc))
    return train_models(table, protocol, training).to_bytes()


def train_protocols(table: pl.DataFrame, training: TrainingConfig,
                    log=print) -> dict[str, ModelSet]:
    """Both protocols' models, trained side by side on up to one core each
    (:func:`r3_ops.learning.parallel.run_on_cores`; results equal sequential training with one
    torch thread)."""
    single = dataclasses.replace(training, threads=1)
    if worker_count(len(feature_stage.PROTOCOLS)) < 2:   # here, with per-epoch progress lines
        return {p: train_models(table, p, single, progress=log) for p in feature_stage.PROTOCOLS}
    buffer = io.BytesIO()
    table.write_ipc(buffer)
    payload = buffer.getvalue()
    protocols = list(feature_stage.PROTOCOLS)

    def done(index: int, data: bytes) -> None:
        seconds = sum(ModelSet.from_bytes(data).training_seconds.values())
        log(f"{protocols[index]}: trained in {seconds:.0f} s")

    results = run_on_cores(_train_protocol, [(payload, p, single) for p in protocols], done=done)
    return {p: ModelSet.from_bytes(data) for p, data in zip(protocols, results)}
