"""The published variant (issue 14, REFERENCE §7): the authors' scoring against the golden file,
their configuration, their windows on the real release, and reproducible training."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from r3_ops.learning import features as feature_stage
from r3_ops.learning import published
from r3_ops.sources.release import open_release

ABNORMAL = ("abnormal/scenario_026", "abnormal/scenario_086", "abnormal/scenario_200",
            "abnormal/scenario_300")
"""Abnormal scenarios of the small real subset (0 .. 7 objects per frame, a heading beyond pi)."""


@pytest.fixture(scope="module")
def golden(published_golden: Path) -> dict[str, np.ndarray]:
    """Inputs and outputs of the authors' scoring functions (../shared/data/golden)."""
    with np.load(published_golden) as data:
        return {key: data[key] for key in data.files}


@pytest.fixture(scope="module")
def subset(release_archive: Path) -> pl.DataFrame:
    """Features (published config) of the shortest expert scenario and a few abnormal ones."""
    with open_release(release_archive) as release:
        scenarios = release.scenarios()
        expert = min((s for s in scenarios if s.partition_key.endswith("/expert")),
                     key=lambda s: s.n_frames)
        names = {expert.name, *(name.replace("/", "_") for name in ABNORMAL)}
        chosen = [s for s in scenarios if s.name in names]
        ego, tracks = release.read_scenarios(chosen)
        keys = {s.name: s.partition_key for s in chosen}
    return feature_stage.build_features(pl.from_arrow(ego), pl.from_arrow(tracks), keys,
                                        published.FEATURES)


@pytest.fixture(scope="module")
def raw_frames(release_archive: Path, tmp_path_factory) -> dict[tuple[str, int], dict]:
    """Frame JSON of the abnormal subset, unpacked with GNU tar and read with json."""
    root = tmp_path_factory.mktemp("raw")
    subprocess.run(["tar", "-xzf", str(release_archive), "-C", str(root),
                    *(f"dataset/{folder}" for folder in ABNORMAL)], check=True)
    frames = {}
    for folder in ABNORMAL:
        for path in (root / "dataset" / folder / "data").glob("*.json"):
            frames[folder.replace("/", "_"), int(path.stem)] = json.loads(path.read_text())
    return frames


def test_published_mixture_scores_equal_the_golden_file(golden) -> None:
    result = published.mixture_uncertainties(golden["pi"], golden["mu"], golden["sigma"])
    np.testing.assert_allclose(result["mdn_epistemic"], golden["epistemic"], rtol=1e-12, atol=0)
    np.testing.assert_allclose(result["mdn_aleatoric"], golden["aleatoric"], rtol=1e-12, atol=0)
    np.testing.assert_allclose(result["mdn_pi_entropy"], golden["pi_entropy"], rtol=1e-12, atol=0)


def test_published_reconstruction_score_equals_the_golden_file(golden) -> None:
    result = published.reconstruction_score(golden["x"], golden["x_reconstructed"])
    np.testing.assert_allclose(result, golden["reconstruction"], rtol=1e-10, atol=0)


def test_published_scoring_differs_from_the_projects_own_definitions(golden) -> None:
    # the project's plain scores (variance = sigma^2, no flattening, summed dims) disagree
    from r3_ops.learning import uncertainty

    own = uncertainty.mixture_scores(golden["pi"], golden["mu"], golden["sigma"] ** 2)
    assert not np.allclose(own["mdn_aleatoric"], golden["aleatoric"], rtol=1e-3)
    assert not np.allclose(own["mdn_epistemic"], golden["epistemic"], rtol=1e-3)


def test_published_config_matches_the_authors_scripts() -> None:
    # values as written in main.py argument defaults, solver.py, MDN/*.py, VAE/*.py,
    # tools/mixquality.py and script/run.sh (commit 923d0b2)
    expected = {
        "seed": 0, "epochs": 100, "batch_size": 128, "learning_rate": 1e-3,
        "weight_decay": 1e-4, "adam_eps": 1e-8, "lr_gamma": 0.9, "lr_step": 50,
        "components": 10, "mdn_hidden": (128, 128), "dropout": 0.25, "sigma_max": 1.0,
        "sigma_floor": 1e-8, "mu_bias_range": (-3.0, 3.0), "likelihood_floor": 1e-8,
        "mdn_gradient_clip_norm": None, "vae_gradient_clip_norm": 1.0,
        "vae_layers": ((1, 128, 32), (5, 256, 128)), "pi_temperature": 0.1,
        "entropy_epsilon": 1e-8, "reconstruction_temperature": 10.0, "train_fraction": 0.8,
        "frames": (1, 5),
    }
    config = published.PublishedConfig()
    assert {name: getattr(config, name) for name in expected} == expected
    assert published.FEATURES.dummies == "baseline" and not published.FEATURES.wrap_heading


def test_published_networks_have_the_authors_shapes_and_initialisation() -> None:
    config = published.PublishedConfig()
    torch.manual_seed(0)
    mdn = published.PublishedMDN(33, config)
    linear = [m for m in mdn.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linear] == [
        (33, 128), (128, 128), (128, 10), (128, 20), (128, 20)]
    dropout = [m.p for m in mdn.modules() if isinstance(m, torch.nn.Dropout)]
    assert dropout == [0.25, 0.25]
    bias = mdn.fc_mu.bias.detach().numpy()
    assert bias.min() >= -3 and bias.max() <= 3 and bias.std() > 1.0    # U(-3, 3): std 1.73
    assert all(float(m.bias.detach().abs().max()) == 0.0 for m in linear if m is not mdn.fc_mu)
    # Kaiming normal (fan in, gain sqrt 2): std sqrt(2 / 128) for the second hidden layer
    assert linear[1].weight.std().item() == pytest.approx(np.sqrt(2 / 128), rel=0.05)
    mdn.eval()
    pi, mu, sigma = mdn(torch.randn(7, 33))
    assert torch.allclose(pi.sum(1), torch.ones(7))
    assert mu.shape == sigma.shape == (7, 10, 2)
    assert float(sigma.min()) > 0 and float(sigma.max()) <= 1.0 + 1e-8
    vae = published.PublishedVAE(173, *config.vae_size(5))
    assert [(m.in_features, m.out_features) for m in vae.modules()
            if isinstance(m, torch.nn.Linear)] == [(173, 256), (256, 128), (256, 128),
                                                   (128, 256), (256, 173)]


def test_windows_follow_the_loader_layout_and_drop_each_scenarios_last_frame(subset,
                                                                           raw_frames) -> None:
    for n_frames in (1, 5):
        samples = published.windows(subset, n_frames)
        counts = subset.group_by("scenario").len()
        per_scenario = samples.index.group_by("scenario").len()
        joined = counts.join(per_scenario, on="scenario", suffix="_windows")
        assert (joined["len_windows"] == joined["len"] - n_frames).all()
        assert samples.inputs.shape[1] == {1: 33, 5: 173}[n_frames]
        # expert windows come first (the loader's expert list before the abnormal one)
        expert = samples.index["is_expert"].to_numpy()
        assert expert[:expert.sum()].all()
    # a hand-built five-frame window of abnormal_scenario_086 from the raw JSON
    samples = published.windows(subset, 5)
    name, last = "abnormal_scenario_086", 9
    row = samples.index.with_row_index().filter(
        (pl.col("scenario") == name) & (pl.col("frame") == last))["index"][0]
    expected: list[float] = []
    for frame in range(last - 4, last + 1):
        raw = raw_frames[name, frame]
        if frame < last:
            expected += [raw["ax"], raw["omega"]]
        expected += [raw["v"], raw["decision"], raw["deviation"]]
        for slot in range(5):
            if slot < len(raw["objects"]):
                o = raw["objects"][slot]
                expected += [o["x"], o["y"], o["theta"], o["v"], o["ax"], o["omega"]]
            else:
                expected += [0.0] * 6
    np.testing.assert_allclose(samples.inputs[row], np.float32(expected), rtol=0, atol=0)
    np.testing.assert_allclose(samples.targets[row], np.float32(
        [raw_frames[name, last]["ax"], raw_frames[name, last]["omega"]]), rtol=0, atol=0)
    # the last frame of a scenario ends no window
    n = max(f for s, f in raw_frames if s == name)
    assert samples.index.filter(pl.col("scenario") == name)["frame"].max() == n - 1


def test_split_is_one_seeded_permutation_of_all_expert_windows() -> None:
    config = published.PublishedConfig(seed=3)
    train, test = published.split_expert(1000, config)
    assert len(train) == 800 and len(test) == 200
    assert sorted(np.concatenate([train, test]).tolist()) == list(range(1000))
    again, _ = published.split_expert(1000, config)
    np.testing.assert_array_equal(train, again)
    other, _ = published.split_expert(1000, published.PublishedConfig(seed=4))
    assert not np.array_equal(train, other)
    torch.manual_seed(3)                            # the authors: torch.manual_seed; randperm
    np.testing.assert_array_equal(np.concatenate([train, test]), torch.randperm(1000).numpy())


def test_published_training_is_reproducible_and_scores_every_test_window(subset) -> None:
    """Trained twice, once network after network in this process and once on two worker
    processes side by side: the same weights bit for bit, the same scores."""
    config = published.PublishedConfig(epochs=2)
    first = published.train_published(subset, config, workers=1)
    second = published.PublishedModels.from_bytes(
        published.train_published(subset, config, workers=2).to_bytes())
    assert list(first.networks) == list(second.networks) == ["mdn_1f", "vae_1f", "mdn_5f", "vae_5f"]
    for name, network in first.networks.items():
        for key, value in network.state_dict().items():
            assert torch.equal(value, second.networks[name].state_dict()[key]), (name, key)
    scores_first = published.score_published(first, subset)
    scores_second = published.score_published(second, subset)
    assert scores_first.equals(scores_second)
    for n_frames in (1, 5):
        chosen = scores_first.filter(pl.col("frames") == n_frames)
        samples = published.windows(subset, n_frames)
        n_expert = int(samples.index["is_expert"].sum())
        assert int(chosen["is_expert"].sum()) == n_expert - int(n_expert * 0.8)
        assert int((~chosen["is_expert"]).sum()) == int((~samples.index["is_expert"]).sum())
    table = published.published_metric_table(scores_first)
    assert table.select("score", "frames").rows() == [
        (s, n) for s in published.SCORE_NAMES for n in (1, 5)]


def test_paper_comparison_of_the_paper_itself_has_zero_differences(paper_table3: Path) -> None:
    paper = json.loads(paper_table3.read_text())
    rows = []
    for entry in paper["rows"]:
        row = {"score": published.PAPER_SCORES[entry["score"]], "frames": entry["frames"]}
        for column, auroc, aupr in zip(paper["columns"], entry["auroc"], entry["aupr"]):
            category = published.PAPER_COLUMNS[column]
            row[f"{category}_auroc"], row[f"{category}_aupr"] = auroc, aupr
        rows.append(row)
    comparison = published.paper_comparison(pl.DataFrame(rows), paper)
    assert len(comparison) == 64
    summary = published.comparison_summary(comparison)
    assert summary["mean_abs_d_auroc"] == 0 and summary["max_abs_d_aupr"] == 0
    shifted = pl.DataFrame(rows).with_columns(pl.col("straight_near_collision_auroc") + 0.1)
    summary = published.comparison_summary(published.paper_comparison(shifted, paper))
    assert summary["max_abs_d_auroc"] == pytest.approx(0.1)
    assert summary["mean_abs_d_auroc"] == pytest.approx(0.1 * 8 / 64)


def test_gradient_clipping_follows_solver_py_and_bounds_a_huge_gradient() -> None:
    # solver.py at 923d0b2: self.CLIP = 1 applied in train_VAE, commented out in train_mdn
    config = published.PublishedConfig()
    assert config.vae_gradient_clip_norm == 1.0 and config.mdn_gradient_clip_norm is None

    def one_step(clip: float | None) -> tuple[float, torch.Tensor]:
        torch.manual_seed(0)
        network = torch.nn.Linear(3, 1)
        before = network.weight.detach().clone()
        optimiser = torch.optim.SGD(network.parameters(), lr=1.0)
        loss = 1e6 * network(torch.ones(1, 3)).sum()      # gradient norm 2e6 (weights and bias)
        published.optimiser_step(network, optimiser, loss, clip)
        norm = torch.sqrt(sum((p.grad ** 2).sum() for p in network.parameters())).item()
        return norm, network.weight.detach() - before

    clipped_norm, clipped_update = one_step(config.vae_gradient_clip_norm)
    assert clipped_norm == pytest.approx(1.0, rel=1e-5)           # rescaled to the clip norm
    assert float(clipped_update.abs().max()) <= 1.0
    raw_norm, raw_update = one_step(config.mdn_gradient_clip_norm)
    assert raw_norm == pytest.approx(2e6, rel=1e-5)               # left alone without clipping
    assert float(raw_update.abs().max()) == pytest.approx(1e6, rel=1e-5)


def test_reproduce_cache_names_the_training_code(tmp_path, monkeypatch):
    """Models cached by ``r3 reproduce --cache`` are found again only by the same configuration
    and the same training code: a changed ``published.py`` trains afresh."""
    from pathlib import Path

    from r3_assets.runtime import reproduce
    from r3_ops.learning import published

    config = published.PublishedConfig()
    before = reproduce._cache_path(tmp_path, config)
    assert before == reproduce._cache_path(tmp_path, config)
    changed = tmp_path / "published.py"
    changed.write_bytes(Path(published.__file__).read_bytes() + b"\n# changed\n")
    monkeypatch.setattr(published, "__file__", str(changed))
    assert reproduce._cache_path(tmp_path, config) != before
    assert reproduce._cache_path(None, config) is None


@pytest.mark.parametrize("kind", ["mdn", "vae"])
def test_multi_tensor_adam_and_clipping_give_the_authors_loop_bit_for_bit(kind, monkeypatch) -> None:
    """The variant trains with ``foreach=True`` Adam and clipping; the authors' code uses the
    default per-parameter loops. Same weights after 3 epochs on the same samples."""
    rng = np.random.default_rng(7)
    x = rng.normal(size=(600, 173)).astype(np.float32)
    y = rng.normal(size=(600, 2)).astype(np.float32)
    config = published.PublishedConfig(epochs=3)
    ours, _, _ = published.train_network(kind, 5, x, y, config)
    adam, clip = torch.optim.Adam, torch.nn.utils.clip_grad_norm_
    monkeypatch.setattr(torch.optim, "Adam", lambda params, **kw: adam(params, **{**kw, "foreach": False}))
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_",
                        lambda params, norm, **kw: clip(params, norm, foreach=False))
    theirs, _, _ = published.train_network(kind, 5, x, y, config)
    for key, value in ours.state_dict().items():
        assert torch.equal(value, theirs.state_dict()[key]), key


def _authors_cpu_run(kind: str, expert: np.ndarray, targets: np.ndarray, abnormal: np.ndarray,
                     config: published.PublishedConfig) -> tuple[torch.nn.Module, np.ndarray]:
    """``main.py`` + ``solver.py`` on a CPU, written out with torch's own ``DataLoader``: seed,
    three loaders (each ``randperm``, reseeded before the second and third; ``shuffle=False``),
    the network built and initialised, per epoch the training pass then ``test_eval`` over the
    three loaders, then ``eval_func`` over the expert test and abnormal loaders. Returns the
    network and the VAE's final reconstructions (expert test rows first)."""
    from torch.utils.data import DataLoader, TensorDataset

    torch.manual_seed(config.seed)
    cut = int(len(expert) * config.train_fraction)
    datasets = []
    for split in ("train", "test_e", "test_n"):
        if split != "train":
            torch.manual_seed(config.seed)
        order = torch.randperm(len(expert))
        rows = order[:cut] if split == "train" else order[cut:]
        x = torch.from_numpy(abnormal) if split == "test_n" else torch.from_numpy(expert)[rows]
        y = torch.zeros(len(x), 2) if split == "test_n" else torch.from_numpy(targets)[rows]
        datasets.append(TensorDataset(x, y))
    train, test_e, test_n = (DataLoader(d, batch_size=config.batch_size, shuffle=False)
                             for d in datasets)
    network = published._network(kind, 5, expert.shape[1], config)
    optimiser = torch.optim.Adam(network.parameters(), lr=config.learning_rate,
                                 weight_decay=config.weight_decay, eps=config.adam_eps)
    scheduler = torch.optim.lr_scheduler.StepLR(optimiser, step_size=config.lr_step,
                                                gamma=config.lr_gamma)
    network.train()
    for _ in range(config.epochs):
        for batch_in, batch_out in train:
            if kind == "mdn":
                pi, mu, sigma = network(batch_in)
                loss = published._mdn_nll(pi, mu, sigma, batch_out, config.likelihood_floor).mean()
            else:
                loss = ((network(batch_in) - batch_in) ** 2).sum(dim=1).mean()
            optimiser.zero_grad()
            loss.backward()
            if kind == "vae":
                torch.nn.utils.clip_grad_norm_(network.parameters(), config.vae_gradient_clip_norm)
            optimiser.step()
        scheduler.step()
        network.eval()
        with torch.no_grad():
            for loader in (train, test_e, test_n):
                for batch_in, _ in loader:
                    network(batch_in)
        network.train()
    network.eval()
    reconstructions = []
    if kind == "vae":
        with torch.no_grad():
            for loader in (test_e, test_n):
                reconstructions += [network(batch_in).numpy() for batch_in, _ in loader]
    return network, (np.concatenate(reconstructions) if reconstructions else np.zeros(0))


@pytest.mark.parametrize("kind,seed", [("mdn", 0), ("vae", 0), ("mdn", 4), ("vae", 9)])
def test_training_and_scoring_make_the_authors_random_draws_in_their_order(kind, seed) -> None:
    """Seed s trains like their CPU run with SEED = s: the same weights bit for bit, and the VAE's
    scores draw the same z (the generator continues from training). 300 expert-test and abnormal
    windows give the evaluation passes several minibatches, the last one short."""
    rng = np.random.default_rng(seed)
    expert = rng.normal(size=(1500, 173)).astype(np.float32)
    targets = rng.normal(size=(1500, 2)).astype(np.float32)
    abnormal = rng.normal(size=(330, 173)).astype(np.float32)
    config = published.PublishedConfig(epochs=2, seed=seed)
    with published.torch_settings(config.threads):
        theirs, their_reconstructions = _authors_cpu_run(kind, expert, targets, abnormal, config)
    torch.manual_seed(12345)                        # ours reseeds: nothing carries over
    train, test = published.split_expert(len(expert), config)
    ours, _, state = published.train_network(kind, 5, expert[train], targets[train], config,
                                             held_out=(len(test), len(abnormal)))
    for key, value in ours.state_dict().items():
        assert torch.equal(value, theirs.state_dict()[key]), key
    if kind == "vae":
        with published.torch_settings(config.threads):
            mine = published.vae_reconstructions(
                ours, (torch.from_numpy(expert[test]), torch.from_numpy(abnormal)), state,
                config.batch_size)
        np.testing.assert_array_equal(mine, their_reconstructions)
