"""The ``published`` variant: the authors' public experiment code, re-implemented detail by detail.

REFERENCE §7 ("Published baseline details") and issue 14. The reference is
jeongeun980906/R3-Driving-Dataset-Abnormal-Experiments at commit 923d0b2 (read, never copied);
citations below name the file (and the line where the stored copy allowed it):

- ``tools/mixquality.py`` (the R3-release loader, ``load_expert_dataset`` /
  ``load_negative_dataset`` / ``MixQuality``), the data;
- ``MDN/network.py`` and ``MDN/loss.py``, the mixture density network and its scores;
- ``VAE/network.py`` and ``VAE/loss.py``, the auto-encoder and its score;
- ``solver.py`` and ``main.py`` (argument defaults), training; ``script/run.sh``, the runs
  behind the paper (the MDN with the defaults, the VAE sizes).

What it does, in the authors' words turned into arrays:

**Windows** (:func:`windows`). Per scenario of ``n`` frames (numbered from 1) the loader builds
one sample per start frame ``seq = 1 .. n - frames`` (``range(1, n + 1 - frame)``), holding frames
``seq .. seq + frames - 1``: the last frame of every scenario is never used (for one frame too).
A frame contributes, in this order, ``ax, omega`` (only if it is not the window's last frame),
then ``v, decision, deviation`` and five vehicles ``x, y, theta, v, ax, omega`` in the frame's
list order, zeros for missing vehicles, headings as stored (not wrapped). The target is the last
frame's ``(ax, omega)``. 33 values for one frame, ``4 * (2 + 33) + 33 = 173`` for five.
Scenarios are taken in list order ``expert/scenario_001 .. 013``, ``abnormal/scenario_001 ..
369`` (sorted scenario names here). The input is the project's features table built with
``FeatureConfig(dummies="baseline", wrap_heading=False)`` (:data:`FEATURES`), whose columns hold
exactly these values.

**Normalisation**: per dimension, mean and (unbiased, ``torch.std``) standard deviation of all
expert and all abnormal windows together, for inputs and targets; ``x[x != x] = 0`` turns the 0/0
of a constant dimension into 0 (``MixQuality.normaize``).

**Split**: ``torch.manual_seed(seed)`` then one ``torch.randperm`` over all expert windows (not
per scenario); the first ``int(0.8 * n)`` are training, in that order (the training DataLoader
does not shuffle: every epoch visits the same minibatches), the rest the expert test set; the
abnormal test set is every abnormal window (``MixQuality.load``). One-frame and five-frame
samples have different counts, hence different permutations and different expert test frames.

**MDN** (``MDN/network.py``): hidden ``Linear -> ReLU -> Dropout(0.25)`` twice (128, 128), heads
``pi = softmax``, ``mu`` (K x D, component-major), ``sigma = sig_max * (sigmoid + 1e-8)``, a
standard deviation. ``init_param``: Kaiming-normal weights, zero biases, then the means' bias from
U(-3, 3). Loss (``MDN/loss.py mdn_loss``): ``-log(clamp(sum_k pi_k prod_d N(y_d; mu, sigma),
1e-8))`` computed in probability space, mean over the minibatch.

**VAE** (``VAE/network.py``): encoder ``Linear(h) -> ReLU`` then two linear heads (mean, log
variance of z), decoder ``Linear(h) -> ReLU -> Linear`` (linear output), Kaiming-normal weights and
zero biases; one hidden layer of 128 with z = 32 (one frame), 256 with z = 128 (five frames).
Trained on the squared error summed over the input dims (mean over the minibatch), no KL term.

**Training** (``solver.py``): Adam(lr 1e-3, weight decay 1e-4, eps 1e-8), StepLR(step 50, gamma
0.9) stepped per epoch, 100 epochs, batch 128. Gradient clipping at norm 1
(``torch.nn.utils.clip_grad_norm_(..., self.CLIP)``, ``self.CLIP = 1``) is active in
``train_VAE``; in ``train_mdn`` of commit 923d0b2 the same line is commented out, so the MDN is
trained without clipping (:attr:`PublishedConfig.mdn_gradient_clip_norm`; the issue text says
"clipping at norm 1", the code at that commit does not clip the MDN).

**Scores** (``MDN/loss.py mdn_uncertainties``, ``solver.py eval_ood_mdn``, ``VAE/loss.py
VAE_eval``): ``pi' = softmax(0.1 * pi)`` of the already-softmaxed weights; per action dimension
epistemic ``sqrt(sum_j pi'_j (mu_j - sum_k pi'_k mu_k)^2)`` and aleatoric ``sqrt(sum_j pi'_j
sigma_j)`` (sigma, not sigma squared), then the maximum over the two dimensions; pi entropy
``-sum_j pi'_j log(pi'_j + 1e-8)``. Reconstruction: the VAE decodes a *sampled* z (its
``forward``), score ``mean_d (sigmoid(x_d / 10) - sigmoid(x_hat_d / 10))^2`` (checked against the
golden file of the authors' scoring functions).

**Random draws, in the authors' order** (``main.py``: ``torch.manual_seed(SEED)``, one process
per network). Every draw comes from torch's default CPU generator, seeded with
:attr:`PublishedConfig.seed` (``SEED``) at the start of each network's training, and follows the
sequence a CPU run of their code makes: the loader's ``randperm`` over the expert windows (made
three times, reseeded before the second and third: one net permutation); the network's
construction (``nn.Linear``'s default initialisation, layer by layer) and ``init_param``
(Kaiming-normal weights, the means' bias); then per epoch one draw for the training
``DataLoader``'s new iterator (``_BaseDataLoaderIter`` draws its base seed, one int64, even without
shuffling), the dropout masks (MDN) or sampled z (VAE) of every minibatch, and the per-epoch
evaluations over the training, expert-test and abnormal loaders (``test_eval_mdn`` /
``test_eval_VAE``: an iterator each; the VAE samples z there too, one ``(batch, z)`` normal draw per
minibatch). The VAE's scores continue that stream (``eval_func(test_e_iter)``, then
``test_n_iter``): the generator's state after training is stored with the model. So seed ``s``
starts, splits and drops out like their CPU run with ``SEED = s``
(``tests/test_published.py`` trains their loop with torch's own ``DataLoader`` beside
:func:`train_network`: the same weights bit for bit). Their published runs were on CUDA, where the
initialisation (made after ``.to('cuda')``) and the dropout masks come from the GPU's generator:
not reproducible on a CPU. torch runs with deterministic algorithms and a fixed thread count;
reruns on the same machine and torch build are bit-identical.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
import polars as pl
import torch
from torch import nn

from r3_ops.core.categories import CATEGORY_NAMES
from r3_ops.learning.models import payload_bytes, read_payload, torch_settings
from r3_ops.learning.parallel import run_on_cores, worker_count
from r3_ops.config.learning import PUBLISHED_FEATURES as FEATURES
from r3_ops.config.learning import PublishedConfig

__all__ = ["PublishedConfig", "FEATURES", "Windows", "windows", "mixture_uncertainties",
           "reconstruction_score", "train_published", "PublishedModels", "vae_reconstructions",
           "score_published", "published_metric_table", "paper_comparison", "SCORE_NAMES"]


SCORE_NAMES: tuple[str, ...] = ("mdn_epistemic", "mdn_aleatoric", "mdn_pi_entropy",
                                "vae_reconstruction")
"""The published scores (``eval_ood_mdn``: epis, alea, pi_entropy; ``eval_ood_VAE``: recon)."""

INDEX_COLUMNS: tuple[str, ...] = ("scenario", "frame", "partition_key", "is_expert",
                                  *CATEGORY_NAMES)

_AUTHOR_STATE_ORDER: tuple[int, ...] = (0, 2, 1, *range(3, 33))
"""The project's state columns (s00 speed, s01 deviation, s02 decision, vehicles) in the loader's
order ``v, decision, deviation, vehicles`` (``tools/mixquality.py``, ``data.append`` sequence)."""

_FORMAT = "r3-published-2"


# ---------------------------------------------------------------------------------------------
# scoring functions (the golden file's oracle)

def mixture_uncertainties(pi: np.ndarray, mu: np.ndarray, sigma: np.ndarray,
                          config: PublishedConfig = PublishedConfig()) -> dict[str, np.ndarray]:
    """``mdn_epistemic``, ``mdn_aleatoric``, ``mdn_pi_entropy`` (n,) of mixtures ``pi`` (n, K)
    (already a softmax), ``mu`` and ``sigma`` (n, K, D), sigma a standard deviation."""
    pi = np.asarray(pi, dtype=np.float64)
    mu = np.asarray(mu, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    logits = config.pi_temperature * pi
    flat = np.exp(logits - logits.max(axis=1, keepdims=True))
    flat /= flat.sum(axis=1, keepdims=True)
    weights = flat[:, :, None]
    mean = np.sum(weights * mu, axis=1, keepdims=True)
    epistemic = np.sqrt(np.sum(weights * (mu - mean) ** 2, axis=1)).max(axis=1)
    aleatoric = np.sqrt(np.sum(weights * sigma, axis=1)).max(axis=1)
    entropy = -np.sum(flat * np.log(flat + config.entropy_epsilon), axis=1)
    return {"mdn_epistemic": epistemic, "mdn_aleatoric": aleatoric, "mdn_pi_entropy": entropy}


def reconstruction_score(inputs: np.ndarray, reconstructions: np.ndarray,
                         config: PublishedConfig = PublishedConfig()) -> np.ndarray:
    """``mean_d (sigmoid(x / T) - sigmoid(x_hat / T))^2`` per row, T = 10: (n, d) -> (n,)."""
    t = config.reconstruction_temperature

    def squash(values: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-np.asarray(values, dtype=np.float64) / t))
    return np.mean((squash(inputs) - squash(reconstructions)) ** 2, axis=1)


# ---------------------------------------------------------------------------------------------
# data

@dataclass(frozen=True)
class Windows:
    """Samples of one window length: raw ``inputs`` (n, d) and ``targets`` (n, 2), float32, and
    ``index`` (one row per sample, :data:`INDEX_COLUMNS`, ``frame`` = the window's last frame)."""

    inputs: np.ndarray
    targets: np.ndarray
    index: pl.DataFrame


def windows(features: pl.DataFrame, n_frames: int) -> Windows:
    """Every window of ``n_frames`` as the authors' loader builds it (module docstring), expert
    scenarios first, then abnormal, each in scenario name order."""
    if n_frames < 1:
        raise ValueError(f"published windows: n_frames {n_frames}; expected >= 1")
    states = [f"s{i:02d}" for i in range(33)]
    missing = [c for c in (*INDEX_COLUMNS, *states, "a0", "a1") if c not in features.columns]
    if missing:
        raise ValueError(f"published windows: features lack columns {missing}")
    table = features.sort(~pl.col("is_expert"), "scenario", "frame", maintain_order=True)
    scenario = table["scenario"].to_numpy()
    frame = table["frame"].cast(pl.Int64).to_numpy()
    starts = np.flatnonzero(np.r_[True, scenario[1:] != scenario[:-1]])
    stops = np.r_[starts[1:], len(table)]
    for start, stop in zip(starts, stops):
        if frame[start] != 1 or np.any(np.diff(frame[start:stop]) != 1):
            raise ValueError(f"published windows: scenario {scenario[start]!r} frames are not "
                             f"1 .. n without gaps (the loader reads frames by number)")
    # window start rows: seq = 1 .. n - n_frames (1-based) in every scenario
    first = np.concatenate([np.arange(a, b - n_frames) for a, b in zip(starts, stops)]
                           ).astype(np.int64)
    state = table.select(states).to_numpy().astype(np.float32)[:, _AUTHOR_STATE_ORDER]
    action = table.select("a0", "a1").to_numpy().astype(np.float32)
    parts = []
    for it in range(n_frames):
        rows = first + it
        if it < n_frames - 1:
            parts.append(action[rows])
        parts.append(state[rows])
    last = first + n_frames - 1
    inputs = np.ascontiguousarray(np.concatenate(parts, axis=1), dtype=np.float32)
    return Windows(inputs=inputs, targets=np.ascontiguousarray(action[last]),
                   index=table[last].select(INDEX_COLUMNS))


def _normaliser(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean, unbiased std) per column, as ``torch.mean`` / ``torch.std`` over dim 0 (float32)."""
    tensor = torch.from_numpy(np.ascontiguousarray(values, dtype=np.float32))
    return tensor.mean(dim=0).numpy(), tensor.std(dim=0).numpy()


def _normalise(values: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """``(x - mean) / std`` with NaN (0 / 0 of a constant dimension) set to 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (np.asarray(values, dtype=np.float32) - mean) / std
    out[np.isnan(out)] = 0.0
    return out.astype(np.float32)


def split_expert(n_expert: int, config: PublishedConfig) -> tuple[np.ndarray, np.ndarray]:
    """(train rows in training order, test rows) of ``n_expert`` expert windows:
    ``torch.manual_seed(seed); torch.randperm(n)``, first ``int(0.8 n)`` for training."""
    generator = torch.Generator().manual_seed(config.seed)
    permutation = torch.randperm(n_expert, generator=generator).numpy()
    cut = int(n_expert * config.train_fraction)
    return permutation[:cut], permutation[cut:]


# ---------------------------------------------------------------------------------------------
# networks

class PublishedMDN(nn.Module):
    """``MDN/network.py MixtureDensityNetwork`` with ReLU (as ``solver.py`` builds it)."""

    def __init__(self, n_in: int, config: PublishedConfig, n_out: int = 2) -> None:
        super().__init__()
        self.k, self.d = config.components, n_out
        self.sigma_max, self.sigma_floor = config.sigma_max, config.sigma_floor
        layers: list[nn.Module] = []
        width = n_in
        for hidden in config.mdn_hidden:
            layers += [nn.Linear(width, hidden), nn.ReLU(), nn.Dropout(config.dropout)]
            width = hidden
        self.body = nn.Sequential(*layers)
        self.fc_pi = nn.Linear(width, self.k)
        self.fc_mu = nn.Linear(width, self.k * n_out)
        self.fc_sigma = nn.Linear(width, self.k * n_out)
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.kaiming_normal_(module.weight)
                nn.init.zeros_(module.bias)
        low, high = config.mu_bias_range
        with torch.no_grad():
            self.fc_mu.bias.uniform_(low, high)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = self.body(x)
        pi = torch.softmax(self.fc_pi(h), dim=1)
        mu = self.fc_mu(h).reshape(-1, self.k, self.d)
        sigma = self.sigma_max * (torch.sigmoid(self.fc_sigma(h).reshape(-1, self.k, self.d))
                                  + self.sigma_floor)
        return pi, mu, sigma


_ONE_OVER_SQRT_2PI = 1.0 / math.sqrt(2 * math.pi)
"""``MDN/loss.py``: ``ONEOVERSQRT2PI`` (the density is computed in their operation order)."""


def _mdn_nll(pi: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor, y: torch.Tensor,
             floor: float) -> torch.Tensor:
    """``MDN/loss.py mdn_loss``: per-sample NLL in probability space with the 1e-8 clamp."""
    density = _ONE_OVER_SQRT_2PI * torch.exp(-0.5 * ((y.unsqueeze(1) - mu) / sigma) ** 2) / sigma
    prob = torch.sum(torch.prod(density, dim=2) * pi, dim=1)
    return -torch.log(torch.clamp(prob, min=floor))


class PublishedVAE(nn.Module):
    """``VAE/network.py VAE`` with one hidden layer (``h_dim`` a one-element list)."""

    def __init__(self, n_in: int, hidden: int, latent: int) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU())
        self.fc_mean = nn.Linear(hidden, latent)
        self.fc_log_var = nn.Linear(hidden, latent)
        self.decoder = nn.Sequential(nn.Linear(latent, hidden), nn.ReLU(),
                                     nn.Linear(hidden, n_in))
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.kaiming_normal_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Reconstruction from a sampled ``z = mean + exp(log_var / 2) * eps``."""
        h = self.encoder(x)
        mean, log_var = self.fc_mean(h), self.fc_log_var(h)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        return self.decoder(mean + eps * torch.exp(log_var / 2))


def _loader_iterator_draw(generator: torch.Generator | None = None) -> None:
    """The draw a new ``torch.utils.data.DataLoader`` iterator makes (its base seed, one int64 from
    the default generator, ``_BaseDataLoaderIter.__init__``), shuffling or not."""
    torch.empty((), dtype=torch.int64).random_(generator=generator)


def _evaluation_draws(kind: str, n_samples: int, latent: int, batch_size: int) -> None:
    """The draws of one evaluation pass of ``solver.py`` over ``n_samples`` in eval mode: the
    loader's iterator, and for the VAE (which samples z in eval mode too) one ``(batch, z)`` normal
    draw per minibatch; the MDN draws nothing else without dropout."""
    _loader_iterator_draw()
    if kind == "vae":
        for start in range(0, n_samples, batch_size):
            torch.randn(min(batch_size, n_samples - start), latent)


def _network(kind: str, n_frames: int, n_in: int, config: PublishedConfig) -> nn.Module:
    if kind == "mdn":
        return PublishedMDN(n_in, config)
    hidden, latent = config.vae_size(n_frames)
    return PublishedVAE(n_in, hidden, latent)


def optimiser_step(network: nn.Module, optimiser: torch.optim.Optimizer, loss: torch.Tensor,
                   clip: float | None) -> None:
    """One update as ``solver.py`` makes it: ``zero_grad``, ``backward``, then (if ``clip`` is set)
    ``clip_grad_norm_(parameters, clip)`` on the total norm, then ``step``. ``train_VAE`` clips
    (``self.CLIP = 1``); ``train_mdn`` at 923d0b2 has the clipping line commented out (so has the
    earlier stored ``solver.py`` that first builds frame windows with ``mixquality_dataset(...,
    frame=...)``; only older ones, on the ``total_dataset`` loader, clip the MDN, at
    ``self.CLIP = 0.1``)."""
    optimiser.zero_grad()
    loss.backward()
    if clip is not None:
        nn.utils.clip_grad_norm_(network.parameters(), clip, foreach=True)
    optimiser.step()


def train_network(kind: str, n_frames: int, x: np.ndarray, y: np.ndarray,
                  config: PublishedConfig, progress: Callable[[str], None] | None = None,
                  held_out: tuple[int, int] = (0, 0)
                  ) -> tuple[nn.Module, list[float], torch.Tensor]:
    """One published network (``mdn`` or ``vae``) on normalised training samples in their fixed
    order, with the authors' random draws (module docstring); ``held_out``: the numbers of
    expert-test and abnormal windows their per-epoch evaluations pass over.

    Returns the network in eval mode, the mean minibatch loss per epoch, and the generator's state
    after training (where the authors' scoring of this network continues)."""
    n_test, n_abnormal = held_out
    latent = config.vae_size(n_frames)[1] if kind == "vae" else 0
    with torch_settings(config.threads):
        torch.manual_seed(config.seed)          # main.py: torch.manual_seed(SEED)
        torch.randperm(len(x) + n_test)         # the loader's split (MixQuality.load)
        network = _network(kind, n_frames, x.shape[1], config)
        # foreach: the multi-tensor form of the same update (the authors' default loop over the
        # parameters gives the same bits; tests/test_published.py), 8-10 % faster here
        optimiser = torch.optim.Adam(network.parameters(), lr=config.learning_rate,
                                     weight_decay=config.weight_decay, eps=config.adam_eps,
                                     foreach=True)
        scheduler = torch.optim.lr_scheduler.StepLR(optimiser, step_size=config.lr_step,
                                                    gamma=config.lr_gamma)
        clip = config.mdn_gradient_clip_norm if kind == "mdn" else config.vae_gradient_clip_norm
        inputs = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
        targets = torch.from_numpy(np.ascontiguousarray(y, dtype=np.float32))
        curve: list[float] = []
        network.train()
        for epoch in range(config.epochs):
            total, batches = 0.0, 0
            _loader_iterator_draw()                              # for batch in self.train_iter
            for start in range(0, len(inputs), config.batch_size):
                batch = inputs[start:start + config.batch_size]
                if kind == "mdn":
                    pi, mu, sigma = network(batch)
                    loss = _mdn_nll(pi, mu, sigma, targets[start:start + config.batch_size],
                                    config.likelihood_floor).mean()
                else:
                    loss = ((network(batch) - batch) ** 2).sum(dim=1).mean()
                optimiser_step(network, optimiser, loss, clip)
                total += float(loss.item())
                batches += 1
            scheduler.step()
            for n_samples in (len(inputs), n_test, n_abnormal):   # test_eval_* after each epoch
                _evaluation_draws(kind, n_samples, latent, config.batch_size)
            curve.append(total / batches)
            if not math.isfinite(curve[-1]):
                raise ValueError(f"published {kind}_{n_frames}f: loss {curve[-1]} at epoch {epoch}")
            if progress is not None and ((epoch + 1) % 10 == 0 or epoch + 1 == config.epochs):
                progress(f"published {kind}_{n_frames}f: epoch {epoch + 1}/{config.epochs} "
                         f"loss {curve[-1]:.4f}")
        network.eval()
        state = torch.get_rng_state()
    return network, curve, state


# ---------------------------------------------------------------------------------------------
# the trained variant

@dataclass
class PublishedModels:
    """Networks, normalisation and split of every window length."""

    config: PublishedConfig
    networks: dict[str, nn.Module]
    normalisation: dict[int, dict[str, np.ndarray]]
    """Per frames: ``input_mean``, ``input_std``, ``target_mean``, ``target_std``."""
    test_expert_rows: dict[int, np.ndarray]
    """Per frames: rows of the expert windows held out for testing (into :func:`windows`)."""
    generator_states: dict[str, torch.Tensor]
    """Per network: torch's generator state after its training (the VAE's scores draw z from it,
    as the authors' scoring continues their training's stream)."""
    training_curves: dict[str, list[float]] = field(default_factory=dict)
    training_seconds: dict[str, float] = field(default_factory=dict)

    def to_bytes(self) -> bytes:
        payload = {
            "format": _FORMAT,
            "config": json.dumps(dataclasses.asdict(self.config)),
            "networks": {name: net.state_dict() for name, net in self.networks.items()},
            "normalisation": {str(n): {k: torch.from_numpy(np.asarray(v)) for k, v in s.items()}
                              for n, s in self.normalisation.items()},
            "test_expert_rows": {str(n): torch.from_numpy(r) for n, r in
                                 self.test_expert_rows.items()},
            "generator_states": self.generator_states,
            "training_curves": self.training_curves,
            "training_seconds": self.training_seconds,
        }
        return payload_bytes(payload)

    @classmethod
    def from_bytes(cls, data: bytes) -> PublishedModels:
        """Inverse of :meth:`to_bytes`."""
        payload = read_payload(data, _FORMAT, "published model bytes")
        raw = json.loads(payload["config"])
        raw["mdn_hidden"] = tuple(raw["mdn_hidden"])
        raw["mu_bias_range"] = tuple(raw["mu_bias_range"])
        raw["vae_layers"] = tuple(tuple(v) for v in raw["vae_layers"])
        raw["frames"] = tuple(raw["frames"])
        config = PublishedConfig(**raw)
        normalisation = {int(n): {k: v.numpy() for k, v in s.items()}
                         for n, s in payload["normalisation"].items()}
        networks = {}
        for name, state in payload["networks"].items():
            kind, frames = name.rsplit("_", 1)
            n_frames = int(frames.rstrip("f"))
            n_in = len(normalisation[n_frames]["input_mean"])
            network = _network(kind, n_frames, n_in, config)
            network.load_state_dict(state)
            networks[name] = network.eval()
        return cls(config=config, networks=networks, normalisation=normalisation,
                   test_expert_rows={int(n): r.numpy() for n, r in
                                     payload["test_expert_rows"].items()},
                   generator_states=dict(payload["generator_states"]),
                   training_curves={k: list(v) for k, v in payload["training_curves"].items()},
                   training_seconds=dict(payload["training_seconds"]))


def _prepared(features: pl.DataFrame, n_frames: int, config: PublishedConfig
              ) -> tuple[Windows, dict[str, np.ndarray], np.ndarray, np.ndarray]:
    samples = windows(features, n_frames)
    input_mean, input_std = _normaliser(samples.inputs)
    target_mean, target_std = _normaliser(samples.targets)
    stats = {"input_mean": input_mean, "input_std": input_std,
             "target_mean": target_mean, "target_std": target_std}
    expert_rows = np.flatnonzero(samples.index["is_expert"].to_numpy())
    train, test = split_expert(len(expert_rows), config)
    return samples, stats, expert_rows[train], expert_rows[test]


def _train_job(kind: str, n_frames: int, x: np.ndarray, y: np.ndarray, config: PublishedConfig,
               held_out: tuple[int, int], progress: Callable[[str], None] | None = None
               ) -> tuple[nn.Module, list[float], float, torch.Tensor]:
    """One network of :func:`train_published` (a worker process's job): network, curve, seconds,
    generator state."""
    started = time.perf_counter()
    network, curve, state = train_network(kind, n_frames, x, y, config, progress, held_out)
    return network, curve, time.perf_counter() - started, state


_LONGEST_FIRST: tuple[str, ...] = ("vae_5f", "mdn_5f", "mdn_1f", "vae_1f")
"""The order the networks start in, longest first (on the release, one core: vae_5f 101 s, mdn_5f
66 s, mdn_1f 62 s, vae_1f 44 s): two cores then finish {vae_5f, vae_1f} and {mdn_5f, mdn_1f}
together."""


def train_published(features: pl.DataFrame, config: PublishedConfig = PublishedConfig(),
                    progress: Callable[[str], None] | None = None,
                    workers: int | None = None) -> PublishedModels:
    """MDN and VAE per window length, trained the authors' way on ``features`` (built with
    :data:`FEATURES`, the whole release: the normalisation covers every window).

    The networks train side by side on ``workers`` cores (default: all;
    :func:`r3_ops.learning.parallel.run_on_cores`) in :data:`_LONGEST_FIRST` order; the result
    does not depend on it."""
    normalisation: dict[int, dict[str, np.ndarray]] = {}
    test_rows: dict[int, np.ndarray] = {}
    jobs: dict[str, tuple] = {}
    for n_frames in config.frames:
        samples, stats, train, test = _prepared(features, n_frames, config)
        if len(train) < 2:
            raise ValueError(f"published {n_frames}f: {len(train)} expert training windows")
        normalisation[n_frames], test_rows[n_frames] = stats, test
        x = _normalise(samples.inputs[train], stats["input_mean"], stats["input_std"])
        y = _normalise(samples.targets[train], stats["target_mean"], stats["target_std"])
        held_out = (len(test), int((~samples.index["is_expert"]).sum()))
        for kind in ("mdn", "vae"):
            jobs[f"{kind}_{n_frames}f"] = (kind, n_frames, x, y, config, held_out)
    names = list(jobs)                                   # the models' order: 1f, then 5f
    started = sorted(names, key=lambda n: _LONGEST_FIRST.index(n) if n in _LONGEST_FIRST else -1)
    if progress is not None:
        progress(f"published: training {', '.join(started)} ({config.epochs} epochs)")

    def done(index: int, result: tuple) -> None:
        if progress is not None:
            progress(f"published {started[index]}: trained in {result[2]:.0f} s, "
                     f"final loss {result[1][-1]:.4f}")

    if worker_count(len(jobs), workers) < 2:               # here, with per-epoch progress lines
        jobs = {n: (*job, progress) for n, job in jobs.items()}
    results = dict(zip(started, run_on_cores(_train_job, [jobs[n] for n in started],
                                             workers=workers, done=done)))
    return PublishedModels(config=config, networks={n: results[n][0] for n in names},
                           normalisation=normalisation, test_expert_rows=test_rows,
                           generator_states={n: results[n][3] for n in names},
                           training_curves={n: results[n][1] for n in names},
                           training_seconds={n: results[n][2] for n in names})


def vae_reconstructions(vae: nn.Module, loaders: tuple[torch.Tensor, ...], state: torch.Tensor,
                        batch_size: int) -> np.ndarray:
    """Reconstructions of the rows of ``loaders`` (each a loader's samples, in order) as the
    authors' scoring makes them: a generator in ``state`` (after training), per loader one iterator
    draw, then one sampled z per minibatch of ``batch_size``. (n, d) float32."""
    generator = torch.Generator()
    generator.set_state(state)
    out = []
    with torch.no_grad():
        for samples in loaders:
            _loader_iterator_draw(generator)
            out += [vae(samples[start:start + batch_size], generator).numpy()
                    for start in range(0, len(samples), batch_size)]
    return np.concatenate(out) if out else np.zeros((0, 0), np.float32)


def score_published(models: PublishedModels, features: pl.DataFrame) -> pl.DataFrame:
    """Scores of the test windows (held-out expert and every abnormal window) per window length.

    Rows: :data:`INDEX_COLUMNS`, ``frames`` (window length), then :data:`SCORE_NAMES` (float64).
    One-frame and five-frame rows cover different expert frames (separate permutations). The
    VAE's z is drawn per minibatch of ``batch_size`` from its generator state after training,
    expert test windows first (``main.py``: ``eval_func(test_e_iter)``, then ``test_n_iter``).
    """
    config = models.config
    tables = []
    for n_frames in config.frames:
        samples = windows(features, n_frames)
        abnormal = np.flatnonzero(~samples.index["is_expert"].to_numpy())
        rows = np.concatenate([models.test_expert_rows[n_frames], abnormal])
        stats = models.normalisation[n_frames]
        x = _normalise(samples.inputs[rows], stats["input_mean"], stats["input_std"])
        mdn, vae = models.networks[f"mdn_{n_frames}f"], models.networks[f"vae_{n_frames}f"]
        with torch_settings(config.threads), torch.no_grad():
            tensor = torch.from_numpy(x)
            pi, mu, sigma = (t.double().numpy() for t in mdn(tensor))
            result = mixture_uncertainties(pi, mu, sigma, config)
            n_test = len(models.test_expert_rows[n_frames])
            reconstructed = vae_reconstructions(
                vae, (tensor[:n_test], tensor[n_test:]),
                models.generator_states[f"vae_{n_frames}f"], config.batch_size)
            result["vae_reconstruction"] = reconstruction_score(x, reconstructed, config)
        tables.append(samples.index[rows].with_columns(
            pl.lit(n_frames, dtype=pl.Int32).alias("frames"),
            *[pl.Series(name, result[name], dtype=pl.Float64) for name in SCORE_NAMES]))
    return pl.concat(tables)


def published_metric_table(scores: pl.DataFrame) -> pl.DataFrame:
    """The metric table (``r3_ops.learning.metrics.metric_table`` layout) of :func:`score_published`
    scores, each window length on its own test set."""
    from r3_ops.learning import metrics

    parts = []
    for n_frames in sorted(scores["frames"].unique().to_list()):
        chosen = scores.filter(pl.col("frames") == n_frames).drop("frames").rename(
            {name: f"{name}_{n_frames}f" for name in SCORE_NAMES})
        parts.append(metrics.metric_table(chosen))
    order = {name: i for i, name in enumerate(SCORE_NAMES)}
    table = pl.concat(parts)
    return table.with_columns(pl.col("score").replace_strict(order, return_dtype=pl.Int32)
                              .alias("_order")).sort("_order", "frames").drop("_order")


# ---------------------------------------------------------------------------------------------
# comparison with the paper

PAPER_SCORES: dict[str, str] = {"epistemic": "mdn_epistemic", "aleatoric": "mdn_aleatoric",
                                "pi_entropy": "mdn_pi_entropy", "recon": "vae_reconstruction"}
"""Row names of ``paper_table3.json`` -> score names here."""

PAPER_COLUMNS: dict[str, str] = {"straight/unstable_driving": "straight_unstable_driving",
                                 "straight/failing_lane_keeping": "straight_failing_lane_keeping",
                                 "straight/near_collision": "straight_near_collision",
                                 "cross/unstable_driving": "crossroad_unstable_driving",
                                 "cross/failing_lane_keeping": "crossroad_failing_lane_keeping",
                                 "straight/dangerous_lane_changing":
                                     "straight_dangerous_lane_changing",
                                 "straight/dangerous_overtaking": "straight_dangerous_overtaking",
                                 "cross/near_collision": "crossroad_near_collision"}
"""Column names of ``paper_table3.json`` -> category names here."""


def paper_comparison(table: pl.DataFrame, paper: Mapping) -> pl.DataFrame:
    """One row per paper cell: score, frames, category, paper / ours / difference (ours - paper)
    of AUROC and AUPR (null where our test set has no frame of the category). ``table``: a metric table (:func:`published_metric_table`); ``paper``: the
    parsed ``paper_table3.json``."""
    rows = []
    for entry in paper["rows"]:
        score = PAPER_SCORES[entry["score"]]
        ours = table.filter((pl.col("score") == score) & (pl.col("frames") == entry["frames"]))
        if len(ours) != 1:
            raise ValueError(f"paper_comparison: metric table has {len(ours)} rows for {score} "
                             f"{entry['frames']}f; expected 1")
        for column, auroc, aupr in zip(paper["columns"], entry["auroc"], entry["aupr"]):
            category = PAPER_COLUMNS[column]
            our_auroc, our_aupr = ours[f"{category}_auroc"][0], ours[f"{category}_aupr"][0]
            rows.append({"score": score, "frames": entry["frames"], "category": category,
                         "paper_auroc": auroc, "auroc": our_auroc,
                         "d_auroc": None if our_auroc is None else our_auroc - auroc,
                         "paper_aupr": aupr, "aupr": our_aupr,
                         "d_aupr": None if our_aupr is None else our_aupr - aupr})
    return pl.DataFrame(rows, schema={"score": pl.String, "frames": pl.Int32, "category": pl.String,
                                      "paper_auroc": pl.Float64, "auroc": pl.Float64,
                                      "d_auroc": pl.Float64, "paper_aupr": pl.Float64,
                                      "aupr": pl.Float64, "d_aupr": pl.Float64})


def comparison_summary(comparison: pl.DataFrame) -> dict[str, float]:
    """Mean and max absolute differences over the cells that have a value."""
    return {"cells": int(comparison["d_auroc"].is_not_null().sum()),
            "mean_abs_d_auroc": float(comparison["d_auroc"].abs().mean()),
            "max_abs_d_auroc": float(comparison["d_auroc"].abs().max()),
            "mean_abs_d_aupr": float(comparison["d_aupr"].abs().mean()),
            "max_abs_d_aupr": float(comparison["d_aupr"].abs().max())}
