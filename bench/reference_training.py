"""Main's training step before issue 15 (commit 4910e51), kept as the benchmarks' reference.

Not production code: ``bench_models.py`` times it against :func:`r3_ops.learning.models.train_network`
in the same run, and ``bench_models_equivalence.py`` trains both on the same data and compares
scores. The networks are built by the production code (``models._network``: same parameters, same
initialisation from the same seed); what is kept here is the old way of training them: the MDN's
forward and loss through autograd (softmax, clamped log, logsumexp; the single MDN through the
batched ensemble code with one member), a gather per minibatch, ``torch.optim.Adam(fused=True)``
and a ``loss.item()`` per step.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from r3_ops.learning import models


def mdn_forward(network: models.MixtureDensityNetwork, x: torch.Tensor):
    """Main's ``MixtureDensityNetwork.forward``: x (members, batch, n_in)."""
    for layer in network.hidden:
        x = network.dropout(torch.relu(torch.baddbmm(layer.bias, x, layer.weight)))
    out = torch.baddbmm(network.head.bias, x, network.head.weight)
    k, d = network.components, models.ACTION_DIM
    logits = out[..., :k]
    mu = out[..., k:k + k * d].unflatten(-1, (k, d))
    raw = out[..., k + k * d:].unflatten(-1, (k, d))
    if network.sigma_max is None:
        sigma = nn.functional.softplus(raw) + 1e-3
    else:
        sigma = network.sigma_max * torch.sigmoid(raw) + 1e-4
    return torch.softmax(logits, dim=-1), mu, sigma ** 2


def mdn_loss(network: models.MixtureDensityNetwork, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Main's ``MixtureDensityNetwork.loss``."""
    pi, mu, variance = mdn_forward(network, x)
    y = y.unsqueeze(-2)
    log_normal = -0.5 * (((y - mu) ** 2) / variance + torch.log(variance)
                         + math.log(2 * math.pi)).sum(-1)
    log_likelihood = torch.logsumexp(torch.log(pi.clamp_min(1e-30)) + log_normal, dim=-1)
    return -log_likelihood.mean(dim=1).sum()


def vae_loss(network: models.VariationalAutoEncoder, x: torch.Tensor) -> torch.Tensor:
    """Main's ``VariationalAutoEncoder.loss``."""
    mean, log_var = network.encoder(x).chunk(2, dim=-1)
    if not network.kl:
        return ((network.decoder(mean) - x) ** 2).mean()
    z = mean + torch.exp(0.5 * log_var) * torch.randn_like(mean)
    reconstruction = 0.5 * ((network.decoder(z) - x) ** 2).sum(-1)
    kl = 0.5 * (mean ** 2 + log_var.exp() - 1.0 - log_var).sum(-1)
    return (reconstruction + kl).mean()


def train_network(kind: str, n_frames: int, inputs: np.ndarray, targets: np.ndarray,
                  config: models.TrainingConfig) -> tuple[nn.Module, list[float]]:
    """Main's ``train_network`` (without its argument checks and progress messages)."""
    n = len(inputs)
    seed = models._seed(kind, n_frames, config)
    with models.torch_settings(config.threads):
        torch.manual_seed(seed)
        network = models._network(kind, n_frames, config)
        mdn = isinstance(network, models.MixtureDensityNetwork)
        members = network.head.weight.shape[0] if mdn else 1
        x = torch.from_numpy(np.ascontiguousarray(inputs, dtype=np.float32))
        y = torch.from_numpy(np.ascontiguousarray(targets, dtype=np.float32))
        generator = torch.Generator().manual_seed(seed)
        optimiser = torch.optim.Adam(network.parameters(), lr=config.learning_rate,
                                     weight_decay=config.weight_decay, fused=True)
        curve: list[float] = []
        network.train()
        for epoch in range(config.epochs):
            rate = config.learning_rate if epoch < config.late_epoch else config.late_learning_rate
            for group in optimiser.param_groups:
                group["lr"] = rate
            order = torch.stack([torch.randperm(n, generator=generator) for _ in range(members)])
            total, batches = 0.0, 0
            for start in range(0, n, config.batch_size):
                rows = order[:, start:start + config.batch_size]
                loss = mdn_loss(network, x[rows], y[rows]) if mdn else vae_loss(network, x[rows[0]])
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                if config.gradient_clip_norm is not None:
                    nn.utils.clip_grad_norm_(network.parameters(), config.gradient_clip_norm)
                optimiser.step()
                total += loss.item() / members
                batches += 1
            curve.append(total / batches)
        network.eval()
    return network, curve
