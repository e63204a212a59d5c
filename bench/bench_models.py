"""Benchmark: training seconds per network per epoch against its matrix-product floor, and scoring
frames/s (one core).

Data: release-sized synthetic samples (the blocked protocol's shapes: about 33,900 expert training
frames, 8,500 expert test + 20,355 abnormal test frames; 33 / 173 inputs, 2 targets).

Per network, in the same run and interleaved (the machine is shared; ``REPEATS`` rounds, medians):

- seconds per epoch of :func:`r3_ops.learning.models.train_network` (wall and process CPU time);
- the same for main's old training step (``reference_training.py``, commit 4910e51), and the
  speed-up;
- for the MDNs and VAEs, the authors' training loop on the same samples: the published variant
  (:func:`r3_ops.learning.published.train_network`: their networks, autograd, ``torch.optim.Adam``
  in its multi-tensor form, their clipping), one torch thread; target: ours >= 3x faster per
  epoch;
- the floor: every matrix product of one training step (forward ``x W``; backward ``x^T g`` for
  the weights and ``g W^T`` for the layer input, except the first layer's, whose input needs no
  gradient) timed as a plain ``torch.mm`` of the same shape (contiguous operands, median of many
  calls), times the members and the minibatches per epoch. That is the time the arithmetic of an
  epoch takes at this core's matrix-product speed, with no other operation.

Also: the deep ensemble trained as five separate MDNs one after the other, against the ensemble
network (its members in one compiled step), and scoring throughput.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import dataclasses  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

import reference_training  # noqa: E402  (bench/ is on sys.path: run.py and direct runs)
from r3_ops.learning import models, published  # noqa: E402

N_TRAIN = 33_900
N_TEST = 8_500 + 20_355
EPOCHS = 1
"""Epochs per timed training run."""
REPEATS = 3
"""Interleaved rounds (new, old) per network; the tables show medians."""
NETWORKS = [(kind, n_frames) for n_frames in models.FRAMES for kind in ("mdn", "vae", "ensemble")]
AUTHORS_KINDS = ("mdn", "vae")
"""Networks the authors' code has (no ensemble)."""
AUTHORS = published.PublishedConfig(epochs=EPOCHS, threads=1)


def _samples(n: int, n_frames: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    inputs = rng.normal(size=(n, models.INPUT_DIMS[n_frames])).astype(np.float32)
    targets = np.stack([np.tanh(inputs[:, 0]), 0.1 * inputs[:, 1]], axis=1).astype(np.float32)
    return inputs, targets + 0.05 * rng.normal(size=targets.shape).astype(np.float32)


def _layers(kind: str, n_frames: int, config: models.TrainingConfig) -> list[tuple[int, int, bool]]:
    """(inputs, outputs, input needs a gradient) per linear layer of one network."""
    n_in = models.INPUT_DIMS[n_frames]
    if kind in ("mdn", "ensemble"):
        h = config.mdn_hidden
        return [(n_in, h, False), (h, h, True), (h, config.components * (1 + 2 * models.ACTION_DIM), True)]
    h, z = config.vae_hidden[0 if n_frames == 1 else 1], config.latent
    return [(n_in, h, False), (h, h, True), (h, 2 * z, True), (z, h, True), (h, h, True), (h, n_in, True)]


def _products(kind: str, n_frames: int, config: models.TrainingConfig) -> list[tuple[int, int, int]]:
    """(m, k, n) of every matrix product of one minibatch step, forward and backward."""
    b = config.batch_size
    shapes = []
    for n_in, n_out, input_gradient in _layers(kind, n_frames, config):
        shapes += [(b, n_in, n_out), (n_in, b, n_out)]          # forward x W, weight gradient x^T g
        if input_gradient:
            shapes.append((b, n_out, n_in))                     # input gradient g W^T
    return shapes


def _mm_seconds(m: int, k: int, n: int, calls: int = 200, blocks: int = 5) -> tuple[float, float]:
    """Median wall and CPU seconds of one plain ``torch.mm`` of (m, k) by (k, n)."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    out = torch.empty(m, n)
    torch.mm(a, b, out=out)
    wall, cpu = [], []
    for _ in range(blocks):
        started, started_cpu = time.perf_counter(), time.process_time()
        for _ in range(calls):
            torch.mm(a, b, out=out)
        wall.append((time.perf_counter() - started) / calls)
        cpu.append((time.process_time() - started_cpu) / calls)
    return statistics.median(wall), statistics.median(cpu)


def _floor(kind: str, n_frames: int, config: models.TrainingConfig) -> tuple[float, float, float]:
    """Wall and CPU floor seconds, and GFLOP, of one epoch's matrix products."""
    members = config.ensemble_size if kind == "ensemble" else 1
    steps = N_TRAIN / config.batch_size
    products = _products(kind, n_frames, config)
    times = [_mm_seconds(*shape) for shape in products]
    flop = sum(2 * m * k * n for m, k, n in products) * members * steps
    return (sum(t[0] for t in times) * members * steps, sum(t[1] for t in times) * members * steps,
            flop / 1e9)


def _timed(train, kind: str, n_frames: int, x, y, config) -> tuple[float, float, torch.nn.Module]:
    """Wall and process CPU seconds per epoch of one training run, and the trained network."""
    wall, cpu = time.perf_counter(), time.process_time()
    network = train(kind, n_frames, x, y, config)[0]   # (network, curve[, generator state])
    return (time.perf_counter() - wall) / config.epochs, (time.process_time() - cpu) / config.epochs, network


def _training(config: models.TrainingConfig) -> tuple[list[dict], dict, dict]:
    """Per network: medians of new and old seconds per epoch, the floor, the load averages."""
    rows, networks, normalised = [], {}, {}
    for n_frames in models.FRAMES:
        inputs, targets = _samples(N_TRAIN, n_frames, seed=n_frames)
        norm = models.Normalisation.fit(inputs, targets)
        normalised[n_frames] = (norm, norm.inputs(inputs), norm.targets(targets))
    for kind, n_frames in NETWORKS:
        _, x, y = normalised[n_frames]
        new, old, authors, floors, loads = [], [], [], [], []
        for _ in range(REPEATS):
            loads.append(os.getloadavg()[0])
            floors.append(_floor(kind, n_frames, config))
            *seconds, networks[f"{kind}_{n_frames}f"] = _timed(models.train_network, kind, n_frames, x, y, config)
            new.append(seconds)
            *seconds, _ = _timed(reference_training.train_network, kind, n_frames, x, y, config)
            old.append(seconds)
            if kind in AUTHORS_KINDS:
                *seconds, _ = _timed(published.train_network, kind, n_frames, x, y, AUTHORS)
                authors.append(seconds)
            loads.append(os.getloadavg()[0])
        rows.append({
            "name": f"{kind}_{n_frames}f", "n": len(x),
            "new_wall": statistics.median(s[0] for s in new), "new_cpu": statistics.median(s[1] for s in new),
            "old_wall": statistics.median(s[0] for s in old), "old_cpu": statistics.median(s[1] for s in old),
            "floor_wall": statistics.median(f[0] for f in floors),
            "floor_cpu": statistics.median(f[1] for f in floors), "gflop": floors[0][2],
            "load": statistics.median(loads), "load_range": (min(loads), max(loads)),
            "authors_cpu": statistics.median(s[1] for s in authors) if authors else None,
        })
    return rows, networks, normalised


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


def _training_lines(rows: list[dict], config: models.TrainingConfig) -> list[str]:
    loads = [r["load"] for r in rows]
    lines = [
        "## Models: training and scoring (one core)",
        "",
        f"Release-sized synthetic samples: {N_TRAIN:,} expert training frames, {N_TEST:,} test frames; "
        f"batch {config.batch_size}, torch 1 thread, `nice -n 0`. Per network {REPEATS} interleaved rounds "
        f"of {EPOCHS} epoch(s) of the current training and of main's old training step "
        "(`bench/reference_training.py`, commit 4910e51), medians. Floor: every matrix product of a "
        "training step (forward, weight gradient, input gradient except the first layer's) as a plain "
        "`torch.mm` of the same shape, timed in the same round, times members and minibatches per epoch. "
        f"The machine is shared: 1-minute load average {min(loads):.1f}-{max(loads):.1f} on "
        f"{os.cpu_count()} cores during the rounds (per row below), so wall seconds include waiting for "
        "the core; CPU seconds are this process's own.",
        "",
        "| network | s / epoch (wall / CPU) | floor s / epoch (wall / CPU) | GFLOP / epoch "
        "| mm GFLOP/s (CPU) | ratio to floor (wall / CPU) | old step s / epoch (wall / CPU) "
        "| speed-up (wall / CPU) | 100 epochs (s, wall) | load average |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['name']} | {r['new_wall']:.2f} / {r['new_cpu']:.2f} "
            f"| {r['floor_wall']:.3f} / {r['floor_cpu']:.3f} | {r['gflop']:.1f} | {r['gflop'] / r['floor_cpu']:.0f} "
            f"| {r['new_wall'] / r['floor_wall']:.2f} / {r['new_cpu'] / r['floor_cpu']:.2f} "
            f"| {r['old_wall']:.2f} / {r['old_cpu']:.2f} "
            f"| {r['old_wall'] / r['new_wall']:.2f}x / {r['old_cpu'] / r['new_cpu']:.2f}x "
            f"| {100 * r['new_wall']:.0f} | {r['load']:.1f} ({r['load_range'][0]:.1f}-{r['load_range'][1]:.1f}) |")
    authors = [r for r in rows if r["authors_cpu"] is not None]
    lines += [
        "",
        "The authors' training loop on the same samples (the published variant: their networks, "
        "MDN 2 x 128 with dropout, VAE one hidden layer of 128 (1 frame) or 256 (5 frames), "
        "autograd and `torch.optim.Adam`), CPU seconds per epoch, same rounds; target >= 3x. "
        "Our VAEs have two hidden layers a side (z = 32), theirs one (z = 32 / 128): more "
        "arithmetic per sample, so the last column gives the most any code could reach with our networks: their "
        "time over our matrix-product floor.",
        "",
        "| network | ours | authors' loop | speed-up | target met | speed-up at our floor |",
        "|---|---:|---:|---:|---|---:|",
    ]
    for r in authors:
        speed_up = r["authors_cpu"] / r["new_cpu"]
        lines.append(f"| {r['name']} | {r['new_cpu']:.2f} | {r['authors_cpu']:.2f} | {speed_up:.2f}x "
                     f"| {'yes' if speed_up >= 3 else 'no'} | {r['authors_cpu'] / r['floor_cpu']:.2f}x |")
    return lines


def main() -> str:
    torch.set_num_threads(1)
    config = models.TrainingConfig(epochs=EPOCHS, threads=1)
    warm_inputs, warm_targets = _samples(4096, 1, seed=99)      # untimed: torch's first-call setup,
    for kind in ("mdn", "ensemble", "vae"):                     # numba's compilation (or cache load)
        models.train_network(kind, 1, warm_inputs, warm_targets, config)
        reference_training.train_network(kind, 1, warm_inputs, warm_targets, config)
        if kind in AUTHORS_KINDS:
            published.train_network(kind, 1, warm_inputs, warm_targets, AUTHORS)
    rows, networks, normalised = _training(config)
    per_epoch = {r["name"]: r["new_wall"] for r in rows}

    # reference: the five ensemble members as separate single MDNs, trained one after the other
    separate: dict[int, float] = {}
    for n_frames in models.FRAMES:
        _, x, y = normalised[n_frames]
        started = time.perf_counter()
        for member in range(config.ensemble_size):
            models.train_network("mdn", n_frames, x, y, dataclasses.replace(config, seed=member))
        separate[n_frames] = (time.perf_counter() - started) / EPOCHS

    started = time.perf_counter()
    model_set = models.ModelSet(config=config, protocol="blocked",
                                normalisations={n: normalised[n][0] for n in models.FRAMES},
                                networks=networks,
                                reference_inputs={n: normalised[n][1] for n in models.FRAMES})
    classical_seconds = time.perf_counter() - started
    scoring = _scoring(model_set)
    total_100 = 100 * sum(per_epoch.values()) + classical_seconds

    lines = _training_lines(rows, config)
    lines += [
        "",
        f"Classical detectors (IsolationForest + kNN index, 1 and 5 frames, {N_TRAIN:,} samples): "
        f"{classical_seconds:.1f} s (one fit).",
        "",
        "| deep ensemble (5 MDNs) | ensemble network s / epoch | five separate MDNs s / epoch (reference) "
        "| speed-up |",
        "|---|---:|---:|---:|",
    ]
    for n_frames in models.FRAMES:
        ensemble = per_epoch[f"ensemble_{n_frames}f"]
        lines.append(f"| {n_frames} frame(s) | {ensemble:.2f} | {separate[n_frames]:.2f} | "
                     f"{separate[n_frames] / ensemble:.2f}x |")
    lines += [
        "",
        f"All models of one protocol, 100 epochs, one core: {total_100:.0f} s ({total_100 / 60:.1f} min, wall).",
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
