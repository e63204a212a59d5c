"""Check: the hand-written training step (issue 15) trains the same models as main's old step.

Both train every network on the same small synthetic data set for three seeds
(``TrainingConfig.seed`` 0, 1, 2; each network's seed derived from it as in production) and are
scored on held-out expert-like frames against frames shifted in a few input dims. Same seed, same
initialisation, same minibatch order and the same noise draws in both, so they differ only by
floating-point rounding (a different order of the same arithmetic), which training amplifies; the
question is whether that difference stays inside the seed-to-seed spread. Tables: AUROC per score
and final training loss per network, mean and standard deviation over the seeds for each code, and
the largest same-seed difference between the two; and how closely the same-seed loss curves agree
in the first epochs (rounding-level agreement there shows the same arithmetic; the MDN's curves
later part at a loss spike, the chaos any change of rounding order causes).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import dataclasses  # noqa: E402
import statistics  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from sklearn.metrics import roc_auc_score  # noqa: E402

import reference_training  # noqa: E402
from r3_ops.learning import models  # noqa: E402

N_TRAIN, N_TEST = 4_000, 1_000
EPOCHS = 20
SEEDS = (0, 1, 2)
SHIFT = 2.0
SCORES = ("mdn_epistemic", "mdn_aleatoric", "mdn_pi_entropy", "vae_reconstruction", "ensemble_disagreement")


def _samples(n: int, n_frames: int, seed: int, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Inputs of unequal scales, actions depending on them; ``shift`` moves the first 8 dims."""
    rng = np.random.default_rng(seed)
    inputs = rng.normal(size=(n, models.INPUT_DIMS[n_frames]))
    inputs[:, :8] += shift
    inputs[:, :3] *= (5.0, 2.0, 0.5)
    actions = np.stack([0.3 * np.tanh(inputs[:, 0]) + 0.05 * rng.normal(size=n),
                        0.1 * inputs[:, 1] + 0.02 * rng.normal(size=n)], axis=1)
    return inputs.astype(np.float32), actions.astype(np.float32)


def _train(train, config: models.TrainingConfig, data) -> tuple[dict, dict, dict]:
    """AUROC per score name and frames count, final loss and loss curve per network."""
    aurocs, losses, curves = {}, {}, {}
    for n_frames in models.FRAMES:
        (inputs, targets), (expert, _), (shifted, _) = data[n_frames]
        norm = models.Normalisation.fit(inputs, targets)
        x, y = norm.inputs(inputs), norm.targets(targets)
        networks = {}
        for kind in ("mdn", "vae", "ensemble"):
            networks[f"{kind}_{n_frames}f"], curve = train(kind, n_frames, x, y, config)
            losses[f"{kind}_{n_frames}f"], curves[f"{kind}_{n_frames}f"] = curve[-1], curve
        other = 6 - n_frames                                 # score_inputs needs only this frames count
        model_set = models.ModelSet(config=config, protocol="blocked", normalisations={n_frames: norm},
                                    networks=networks, reference_inputs={n_frames: x},
                                    classical={other: None, n_frames: _NoClassical()})
        scored = [model_set.score_inputs(n_frames, a) for a in (expert, shifted)]
        labels = np.r_[np.zeros(len(expert)), np.ones(len(shifted))]
        for name in SCORES:
            aurocs[f"{name}_{n_frames}f"] = roc_auc_score(labels, np.r_[scored[0][name], scored[1][name]])
    return aurocs, losses, curves


class _NoClassical:
    """Stands in for the classical detectors (not part of this comparison)."""

    def score(self, x: np.ndarray) -> dict[str, np.ndarray]:
        return {"isolation_forest": np.zeros(len(x)), "knn_distance": np.zeros(len(x))}


def _table(title: str, old: dict, new: dict, control: dict, digits: int) -> list[str]:
    lines = [f"| {title} | old step: mean (sd over seeds) | new step: mean (sd over seeds) "
             "| largest same-seed difference old - new (/ seed sd) "
             "| control: old - old on inputs perturbed by 1e-7 (/ seed sd) |", "|---|---:|---:|---:|---:|"]
    for key in old[SEEDS[0]]:
        a, b, c = ([runs[s][key] for s in SEEDS] for runs in (old, new, control))
        spread = max(statistics.stdev(a), statistics.stdev(b))
        difference = max(abs(x - y) for x, y in zip(a, b))
        baseline = max(abs(x - y) for x, y in zip(a, c))
        lines.append(f"| {key} | {statistics.mean(a):.{digits}f} ({statistics.stdev(a):.{digits}f}) "
                     f"| {statistics.mean(b):.{digits}f} ({statistics.stdev(b):.{digits}f}) "
                     f"| {difference:.{digits}f} ({difference / spread:.2f}) "
                     f"| {baseline:.{digits}f} ({baseline / spread:.2f}) |")
    return lines


def main() -> str:
    torch.set_num_threads(1)
    data = {n: (_samples(N_TRAIN, n, seed=n), _samples(N_TEST, n, seed=10 + n),
                _samples(N_TEST, n, seed=20 + n, shift=SHIFT)) for n in models.FRAMES}
    rng = np.random.default_rng(7)       # control: a change of the last float32 digits only
    perturbed = {n: (((train[0] * (1 + 1e-7 * rng.normal(size=train[0].shape))).astype(np.float32), train[1]),
                     expert, shifted) for n, (train, expert, shifted) in data.items()}
    base = models.TrainingConfig(epochs=EPOCHS, threads=1, late_epoch=EPOCHS // 2)
    old_auroc, new_auroc, old_loss, new_loss, old_curve, new_curve = {}, {}, {}, {}, {}, {}
    control_auroc, control_loss = {}, {}
    for seed in SEEDS:
        config = dataclasses.replace(base, seed=seed)
        old_auroc[seed], old_loss[seed], old_curve[seed] = _train(reference_training.train_network, config, data)
        new_auroc[seed], new_loss[seed], new_curve[seed] = _train(models.train_network, config, data)
        control_auroc[seed], control_loss[seed], _ = _train(reference_training.train_network, config, perturbed)
    lines = [
        "## Models: hand-written training step against main's (scores within seed noise)",
        "",
        f"{N_TRAIN:,} synthetic expert training frames, {EPOCHS} epochs (late learning rate from epoch "
        f"{EPOCHS // 2}), seeds {', '.join(map(str, SEEDS))}; AUROC of {N_TEST:,} held-out expert-like frames "
        f"against {N_TEST:,} frames with the first 8 input dims shifted by {SHIFT} standard deviations. "
        "Old step: `bench/reference_training.py` (main at 4910e51); new: `models.train_network`. "
        "Control: the old step again on training inputs changed in their last float32 digits (relative "
        "1e-7), i.e. how far a mere change of rounding moves the same training. AUROCs below 0.5: on this "
        "synthetic shift the MDN scores rank the shifted frames lower (the table compares the two codes, "
        "not the detectors).",
        "",
    ]
    lines += _table("AUROC", old_auroc, new_auroc, control_auroc, 4) + [""]
    lines += _table("final training loss", old_loss, new_loss, control_loss, 4)
    lines += ["", "| same seed, old vs new | largest relative loss difference, epoch 1 | epoch 2 "
              "| first epoch above 1e-4 (per seed) |", "|---|---:|---:|---|"]
    for name in old_curve[SEEDS[0]]:
        relative = [[abs(b - a) / abs(a) for a, b in zip(old_curve[s][name], new_curve[s][name])] for s in SEEDS]
        parting = [next((str(i + 1) for i, r in enumerate(rs) if r > 1e-4), "never") for rs in relative]
        lines.append(f"| {name} | {max(r[0] for r in relative):.1e} | {max(r[1] for r in relative):.1e} "
                     f"| {', '.join(parting)} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(main())
