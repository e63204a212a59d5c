"""Models and scores (REFERENCE §7): score definitions, OOD behaviour, reproducibility, storage."""

from __future__ import annotations

import io
import math

import numpy as np
import polars as pl
import pytest
import torch
from sklearn.metrics import roc_auc_score

from r3_ops.learning import models
from r3_ops.learning import plots
from r3_ops.learning import scores
from r3_ops.learning import uncertainty
from r3_ops.core.categories import CATEGORY_NAMES

FAST = models.TrainingConfig(epochs=3, threads=1, isolation_forest_estimators=50)


def synthetic_samples(n: int, n_frames: int, seed: int, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Inputs around ``shift`` (unit scale except a few wide dims) and actions that depend on them."""
    rng = np.random.default_rng(seed)
    inputs = rng.normal(shift, 1.0, size=(n, models.INPUT_DIMS[n_frames]))
    inputs[:, :3] *= (5.0, 2.0, 0.5)                      # unequal scales, as speed / deviation
    actions = np.stack([0.3 * np.tanh(inputs[:, 0]) + 0.05 * rng.normal(size=n),
                        0.1 * inputs[:, 1] + 0.02 * rng.normal(size=n)], axis=1)
    return inputs.astype(np.float32), actions.astype(np.float32)


def train_arrays(seed: int = 0, n: int = 1200) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    return {k: synthetic_samples(n, k, seed + k) for k in models.FRAMES}


@pytest.fixture(scope="module")
def trained() -> models.ModelSet:
    return models.train_on_arrays(train_arrays(), "blocked", FAST)


def test_mixture_scores_of_two_symmetric_components_match_the_definitions() -> None:
    # two equally weighted components at +-1 on the first action dim, variance 0.2 on both dims
    pi = np.array([[0.5, 0.5]])
    mu = np.array([[[1.0, 0.0], [-1.0, 0.0]]])
    variance = np.full((1, 2, 2), 0.2)
    result = uncertainty.mixture_scores(pi, mu, variance)
    assert result["mdn_epistemic"][0] == pytest.approx(1.0)        # sum_j pi_j ||mu_j - mean||^2
    assert result["mdn_aleatoric"][0] == pytest.approx(0.4)        # sum_j pi_j tr(Sigma_j)
    assert result["mdn_pi_entropy"][0] == pytest.approx(math.log(2))


def test_single_component_mixture_has_zero_epistemic_and_zero_entropy() -> None:
    pi = np.array([[1.0, 0.0, 0.0]])
    mu = np.random.default_rng(1).normal(size=(1, 3, 2))
    result = uncertainty.mixture_scores(pi, mu, np.ones((1, 3, 2)))
    assert result["mdn_epistemic"][0] == pytest.approx(0.0, abs=1e-12)
    assert result["mdn_pi_entropy"][0] == pytest.approx(0.0, abs=1e-12)


def test_baseline_scoring_flattens_weights_and_takes_max_of_square_roots_over_action_dims() -> None:
    # worked by hand: equal weights stay equal under softmax(0.1 pi); components at +-1 on the
    # first action dim, so the spread is 1 there and 0 on the second: epistemic = max(1, 0) = 1;
    # aleatoric = max(sqrt((0.04 + 0.16) / 2), sqrt((0.09 + 0.01) / 2)) = sqrt(0.1)
    pi = np.array([[0.5, 0.5]])
    mu = np.array([[[1.0, 0.5], [-1.0, 0.5]]])
    variance = np.array([[[0.04, 0.09], [0.16, 0.01]]])
    result = uncertainty.mixture_scores(pi, mu, variance, baseline=True)
    assert result["mdn_epistemic"][0] == pytest.approx(1.0)
    assert result["mdn_aleatoric"][0] == pytest.approx(math.sqrt(0.1))
    assert result["mdn_pi_entropy"][0] == pytest.approx(math.log(2))
    # unequal weights are flattened: 0.9 / 0.1 become softmax(0.09, 0.01) = 0.51999 / 0.48001
    flat = uncertainty.mixture_scores(np.array([[0.9, 0.1]]), mu, variance, baseline=True)
    assert flat["mdn_pi_entropy"][0] == pytest.approx(
        -(0.519989 * math.log(0.519989) + 0.480011 * math.log(0.480011)), abs=1e-6)


def test_ensemble_disagreement_is_the_spread_of_member_means() -> None:
    means = np.array([[[1.0, 0.0]], [[-1.0, 0.0]], [[0.0, 3.0]], [[0.0, -3.0]]])   # 4 members, 1 frame
    assert uncertainty.ensemble_disagreement(means)[0] == pytest.approx((1 + 1 + 9 + 9) / 4)
    agreeing = np.repeat(means[:1], 4, axis=0)
    assert uncertainty.ensemble_disagreement(agreeing)[0] == pytest.approx(0.0)


def test_ensemble_mixture_scores_average_each_members_own_scores() -> None:
    rng = np.random.default_rng(4)
    pi = rng.dirichlet(np.ones(3), size=(5, 7))                     # 5 members, 7 frames, K = 3
    mu = rng.normal(size=(5, 7, 3, 2))
    variance = rng.uniform(0.01, 1.0, size=(5, 7, 3, 2))
    for baseline in (False, True):
        averaged = uncertainty.ensemble_mixture_scores(pi, mu, variance, baseline)
        members = [uncertainty.mixture_scores(pi[m], mu[m], variance[m], baseline) for m in range(5)]
        for name in ("epistemic", "aleatoric", "pi_entropy"):
            expected = np.mean([m[f"mdn_{name}"] for m in members], axis=0)
            np.testing.assert_allclose(averaged[f"ensemble_{name}"], expected, rtol=1e-12)
    # one member alone: its own scores
    single = uncertainty.ensemble_mixture_scores(pi[:1], mu[:1], variance[:1])
    np.testing.assert_allclose(single["ensemble_aleatoric"],
                               uncertainty.mixture_scores(pi[0], mu[0], variance[0])["mdn_aleatoric"])
    with pytest.raises(ValueError, match="expected \\(M, n, K\\)"):
        uncertainty.ensemble_mixture_scores(pi[0], mu[0], variance[0])


def test_rank_fusion_is_the_mean_of_normalised_ranks() -> None:
    first = np.array([10.0, 0.0, 5.0, 7.0])
    second = np.array([0.1, 0.4, 0.2, 0.3])
    fused = uncertainty.rank_fusion(first, second)
    np.testing.assert_allclose(fused, [(4 + 1) / 8, (1 + 4) / 8, (2 + 2) / 8, (3 + 3) / 8])
    with pytest.raises(ValueError, match="different lengths"):
        uncertainty.rank_fusion(first, second[:3])


def test_out_of_distribution_inputs_get_higher_epistemic_reconstruction_and_classical_scores(
        trained: models.ModelSet) -> None:
    for n_frames in models.FRAMES:
        inside, _ = synthetic_samples(300, n_frames, seed=100 + n_frames)
        outside, _ = synthetic_samples(300, n_frames, seed=200 + n_frames, shift=6.0)
        inside_scores = trained.score_inputs(n_frames, inside)
        outside_scores = trained.score_inputs(n_frames, outside)
        labels = np.r_[np.zeros(300), np.ones(300)]
        for name in ("mdn_epistemic", "vae_reconstruction", "ensemble_disagreement",
                     "ensemble_epistemic", "isolation_forest", "knn_distance"):
            auroc = roc_auc_score(labels, np.r_[inside_scores[name], outside_scores[name]])
            assert auroc > 0.95, (n_frames, name, auroc)
            assert np.median(outside_scores[name]) > np.median(inside_scores[name]), (n_frames, name)


def test_training_twice_with_the_same_seed_gives_the_same_scores(trained: models.ModelSet) -> None:
    again = models.train_on_arrays(train_arrays(), "blocked", FAST)
    probe, _ = synthetic_samples(200, 5, seed=7, shift=1.0)
    for n_frames, inputs in ((1, probe[:, :33]), (5, probe)):
        first, second = trained.score_inputs(n_frames, inputs), again.score_inputs(n_frames, inputs)
        for name in uncertainty.SCORE_NAMES:
            np.testing.assert_allclose(second[name], first[name], rtol=0, atol=1e-6, err_msg=name)
    assert again.training_curves == trained.training_curves


def test_a_different_seed_gives_different_networks(trained: models.ModelSet) -> None:
    other = models.train_on_arrays(train_arrays(), "blocked",
                                   models.TrainingConfig(epochs=1, threads=1, seed=1,
                                                         isolation_forest_estimators=50))
    probe, _ = synthetic_samples(50, 1, seed=8)
    difference = np.abs(other.score_inputs(1, probe)["mdn_epistemic"]
                        - trained.score_inputs(1, probe)["mdn_epistemic"])
    assert difference.max() > 1e-4


def test_serialisation_round_trip_gives_identical_scores(trained: models.ModelSet) -> None:
    restored = models.ModelSet.from_bytes(trained.to_bytes())
    assert restored.config == trained.config
    assert restored.protocol == "blocked"
    assert restored.training_curves == trained.training_curves
    assert restored.training_seconds == trained.training_seconds
    for n_frames in models.FRAMES:
        probe, _ = synthetic_samples(100, n_frames, seed=9, shift=2.0)
        first, second = trained.score_inputs(n_frames, probe), restored.score_inputs(n_frames, probe)
        for name in uncertainty.SCORE_NAMES:
            np.testing.assert_array_equal(second[name], first[name], err_msg=name)
    with pytest.raises(ValueError, match="format"):
        buffer = io.BytesIO()
        torch.save({"format": "something-else"}, buffer)
        models.ModelSet.from_bytes(buffer.getvalue())


def test_normalisation_uses_expert_training_inputs_by_default_and_abnormal_on_request() -> None:
    train = train_arrays(n=400)
    abnormal = {k: synthetic_samples(200, k, seed=50 + k, shift=3.0) for k in models.FRAMES}
    config = models.TrainingConfig(epochs=1, threads=1, isolation_forest_estimators=10)
    plain = models.train_on_arrays(train, "paper", config, abnormal)
    np.testing.assert_allclose(plain.normalisations[1].input_mean, train[1][0].mean(axis=0), atol=1e-5)
    np.testing.assert_allclose(plain.normalisations[5].input_std, train[5][0].std(axis=0), rtol=1e-4)
    np.testing.assert_allclose(plain.normalisations[1].target_mean, train[1][1].mean(axis=0), atol=1e-6)
    both = models.train_on_arrays(train, "paper", models.TrainingConfig(
        epochs=1, threads=1, isolation_forest_estimators=10, normalisation="expert_abnormal"), abnormal)
    combined = np.concatenate([train[1][0], abnormal[1][0]])
    np.testing.assert_allclose(both.normalisations[1].input_mean, combined.mean(axis=0), atol=1e-5)
    # the classical detectors' reference set stays the expert training inputs
    assert len(both.reference_inputs[1]) == len(train[1][0])


def test_baseline_options_change_the_networks_and_the_scores() -> None:
    train = train_arrays(n=400)
    baseline = models.train_on_arrays(train, "paper", models.TrainingConfig(
        epochs=1, threads=1, isolation_forest_estimators=10, baseline=True))
    mdn = baseline.networks["mdn_1f"]
    assert isinstance(mdn.dropout, torch.nn.Dropout) and mdn.dropout.p == 0.25
    assert not baseline.networks["vae_1f"].kl
    probe, _ = synthetic_samples(100, 1, seed=3)
    pi, mu, variance = (t[0].detach().numpy() for t in mdn(torch.from_numpy(
        baseline.normalisations[1].inputs(probe)).unsqueeze(0)))
    assert variance.max() <= 1.0 + 1e-6        # sigma = sig_max * sigmoid(.) with sig_max = 1
    expected = uncertainty.mixture_scores(pi, mu, variance, baseline=True)["mdn_epistemic"]
    np.testing.assert_allclose(baseline.score_inputs(1, probe)["mdn_epistemic"], expected, rtol=1e-5)


def test_gradient_clipping_option_changes_training_only_when_set() -> None:
    inputs, targets = synthetic_samples(300, 1, seed=5)
    curves = {}
    for clip in (None, 1e6, 1e-3):
        config = models.TrainingConfig(epochs=2, threads=1, gradient_clip_norm=clip)
        _, curves[clip] = models.train_network("mdn", 1, inputs, targets, config)
    assert curves[1e6] == curves[None]          # a bound never reached leaves training unchanged
    assert curves[1e-3] != curves[None]         # a tight bound slows the descent
    assert curves[1e-3][-1] > curves[None][-1]


def test_training_curve_has_one_loss_per_epoch_and_decreases(trained: models.ModelSet) -> None:
    assert set(trained.training_curves) == {f"{k}_{n}f" for k in ("mdn", "vae", "ensemble")
                                            for n in models.FRAMES}
    for name, curve in trained.training_curves.items():
        assert len(curve) == FAST.epochs
        assert curve[-1] < curve[0], name
    assert all(seconds > 0 for seconds in trained.training_seconds.values())


def test_wrong_input_width_is_rejected_with_the_expected_shape(trained: models.ModelSet) -> None:
    with pytest.raises(ValueError, match=r"expected \(n >= 1, 173\)"):
        trained.score_inputs(5, np.zeros((4, 33), dtype=np.float32))
    with pytest.raises(ValueError, match="mdn_1f: inputs have 34 columns; expected 33"):
        models.train_network("mdn", 1, np.zeros((10, 34), np.float32), np.zeros((10, 2), np.float32), FAST)


def test_scores_table_covers_every_score_and_separates_far_abnormal_frames(trained: models.ModelSet) -> None:
    n = 200
    expert_1, _ = synthetic_samples(n, 1, seed=31)
    expert_5, _ = synthetic_samples(n, 5, seed=32)
    abnormal_1, _ = synthetic_samples(n, 1, seed=33, shift=5.0)
    abnormal_5, _ = synthetic_samples(n, 5, seed=34, shift=5.0)
    index = pl.DataFrame({
        "scenario": [f"s{i // 50}" for i in range(2 * n)], "frame": list(range(2 * n)),
        "partition_key": ["fmtc/any/expert"] * n + ["fmtc/straight/near_collision"] * n,
        "is_expert": [True] * n + [False] * n,
        **{c: [False] * n + [c == "straight_near_collision"] * n for c in CATEGORY_NAMES},
    })
    table = scores.scores_table(trained, index, np.r_[expert_1, abnormal_1], np.r_[expert_5, abnormal_5])
    assert table.columns == [*scores.INDEX_COLUMNS, *scores.score_columns()]
    assert table.height == 2 * n
    labels = ~table["is_expert"].to_numpy()
    for column in ("mdn_epistemic_5f", "vae_reconstruction_1f", "fusion_5f", "knn_distance_5f"):
        assert roc_auc_score(labels, table[column].to_numpy()) > 0.99, column


def test_training_curves_png_is_a_png_image(trained: models.ModelSet) -> None:
    png = plots.training_curves_png(trained)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(png) > 10_000


def synthetic_features(seed: int = 0) -> pl.DataFrame:
    """A features table (FEATURES.md layout): 4 expert scenarios in 50-frame blocks, 2 abnormal ones."""
    rng = np.random.default_rng(seed)
    parts = []
    for index, (key, n) in enumerate([("fmtc/any/expert", 200)] * 4
                                     + [("fmtc/crossroad/near_collision", 60)] * 2):
        expert = key.endswith("/expert")
        inputs, actions = synthetic_samples(n, 1, seed=seed + index, shift=0.0 if expert else 4.0)
        block = np.arange(n) // 50 + 4 * index if expert else np.full(n, -1)
        blocked_test = np.isin(block % 4, [1]) if expert else np.ones(n, bool)
        paper_test = rng.uniform(size=n) < 0.2 if expert else np.ones(n, bool)
        parts.append(pl.DataFrame({
            "scenario": [f"{'expert' if expert else 'abnormal'}_scenario_{index:03d}"] * n,
            "frame": np.arange(1, n + 1, dtype=np.int32), "partition_key": [key] * n,
            "is_expert": [expert] * n,
            **{c: [not expert and c == "crossroad_near_collision"] * n for c in CATEGORY_NAMES},
            **{f"s{i:02d}": inputs[:, i] for i in range(33)},
            "a0": actions[:, 0], "a1": actions[:, 1], "block": block.astype(np.int32),
            "split_paper": np.where(paper_test, "test", "train"),
            "split_blocked": np.where(blocked_test, "test", "train"),
        }))
    return pl.concat(parts)


def test_train_models_uses_expert_training_frames_only_and_scores_every_test_window() -> None:
    features = synthetic_features()
    trained = models.train_models(features, "blocked", FAST)
    # training frames minus the five guard frames on each side of the test block (frames 51-100)
    train = features.filter(pl.col("is_expert") & (pl.col("split_blocked") == "train")
                            & ~pl.col("frame").is_between(46, 50)
                            & ~pl.col("frame").is_between(101, 105))
    states = train.select([f"s{i:02d}" for i in range(33)]).to_numpy()
    assert len(trained.reference_inputs[1]) == train.height
    np.testing.assert_allclose(trained.normalisations[1].input_mean, states.mean(axis=0), atol=1e-5)

    table = scores.score_frames(trained, features, "blocked")
    test = features.filter(pl.col("split_blocked") == "test")
    # every test frame that ends a five-frame window inside one block (abnormal: inside the scenario)
    expected = test.filter(((pl.col("frame") - 1) % 50 >= 4) | ~pl.col("is_expert") & (pl.col("frame") >= 5))
    scored = sorted(table.select("scenario", "frame").rows())
    assert scored == sorted(expected.select("scenario", "frame").rows())
    # the 1-frame scores are those of the same frame's state
    frame = table.row(17, named=True)
    state = features.filter((pl.col("scenario") == frame["scenario"]) & (pl.col("frame") == frame["frame"]))
    own = trained.score_inputs(1, state.select([f"s{i:02d}" for i in range(33)]).to_numpy())
    assert frame["knn_distance_1f"] == pytest.approx(own["knn_distance"][0], abs=1e-9)
    assert frame["mdn_epistemic_1f"] == pytest.approx(own["mdn_epistemic"][0], rel=1e-6)
    assert roc_auc_score(~table["is_expert"].to_numpy(), table["knn_distance_5f"].to_numpy()) > 0.99
    with pytest.raises(ValueError, match="trained for protocol 'blocked'"):
        scores.score_frames(trained, features, "paper")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_adam_updates_equal_torch_adam_to_float_rounding(dtype: torch.dtype) -> None:
    torch.manual_seed(0)
    shapes = [(3, 33, 16), (3, 1, 16), (16, 7), (7,)]
    ours = [torch.nn.Parameter(torch.randn(*shape, dtype=dtype)) for shape in shapes]
    theirs = [torch.nn.Parameter(p.detach().clone()) for p in ours]
    for p in ours:
        p.grad = torch.zeros_like(p)              # allocated once, overwritten in place (as training)
    optimiser = models._Adam(ours, lr=1e-3, weight_decay=1e-4)
    reference = torch.optim.Adam(theirs, lr=1e-3, weight_decay=1e-4)
    start = [p.detach().clone() for p in ours]
    tolerance = 1e-6 if dtype == torch.float32 else 1e-13     # about ten roundings of a unit value
    for step in range(40):
        rate = 1e-3 if step < 20 else 9e-4                 # the late learning rate, as in training
        optimiser.lr = rate
        reference.param_groups[0]["lr"] = rate
        for mine, other in zip(ours, theirs):
            mine.grad.copy_(torch.randn_like(mine) * (0.01 if step % 7 == 0 else 1.0))
            other.grad = mine.grad.clone()
        optimiser.step()
        reference.step()
        for mine, other in zip(ours, theirs):
            torch.testing.assert_close(mine.detach(), other.detach(), rtol=tolerance, atol=tolerance)
    for mine, before in zip(ours, start):            # the steps moved every parameter far more
        assert (mine.detach() - before).abs().median() > 1000 * tolerance


def test_adam_refuses_a_replaced_gradient_tensor() -> None:
    parameter = torch.nn.Parameter(torch.ones(4))
    parameter.grad = torch.ones(4)
    optimiser = models._Adam([parameter], lr=1e-3, weight_decay=0.0)
    optimiser.step()
    assert torch.all(parameter.detach() < 1.0)
    parameter.grad = torch.ones(4)
    with pytest.raises(RuntimeError, match="gradient tensor was replaced"):
        optimiser.step()


def _mixture_nll_by_torch_distributions(network: models.MixtureDensityNetwork, x: torch.Tensor,
                                        y: torch.Tensor) -> torch.Tensor:
    """The MDN loss from torch.distributions: -sum over members of the mean log-likelihood."""
    pi, mu, variance = network(x)
    components = torch.distributions.Independent(torch.distributions.Normal(mu, variance.sqrt()), 1)
    mixture = torch.distributions.MixtureSameFamily(torch.distributions.Categorical(probs=pi), components)
    return -mixture.log_prob(y).mean(dim=1).sum()


@pytest.mark.parametrize("members, baseline", [(1, False), (1, True), (3, False), (3, True)])
def test_mdn_gradient_step_equals_autograd_of_the_mixture_likelihood(members: int, baseline: bool) -> None:
    torch.manual_seed(1)
    network = models.MixtureDensityNetwork(33, members, components=4, hidden=16,
                                           dropout=0.25 if baseline else 0.0,
                                           sigma_max=1.0 if baseline else None).double().train()
    x = torch.randn(members, 20, 33, dtype=torch.double)
    y = torch.randn(members, 20, 2, dtype=torch.double)
    torch.manual_seed(2)                                    # the same dropout masks in both
    expected = _mixture_nll_by_torch_distributions(network, x, y)
    expected_grads = torch.autograd.grad(expected, list(network.parameters()))
    torch.manual_seed(2)
    loss = network.gradient_step(x, y, network.dense_layers())
    assert loss == pytest.approx(expected.item(), rel=1e-12)
    for parameter, grad in zip(network.parameters(), expected_grads):
        torch.testing.assert_close(parameter.grad, grad, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("members, n", [(1, 300), (1, 256), (3, 300)])
def test_mdn_minibatch_steps_equal_gradient_steps_on_the_slices(members: int, n: int) -> None:
    """The epoch loop's path (numpy slices into the compiled step for one member, a short last
    minibatch) gives the losses and gradients of ``gradient_step`` on each slice."""
    torch.manual_seed(5)
    network = models.MixtureDensityNetwork(33, members, components=4, hidden=16, dropout=0.25,
                                           sigma_max=1.0).train()
    x, y = torch.randn(members, n, 33), torch.randn(members, n, 2)
    layers = network.dense_layers()
    torch.manual_seed(6)
    expected = []
    for start in range(0, n, 128):
        loss = network.gradient_step(x[:, start:start + 128], y[:, start:start + 128], layers)
        expected.append((loss, [p.grad.clone() for p in network.parameters()]))
    torch.manual_seed(6)                                    # the same dropout masks in both
    steps = 0
    with torch.no_grad():
        for loss, (expected_loss, grads) in zip(network.minibatch_steps(x, y, layers, 128), expected):
            assert loss == expected_loss
            for parameter, grad in zip(network.parameters(), grads):
                assert torch.equal(parameter.grad, grad)
            steps += 1
    assert steps == len(expected) == -(-n // 128)


@pytest.mark.parametrize("kl", [True, False])
def test_vae_gradient_step_equals_autograd_of_its_loss(kl: bool) -> None:
    torch.manual_seed(3)
    network = models.VariationalAutoEncoder(33, hidden=16, latent=4, kl=kl).double().train()
    x = torch.randn(20, 33, dtype=torch.double)
    torch.manual_seed(4)                                    # the same noise draw in both
    expected = network.loss(x)
    expected_grads = torch.autograd.grad(expected, list(network.parameters()))
    torch.manual_seed(4)
    loss = network.gradient_step(x, network.dense_layers())
    assert loss == pytest.approx(expected.item(), rel=1e-12)
    for parameter, grad in zip(network.parameters(), expected_grads):
        torch.testing.assert_close(parameter.grad, grad, rtol=1e-10, atol=1e-12)


def test_mdn_loss_gradient_matches_finite_differences() -> None:
    head = torch.randn(2, 7, 4 * (1 + 2 * models.ACTION_DIM), dtype=torch.double, requires_grad=True)
    targets = torch.randn(2, 7, models.ACTION_DIM, dtype=torch.double)
    for sigma_max in (None, 1.0):
        assert torch.autograd.gradcheck(
            lambda h: models._MixtureNegativeLogLikelihood.apply(h, targets, 4, sigma_max), (head,))


@pytest.mark.parametrize("threads", [1, None])
def test_training_runs_the_blas_libraries_on_one_thread(threads) -> None:
    """numpy's and scipy's OpenBLAS (the classical detectors' and normalisation's products; the
    compiled steps' before they moved to MKL): inside the training settings every BLAS library
    runs one thread (a thread per core spun beside torch's own and doubled the CPU time of
    protocols trained side by side); outside, the libraries' own setting is back."""
    import scipy.linalg.cython_blas  # noqa: F401  (numba's BLAS, loaded before it is limited)
    from threadpoolctl import threadpool_info, threadpool_limits

    def blas_threads() -> list[int]:
        return [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]

    with threadpool_limits(limits=2, user_api="blas"):    # what a 2-core machine starts with
        before = blas_threads()
        with models.torch_settings(threads):
            inside = blas_threads()
        assert blas_threads() == before
    assert set(before) == {2} and inside and set(inside) == {1}


def test_the_mkl_routines_of_the_compiled_steps_are_found_and_a_missing_one_is_named() -> None:
    from r3_ops.learning import mkl_kernel

    mkl_kernel.require_symbols(mkl_kernel.SYMBOLS, mkl_kernel.TORCH_LIBRARY)
    with pytest.raises(ImportError, match=r"libtorch_cpu\.so: does not export no_such_routine_"):
        mkl_kernel.require_symbols(("sgemm_", "no_such_routine_"), mkl_kernel.TORCH_LIBRARY)
    a, b = np.arange(6, dtype=np.float32).reshape(2, 3), np.arange(12, dtype=np.float32).reshape(3, 4)
    out = np.empty((2, 4), dtype=np.float32)
    mkl_kernel.gemm(a, b.T.copy().T, out)                  # a Fortran-order operand
    np.testing.assert_array_equal(out, a @ b)
    big = np.random.default_rng(0).standard_normal((60, 50))   # float64, row slices (ld > columns)
    out = np.empty((10, 40))
    mkl_kernel.gemm(big[5:15, :30], big[20:50, 10:50], out)
    np.testing.assert_allclose(out, big[5:15, :30] @ big[20:50, 10:50], rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="no unit stride"):
        mkl_kernel.gemm(big[::2, ::2][:10, :25], big[20:45, 10:50], out)
    values = np.linspace(-30.0, 30.0, 7)
    exponentials = values.copy()
    mkl_kernel.exp_in_place(exponentials)
    np.testing.assert_allclose(exponentials, np.exp(values), rtol=1e-15)
    mkl_kernel.log_in_place(exponentials)
    np.testing.assert_allclose(exponentials, values, rtol=1e-14, atol=1e-14)
    with pytest.raises(ValueError, match="contiguous float64"):
        mkl_kernel.exp_in_place(values[::2])


@pytest.mark.parametrize("sigma_max", [None, 1.0])
def test_sigma_parts_match_softplus_and_sigmoid_over_the_whole_float_range(sigma_max) -> None:
    """The compiled standard deviations (MKL's vector exponential, ``|raw|`` held at 40) against
    float64 references, from values near zero to far beyond where an exponential underflows."""
    from scipy.special import expit

    from r3_ops.learning import mixture_kernel

    raw = np.array([[-1e6, -700.0, -88.0, -40.5, -20.0, -1.0, -1e-7, 0.0],
                    [1e-7, 0.5, 3.0, 20.0, 40.5, 88.0, 700.0, 1e6]], dtype=np.float32)
    sigma, log_sigma, slope = (np.empty_like(raw) for _ in range(3))
    mixture_kernel.sigma_parts(raw, sigma_max, sigma, log_sigma, slope)
    x = raw.astype(np.float64)
    if sigma_max is None:
        expected, expected_slope = np.logaddexp(0.0, x) + 1e-3, expit(x)
    else:
        expected, expected_slope = sigma_max * expit(x) + 1e-4, sigma_max * expit(x) * expit(-x)
    np.testing.assert_allclose(sigma, expected.astype(np.float32), rtol=2e-7)
    np.testing.assert_allclose(log_sigma, np.log(expected).astype(np.float32), rtol=2e-7, atol=1e-7)
    np.testing.assert_allclose(slope, expected_slope.astype(np.float32), rtol=2e-7, atol=5e-18)
    assert np.isfinite(sigma).all() and (sigma > 0).all()
