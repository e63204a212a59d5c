"""Benchmark: training seconds per model per epoch, and scoring frames/s (one core).

Data: release-sized synthetic samples (the blocked protocol's shapes: about 33,900 expert training
frames, 8,500 expert test + 20,355 abnormal test frames; 33 / 173 inputs, 2 targets). Reference in
the same run: the deep ensemble trained as five separate MDNs one after the other, against the
batched ensemble network :mod:`r3_ops.learning.models` uses.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import dataclasses  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from r3_ops.learning import models  # noqa: E402

N_TRAIN = 33_900
N_TEST = 8_500 + 20_355
EPOCHS = 2


def _samples(n: int, n_frames: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    inputs = rng.normal(size=(n, models.INPUT_DIMS[n_frames])).astype(np.float32)
    targets = np.stack([np.tanh(inputs[:, 0]), 0.1 * inputs[:, 1]], axis=1).astype(np.float32)
    return inputs, targets + 0.05 * rng.normal(size=targets.shape).astype(np.float32)


def _scoring(model_set: models.ModelSet) -> dict:
    """Test frames scored per second by each window length: all scores (``n_frames``) and the
    classical ones only (``classical_<n_frames>``)."""
    scoring = {}
    for n_frames in models.FRAMES:
        test, _ = _samples(N_TEST, n_frames, seed=10 + n_frames)
        started = time.perf_counter()
        model_set.score_inputs(n_frames, test)
        scoring[n_frames] = N_TEST / (time.perf_counter() - started)
        x = model_set.normalisations[n_frames].inputs(test)
        started = time.perf_counter()
        model_set.classical[n_frames].score(x)
        scoring[f"classical_{n_frames}"] = N_TEST / (time.perf_counter() - started)
    return scoring


def main() -> str:
    torch.set_num_threads(1)
    config = models.TrainingConfig(epochs=EPOCHS, threads=1)
    rows: list[tuple[str, int, float]] = []
    per_epoch: dict[str, float] = {}
    networks: dict[str, torch.nn.Module] = {}
    normalisations: dict[int, models.Normalisation] = {}
    normalised = {}
    warm_inputs, warm_targets = _samples(4096, 1, seed=99)      # untimed: torch's first-call setup
    models.train_network("mdn", 1, warm_inputs, warm_targets, dataclasses.replace(config, epochs=1))
    for n_frames in models.FRAMES:
        inputs, targets = _samples(N_TRAIN, n_frames, seed=n_frames)
        norm = normalisations[n_frames] = models.Normalisation.fit(inputs, targets)
        x, y = norm.inputs(inputs), norm.targets(targets)
        normalised[n_frames] = (x, y)
        for kind in ("mdn", "vae", "ensemble"):
            started = time.perf_counter()
            networks[f"{kind}_{n_frames}f"], _ = models.train_network(kind, n_frames, x, y, config)
            per_epoch[f"{kind}_{n_frames}f"] = (time.perf_counter() - started) / EPOCHS
            rows.append((f"{kind}_{n_frames}f", len(x), per_epoch[f"{kind}_{n_frames}f"]))

    # reference: the five ensemble members as separate single MDNs, trained one after the other
    reference: dict[int, float] = {}
    for n_frames in models.FRAMES:
        x, y = normalised[n_frames]
        started = time.perf_counter()
        for member in range(config.ensemble_size):
            models.train_network("mdn", n_frames, x, y, dataclasses.replace(config, seed=member))
        reference[n_frames] = (time.perf_counter() - started) / EPOCHS

    started = time.perf_counter()
    model_set = models.ModelSet(config=config, protocol="blocked", normalisations=normalisations,
                                networks=networks,
                                reference_inputs={n: normalised[n][0] for n in models.FRAMES})
    classical_seconds = time.perf_counter() - started

    scoring = _scoring(model_set)
    total_100 = 100 * sum(per_epoch.values()) + classical_seconds

    lines = [
        "## Models: training and scoring (one core)",
        "",
        f"Release-sized synthetic samples: {N_TRAIN:,} expert training frames, {N_TEST:,} test frames; "
        f"batch {config.batch_size}, {EPOCHS} epochs timed per network, torch 1 thread.",
        "",
        "| model | training samples | seconds / epoch | 100 epochs (s) |",
        "|---|---:|---:|---:|",
    ]
    lines += [f"| {name} | {n:,} | {seconds:.2f} | {100 * seconds:.0f} |" for name, n, seconds in rows]
    lines += [
        f"| classical (IsolationForest + kNN index, 1 and 5 frames) | {N_TRAIN:,} | - | "
        f"{classical_seconds:.1f} (one fit) |",
        "",
        "| deep ensemble (5 MDNs) | batched network s / epoch | five separate MDNs s / epoch (reference) "
        "| speed-up |",
        "|---|---:|---:|---:|",
    ]
    for n_frames in models.FRAMES:
        batched = per_epoch[f"ensemble_{n_frames}f"]
        lines.append(f"| {n_frames} frame(s) | {batched:.2f} | {reference[n_frames]:.2f} | "
                     f"{reference[n_frames] / batched:.2f}x |")
    lines += [
        "",
        f"All models of one protocol, 100 epochs, one core: {total_100:.0f} s ({total_100 / 60:.1f} min).",
        "",
        "| scoring | frames / s (all scores) | frames / s (classical only) |",
        "|---|---:|---:|",
    ]
    for n_frames in models.FRAMES:
        lines.append(f"| {n_frames} frame(s) | {scoring[n_frames]:,.0f} | "
                     f"{scoring[f'classical_{n_frames}']:,.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(main())
