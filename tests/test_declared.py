"""The declared detector (issue 14, part 3) on the real release's held-out frames: the
validation and test halves are disjoint and cover every category, the choice reads only the
validation half, the report's cells are scikit-learn's on the test half, the bootstrap is seeded,
trailing windows never reach across scenarios, gaps or into later frames.

Scores are made up per frame (an informative one and noise), so what the choice must find is
known; the frames, scenarios, blocks and labels are the release's.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from sklearn.metrics import average_precision_score, roc_auc_score

from r3_ops.config.learning import BootstrapConfig, DeclaredConfig
from r3_ops.core.categories import CATEGORY_NAMES
from r3_ops.learning import declared, features as feature_stage
from r3_ops.learning.uncertainty import TrailingWindows, trailing_mean
from r3_ops.sources.release import open_release


@pytest.fixture(scope="module")
def held_out(release_archive: Path) -> pl.DataFrame:
    """The blocked protocol's held-out frames of the whole release (five-frame test windows),
    with their blocks."""
    with open_release(release_archive) as release:
        ego_states, tracks = release.read_scenarios()
        keys = {s.name: s.partition_key for s in release.scenarios()}
    table = feature_stage.build_features(pl.from_arrow(ego_states), pl.from_arrow(tracks), keys)
    index = feature_stage.sample_arrays(table, 5, "blocked", "test").index
    return index.join(table.select("scenario", "frame", "block"), on=["scenario", "frame"],
                      how="left")


def _with_scores(frames: pl.DataFrame, seed: int) -> pl.DataFrame:
    """``good_5f`` ranks abnormal frames higher (AUROC about 0.8), ``noise_1f`` and
    ``other_5f`` are noise."""
    rng = np.random.default_rng(seed)
    n = len(frames)
    abnormal = ~frames["is_expert"].to_numpy()
    return frames.with_columns(
        pl.Series("good_5f", rng.normal(size=n) + 1.2 * abnormal),
        pl.Series("noise_1f", rng.normal(size=n)),
        pl.Series("other_5f", rng.normal(size=n)))


def test_the_halves_share_no_block_or_abnormal_scenario_and_each_category_has_both(held_out):
    for seed in (0, 1, 7):
        halves = declared.validation_halves(held_out, DeclaredConfig(seed=seed))
        table = held_out.with_columns(half=pl.Series(halves, dtype=pl.String))
        expert = table.filter(pl.col("is_expert"))
        per_block = expert.group_by("scenario", "block").agg(pl.col("half").n_unique())
        assert per_block["half"].max() == 1               # a block lies in one half
        abnormal = table.filter(~pl.col("is_expert"))
        assert abnormal.group_by("scenario").agg(pl.col("half").n_unique())["half"].max() == 1
        validation = set(abnormal.filter(pl.col("half") == "validation")["scenario"])
        test = set(abnormal.filter(pl.col("half") == "test")["scenario"])
        assert validation and test and not validation & test
        for category in CATEGORY_NAMES:                   # every category on both sides
            member = abnormal.filter(pl.col(category))
            assert set(member["half"]) == {"validation", "test"}, (seed, category)
        # per partition key, validation holds floor(half) of the units
        for (key,), group in expert.group_by("partition_key"):
            blocks = group.select("scenario", "block", "half").unique()
            assert (blocks["half"] == "validation").sum() == len(blocks) // 2, key
        for (key,), group in abnormal.group_by("partition_key"):
            scenarios = group.select("scenario", "half").unique()
            assert (scenarios["half"] == "validation").sum() == len(scenarios) // 2, key
    first = declared.validation_halves(held_out, DeclaredConfig(seed=0))
    again = declared.validation_halves(held_out, DeclaredConfig(seed=0))
    other = declared.validation_halves(held_out, DeclaredConfig(seed=1))
    assert (first == again).all() and (first != other).any()


def test_a_key_with_one_unit_gives_it_to_test_and_a_missing_block_is_named():
    frames = pl.DataFrame({"scenario": ["e1"] * 4 + ["a1", "a1"],
                           "frame": [0, 1, 2, 3, 0, 1],
                           "partition_key": ["fmtc/any/expert"] * 4
                           + ["fmtc/straight/near_collision"] * 2,
                           "is_expert": [True] * 4 + [False] * 2,
                           "block": [3, 3, 3, 3, -1, -1]})
    assert declared.validation_halves(frames).tolist() == ["test"] * 6
    broken = frames.with_columns(block=pl.when(pl.col("frame") == 2).then(None)
                                 .otherwise(pl.col("block")))
    with pytest.raises(ValueError, match="'e1' 2 has no block"):
        declared.validation_halves(broken)


def test_the_choice_reads_validation_only_and_the_report_is_scikit_learns_on_test(
        held_out, paper_table3):
    scores = _with_scores(held_out, seed=3)
    halves = declared.validation_halves(scores)
    validation = scores.filter(pl.Series(halves == "validation"))
    test = scores.filter(pl.Series(halves == "test"))
    plain = declared.choose_detector(validation, DeclaredConfig(max_fused=2, windows=(1,)))
    assert plain.name == "good_5f"
    assert len(plain.ranking) == 3 + 3                     # three scores, three pairs
    choice = declared.choose_detector(validation)
    # frame-to-frame noise averages out over the longest window; fusing noise in only hurts
    assert choice.name == "trailing_mean(good_5f, 40 frames)"
    ranking = choice.ranking
    assert len(ranking) == 4 * (3 + 3 + 1)                 # four windows: scores, pairs, triple
    assert ranking["mean_auroc"].is_sorted(descending=True)
    assert not set(zip(validation["scenario"], validation["frame"])) & set(
        zip(test["scenario"], test["frame"]))

    published = pl.DataFrame({f"{c}_auroc": [0.6, 0.7] for c in CATEGORY_NAMES})
    paper = json.loads(Path(paper_table3).read_text())
    targets = declared.column_targets(paper, published)
    assert (targets["target"] >= targets["paper_best"]).all()
    assert (targets["target"] >= 0.7).all()
    config = BootstrapConfig(resamples=200)
    report = declared.declared_report(test, choice, targets, config)
    assert report["category"].to_list() == list(CATEGORY_NAMES)
    expert = test["is_expert"].to_numpy()
    # the 40-frame trailing mean, computed here with polars over runs of consecutive frames
    ordered = test.with_row_index("row").sort("scenario", "frame")
    run = ((pl.col("scenario") != pl.col("scenario").shift(1))
           | (pl.col("frame") != pl.col("frame").shift(1) + 1)).fill_null(True).cum_sum()
    smoothed = (ordered.with_columns(run=run)
                .with_columns(pl.col("good_5f").rolling_mean(40, min_samples=1).over("run"))
                .sort("row")["good_5f"].to_numpy())
    for row in report.iter_rows(named=True):
        positive = test[row["category"]].to_numpy() & ~expert
        keep = positive | expert
        values = smoothed[keep]
        assert row["auroc"] == pytest.approx(roc_auc_score(positive[keep], values), abs=1e-12)
        assert row["aupr"] == pytest.approx(average_precision_score(positive[keep], values),
                                            abs=1e-9)
        assert row["auroc_low"] <= row["auroc"] <= row["auroc_high"]
        assert row["beaten"] == (row["auroc"] > row["target"])
        assert row["best_on_test"] >= row["auroc"] - 1e-12
    # the bootstrap is seeded: the same intervals again, others with another seed
    assert declared.declared_report(test, choice, targets, config).equals(report)
    moved = declared.declared_report(test, choice, targets, BootstrapConfig(resamples=200, seed=1))
    assert not moved["auroc_low"].equals(report["auroc_low"])
    assert moved["auroc"].equals(report["auroc"])

    summary = declared.split_summary(scores, halves)
    assert summary["expert_frames"].sum() == int(scores["is_expert"].sum())
    assert summary["abnormal_frames"].sum() == int((~scores["is_expert"]).sum())
    text = declared.report_markdown(report, choice, summary, "blocked")
    assert "`trailing_mean(good_5f, 40 frames)`" in text and "## The split" in text
    assert declared.report_png(report, "t")[:4] == b"\x89PNG"


def test_a_fusion_wins_when_two_scores_each_see_half_of_the_categories(held_out):
    rng = np.random.default_rng(5)
    n = len(held_out)
    straight = held_out.select(pl.any_horizontal(
        [c for c in CATEGORY_NAMES if c.startswith("straight")]))[:, 0].to_numpy()
    crossroad = held_out.select(pl.any_horizontal(
        [c for c in CATEGORY_NAMES if c.startswith("crossroad")]))[:, 0].to_numpy()
    scores = held_out.with_columns(
        pl.Series("straight_1f", rng.normal(size=n) + 2.0 * straight),
        pl.Series("crossroad_1f", rng.normal(size=n) + 2.0 * crossroad))
    halves = declared.validation_halves(scores)
    validation = scores.filter(pl.Series(halves == "validation"))
    plain = declared.choose_detector(validation, DeclaredConfig(windows=(1,)))
    assert plain.name == "rank_fusion(straight_1f, crossroad_1f)"
    choice = declared.choose_detector(validation)
    assert choice.name == "trailing_mean(rank_fusion(straight_1f, crossroad_1f), 40 frames)"


def test_trailing_windows_stay_in_their_scenario_and_run_and_never_read_later_frames():
    # rows shuffled; scenario a has frames 0 1 2 4 5 (a gap before 4), scenario b frames 7 8
    scenario = np.array(["a", "b", "a", "a", "b", "a", "a"], dtype=object)
    frame = np.array([4, 8, 0, 2, 7, 1, 5])
    values = np.array([10.0, 20.0, 1.0, 3.0, 40.0, 2.0, 6.0])
    windows = TrailingWindows(scenario, frame)
    assert windows.mean(values, 1).tolist() == values.tolist()
    assert windows.mean(values, 2).tolist() == [10.0, 30.0, 1.0, 2.5, 40.0, 1.5, 8.0]
    assert windows.mean(values, 3).tolist() == [10.0, 30.0, 1.0, 2.0, 40.0, 1.5, 8.0]
    assert trailing_mean(values, scenario, frame, 99).tolist() == [10.0, 30.0, 1.0, 2.0, 40.0,
                                                                   1.5, 8.0]
    rng = np.random.default_rng(2)
    for draw in (rng.normal(size=7) for _ in range(3)):
        moved = draw.copy()
        moved[2] += 5.0              # frame a/0 moves itself and a/1, a/2 of its run, nothing
        changed = windows.mean(moved, 3) != windows.mean(draw, 3)    # before it or past the gap
        assert changed.tolist() == [False, False, True, True, False, True, False]
    with pytest.raises(ValueError, match="frame 2 of scenario 'a' appears twice"):
        TrailingWindows(np.array(["a", "a"], dtype=object), np.array([2, 2]))
    with pytest.raises(ValueError, match="window 0"):
        windows.mean(values, 0)


def test_candidate_aurocs_are_scikit_learns_with_ties(held_out):
    rng = np.random.default_rng(11)
    scores = held_out.with_columns(                      # integer scores: many ties
        pl.Series("coarse_1f", rng.integers(0, 4, len(held_out)).astype(float)
                  + (~held_out["is_expert"]).cast(pl.Float64).to_numpy()))
    config = DeclaredConfig(windows=(1, 10), max_fused=1)
    choice = declared.choose_detector(scores, config)
    assert sorted(choice.ranking["candidate"]) == ["coarse_1f",
                                                   "trailing_mean(coarse_1f, 10 frames)"]
    row = choice.ranking.filter(pl.col("candidate") == "coarse_1f").row(0, named=True)
    expert = scores["is_expert"].to_numpy()
    for category in CATEGORY_NAMES:
        positive = scores[category].to_numpy() & ~expert
        keep = positive | expert
        assert row[category] == pytest.approx(
            roc_auc_score(positive[keep], scores["coarse_1f"].to_numpy()[keep]), abs=1e-12)


def test_halves_without_both_classes_or_frame_numbers_are_refused(held_out):
    scores = _with_scores(held_out, seed=0).filter(pl.col("is_expert"))
    with pytest.raises(ValueError, match="validation half needs expert and abnormal frames"):
        declared.choose_detector(scores)
    with pytest.raises(ValueError, match=r"validation scores lack columns \['frame'\]"):
        declared.choose_detector(_with_scores(held_out, seed=0).drop("frame"))
