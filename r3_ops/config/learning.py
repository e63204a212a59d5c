"""The configs of the learning stage: features (:mod:`r3_ops.learning.features`), training
(:mod:`r3_ops.learning.models`, whose docstring describes the baseline details) and the published
variant (:mod:`r3_ops.learning.published`), which re-export them (``published.FEATURES`` is
:data:`PUBLISHED_FEATURES`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class FeatureConfig:
    """How frames become states, actions and splits."""

    version: str = "2"
    """Code version of the feature stage (bumped when its output changes)."""
    dummies: Literal["paper", "baseline"] = "paper"
    """``paper``: nearest-first vehicles, dummies moving with the ego; ``baseline``: list order,
    zero dummies (the public baseline code)."""
    n_vehicles: int = 5
    """Other vehicles in the state (state size 3 + 6 * n_vehicles), 1..16."""
    wrap_heading: bool = True
    """Wrap the relative heading to [-pi, pi) rad."""
    block_s: float = 30.0
    """Target duration of a ``blocked``-protocol block, s."""
    frame_period_s: float = 0.1
    """Time between frames, s (10 Hz); converts ``block_s`` to frames."""
    min_blocks: int = 5
    """Fewest blocks per expert scenario (short scenarios get shorter blocks, of at least five
    frames, so that every scenario holds test blocks); the release's scenarios (>= 220 s) are
    cut by ``block_s`` alone."""
    test_fraction: float = 0.2
    """Share of expert frames (paper) or blocks (blocked) held out for testing, 0..1."""
    seed: int = 0
    """Seed of both split permutations."""
    warmup_frames: int = 0
    """Frames at the start of every scenario left out of the table, the same for every scenario
    and class: a tracker reports a vehicle only after it has matched it
    ``min_hits_to_report`` times, so the first ``min_hits_to_report - 1`` frames of a log
    show no traffic (about 10 % of a 3 s abnormal clip, nothing of a long expert drive, if
    kept). The logs chain sets it from its tracker
    (:func:`r3_ops.learning.features.tracker_warmup`); the release's
    object lists come tracked, its frames are kept whole."""

    def __post_init__(self) -> None:
        if self.warmup_frames < 0:
            raise ValueError(f"FeatureConfig: warmup_frames {self.warmup_frames}; expected >= 0")
        if self.dummies not in ("paper", "baseline"):
            raise ValueError(f"FeatureConfig: dummies {self.dummies!r}; expected 'paper' or "
                             f"'baseline'")
        if not 1 <= self.n_vehicles <= 16:
            raise ValueError(f"FeatureConfig: n_vehicles {self.n_vehicles}; expected 1..16 "
                             f"(state columns s00 .. s98)")
        if not 0.0 < self.test_fraction < 1.0:
            raise ValueError(f"FeatureConfig: test_fraction {self.test_fraction}; "
                             f"expected in (0, 1)")
        if self.block_s <= 0 or self.frame_period_s <= 0:
            raise ValueError(f"FeatureConfig: block_s {self.block_s} s and frame_period_s "
                             f"{self.frame_period_s} s must be positive")


@dataclass(frozen=True)
class TrainingConfig:
    """Hyperparameters of every model and of training (REFERENCE §7)."""

    version: str = "5"
    """2: blocked-protocol training leaves out the guard frames next to test blocks
    (``features.BLOCKED_GUARD_FRAMES``). 3: the MDN loss's element-wise parts (log-softmax,
    softplus, log) in torch's float32 kernels instead of float64 (``models._mixture_nll``): the
    same training up to rounding, which moves the MDN scores within their seed noise, so models
    trained before are rebuilt. 4: the single MDN's and the VAE's steps compiled (numba, the
    matrix products by numpy's BLAS instead of torch's; the MDN's log-softmax in float64): again
    the same training up to rounding. 5: the compiled steps multiply with MKL (torch's BLAS)
    instead of OpenBLAS, the MDN's standard deviations in float64 from MKL's vector exponential
    and logarithm, Adam as one compiled loop instead of torch's fused kernel: the same training
    up to rounding once more."""
    epochs: int = 100
    """Training epochs per network."""
    batch_size: int = 128
    """Samples per minibatch."""
    learning_rate: float = 1e-3
    """Adam learning rate before ``late_epoch``."""
    late_learning_rate: float = 9e-4
    """Adam learning rate from epoch ``late_epoch`` (0-based) on."""
    late_epoch: int = 50
    weight_decay: float = 1e-4
    """Adam L2 weight decay."""
    seed: int = 0
    ensemble_size: int = 5
    """MDNs in the deep ensemble."""
    components: int = 10
    """Gaussian components of each MDN."""
    mdn_hidden: int = 128
    """Width of the MDN's two hidden layers."""
    vae_hidden: tuple[int, int] = (128, 256)
    """Width of the VAE's two encoder and two decoder layers for 1 and 5 frames."""
    latent: int = 32
    """VAE latent size."""
    baseline: bool = False
    """Use the published baseline's details (:mod:`r3_ops.learning.models` docstring) instead of
    the plain definitions."""
    dropout: float = 0.25
    """MDN dropout probability, used only with ``baseline``."""
    sigma_max: float = 1.0
    """Baseline standard deviation bound (normalised action units), used only with ``baseline``."""
    normalisation: Literal["expert_train", "expert_abnormal"] = "expert_train"
    """Whose statistics standardise the inputs and targets."""
    knn_neighbours: int = 5
    """Neighbours averaged by the kNN distance score."""
    isolation_forest_estimators: int = 100
    """Trees of the IsolationForest."""
    gradient_clip_norm: float | None = None
    """Clip each step's gradient to this global L2 norm (None = no clipping, REFERENCE §7's training).
    An option against the MDN's occasional negative log-likelihood spikes (tiny variances meeting
    an outlier target); not part of the published training."""
    threads: int | None = None
    """torch intra-op threads during training and scoring (None = leave torch's setting)."""
    score_batch: int = 8192
    """Samples per forward pass when scoring."""

    def __post_init__(self) -> None:
        if self.normalisation not in ("expert_train", "expert_abnormal"):
            raise ValueError(f"TrainingConfig: normalisation {self.normalisation!r}; expected "
                             f"'expert_train' or 'expert_abnormal'")
        if self.epochs < 1 or self.batch_size < 1 or self.ensemble_size < 2:
            raise ValueError(f"TrainingConfig: epochs={self.epochs}, batch_size={self.batch_size}, "
                             f"ensemble_size={self.ensemble_size}; need >= 1, >= 1, >= 2")


PUBLISHED_FEATURES = FeatureConfig(dummies="baseline", wrap_heading=False)
"""Features as ``tools/mixquality.py`` reads them: objects in list order, zero dummies, raw
headings."""


@dataclass(frozen=True)
class PublishedConfig:
    """The authors' configuration (sources per field)."""

    version: str = "2"
    """2: every network draws its random numbers from ``SEED`` in the authors' order (split,
    construction, initialisation, loader iterators, dropout / z, per-epoch evaluations), the VAE's
    scores continuing its training's stream (was: seeds derived per network)."""
    seed: int = 0
    """``main.py``: ``SEED = 0``, the seed of torch's generator at the start of every network's
    run (the split permutation, initialisation, dropout masks and sampled z follow from it)."""
    train_fraction: float = 0.8
    """``tools/mixquality.py MixQuality.load``: ``rand_e_idx[:int(self.e_size*0.8)]``."""
    epochs: int = 100
    """``main.py --epoch`` default 100."""
    batch_size: int = 128
    """``main.py --batch_size`` default 128."""
    learning_rate: float = 1e-3
    """``main.py --lr`` default 1e-3."""
    weight_decay: float = 1e-4
    """``main.py --wd`` default 1e-4 (Adam's L2 term)."""
    adam_eps: float = 1e-8
    """``solver.py``: ``optim.Adam(..., eps=1e-8)``."""
    lr_gamma: float = 0.9
    """``main.py --lr_rate`` default 0.9 (``StepLR`` gamma)."""
    lr_step: int = 50
    """``main.py --lr_step`` default 50 (``StepLR`` step size, epochs)."""
    components: int = 10
    """``main.py --k`` default 10."""
    mdn_hidden: tuple[int, ...] = (128, 128)
    """``solver.py load_model``: ``h_dims=[128,128]``."""
    dropout: float = 0.25
    """``main.py --dropout`` default 0.25 (after every hidden ReLU, ``MDN/network.py``)."""
    sigma_max: float = 1.0
    """``main.py --sig_max`` default 1; ``sigma = sig_max * (sigmoid + 1e-8)``."""
    sigma_floor: float = 1e-8
    """``MDN/network.py MixturesOfGaussianLayer.forward``: ``torch.sigmoid(sigma) + 1e-8``."""
    mu_bias_range: tuple[float, float] = (-3.0, 3.0)
    """``solver.py load_model``: ``mu_min=-3, mu_max=+3``; ``init_param`` draws ``fc_mu.bias``
    from U(mu_min, mu_max)."""
    likelihood_floor: float = 1e-8
    """``MDN/loss.py mdn_loss``: ``torch.clamp(prob, min=1e-8)``."""
    mdn_gradient_clip_norm: float | None = None
    """``solver.py train_mdn``: the ``clip_grad_norm_`` line is commented out at 923d0b2."""
    vae_gradient_clip_norm: float | None = 1.0
    """``solver.py``: ``self.CLIP = 1``, applied in ``train_VAE``."""
    vae_layers: tuple[tuple[int, int, int], ...] = ((1, 128, 32), (5, 256, 128))
    """(frames, hidden width, latent size) of the VAE per input (``script/run.sh``: ``--h_dim 128
    --z_dim 32`` for ``--frame 1``, ``--h_dim 256 --z_dim 128`` for ``--frame 5``)."""
    pi_temperature: float = 0.1
    """``MDN/loss.py mdn_uncertainties``: ``M = 0.1``, ``pi = softmax(M * pi)``."""
    entropy_epsilon: float = 1e-8
    """``MDN/loss.py mdn_uncertainties``: ``torch.log(pi + 1e-8)``."""
    reconstruction_temperature: float = 10.0
    """``VAE/loss.py VAE_eval``: ``TEMP = 10``."""
    frames: tuple[int, ...] = (1, 5)
    """Window lengths (``main.py --frame``; the paper reports 1 and 5)."""
    threads: int | None = 1
    """torch intra-op threads while training and scoring (None = leave torch's setting)."""

    def __post_init__(self) -> None:
        if not 0.0 < self.train_fraction < 1.0:
            raise ValueError(f"PublishedConfig: train_fraction {self.train_fraction}; expected "
                             f"in (0, 1)")
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"PublishedConfig: epochs={self.epochs}, batch_size="
                             f"{self.batch_size}; need >= 1")
        missing = [n for n in self.frames if n not in dict((f, h) for f, h, _ in self.vae_layers)]
        if missing:
            raise ValueError(f"PublishedConfig: no VAE size for frames {missing}")

    def vae_size(self, n_frames: int) -> tuple[int, int]:
        """(hidden width, latent size) of the VAE for ``n_frames`` input."""
        return {f: (h, z) for f, h, z in self.vae_layers}[n_frames]


@dataclass(frozen=True)
class BootstrapConfig:
    """How the metric tables' scenario-level bootstrap intervals are drawn
    (:mod:`r3_ops.learning.bootstrap`)."""

    version: str = "1"
    resamples: int = 1000
    """Bootstrap replicates per cell (1000: the percentile interval's 2.5 % tails hold 25
    replicates each)."""
    confidence: float = 0.95
    """Coverage of the percentile interval."""
    seed: int = 0
    chunk: int = 100
    """Replicates evaluated together (memory: chunk x frames float64)."""

    def __post_init__(self) -> None:
        if self.resamples < 1 or self.chunk < 1:
            raise ValueError(f"BootstrapConfig: resamples ({self.resamples}) and chunk "
                             f"({self.chunk}) must be at least 1")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"BootstrapConfig: confidence {self.confidence} must lie in (0, 1)")


@dataclass(frozen=True)
class DeclaredConfig:
    """How the one declared detector is chosen and reported (:mod:`r3_ops.learning.declared`)."""

    version: str = "2"
    validation_fraction: float = 0.5
    """Share of each partition key's held-out units (expert blocks, abnormal scenarios) that
    go to validation, rounded down, so a key with one unit gives it to test; the rest is test.
    A half: validation and test are as alike as they can be, and test keeps the odd unit."""
    seed: int = 0
    """Seed of the validation/test permutations (one generator per partition key)."""
    protocol: str = "blocked"
    """The protocol whose held-out frames are cut in two (issue 14: the blocked protocol)."""
    max_fused: int = 3
    """Candidates fuse up to this many score columns (rank fusion; one: the score itself). The
    paper fuses two (epistemic and reconstruction); three let a prediction score, an uncertainty
    score and a density score meet, one for each kind of hazard."""
    windows: tuple[int, ...] = (1, 10, 20, 40)
    """Trailing windows (frames, 10 Hz) a candidate's score is averaged over: none, 1, 2 and
    4 s. Every candidate is tried at each; the longest is about the length of an abnormal event
    (the release's abnormal scenarios have 26 scored frames at the median, 46 at the 75th
    percentile), so the alarm's memory stays as long as what it is meant to flag."""

    def __post_init__(self) -> None:
        if not 0.0 < self.validation_fraction < 1.0:
            raise ValueError(f"DeclaredConfig: validation_fraction {self.validation_fraction}; "
                             f"expected in (0, 1)")
        if self.max_fused < 1 or not self.windows or min(self.windows) < 1:
            raise ValueError(f"DeclaredConfig: max_fused {self.max_fused} and windows "
                             f"{self.windows} must be at least 1 (and windows not empty)")
        if self.protocol not in ("blocked", "paper"):
            raise ValueError(f"DeclaredConfig: protocol {self.protocol!r}; expected 'blocked' or "
                             f"'paper'")
