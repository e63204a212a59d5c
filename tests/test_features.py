"""Features on the real R3 release: hand-computed states, dummies, order, windows and splits."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from r3_ops.core.categories import CATEGORY_NAMES, category_membership
from r3_ops.learning.features import (FeatureConfig, build_features, feature_schema, sample_arrays,
                             state_columns)
from r3_ops.sources.release import open_release

RAW = ("expert/scenario_003", "abnormal/scenario_001", "abnormal/scenario_009",
       "abnormal/scenario_026", "abnormal/scenario_086")
"""Scenarios whose raw frame JSON the tests read: 0, 1, 2 and up to 7 objects per frame, and an
object heading beyond pi (abnormal_scenario_086 frame 5)."""

STATES = state_columns(5)


@pytest.fixture(scope="module")
def release_tables(release_archive: Path):
    """The whole release, imported from the archive: (ego_states, tracks, partition keys)."""
    with open_release(release_archive) as release:
        ego_states, tracks = release.read_scenarios()
        keys = {s.name: s.partition_key for s in release.scenarios()}
    return pl.from_arrow(ego_states), pl.from_arrow(tracks), keys


@pytest.fixture(scope="module")
def features(release_tables) -> pl.DataFrame:
    ego_states, tracks, keys = release_tables
    return build_features(ego_states, tracks, keys, FeatureConfig())


@pytest.fixture(scope="module")
def raw_frames(release_archive: Path, tmp_path_factory) -> dict[tuple[str, int], dict]:
    """Frame JSON of the RAW scenarios, unpacked from the archive with GNU tar and read with
    json (independently of the importer)."""
    root = tmp_path_factory.mktemp("raw")
    subprocess.run(["tar", "-xzf", str(release_archive), "-C", str(root),
                    *(f"dataset/{folder}" for folder in RAW)], check=True)
    frames = {}
    for folder in RAW:
        name = folder.replace("/", "_")
        for path in (root / "dataset" / folder / "data").glob("*.json"):
            frames[name, int(path.stem)] = json.loads(path.read_text())
    return frames


def hand_state(frame: dict, dummies: str = "paper", order: str = "nearest") -> list[float]:
    """The 33-d state of one frame JSON, written out plainly (REFERENCE §6)."""
    objects = list(frame["objects"])
    if order == "nearest":
        objects.sort(key=lambda o: math.hypot(o["x"], o["y"]))
    state = [frame["v"], frame["deviation"], frame["decision"]]
    for slot in range(5):
        if slot < len(objects):
            o = objects[slot]
            heading = (o["theta"] + math.pi) % (2 * math.pi) - math.pi
            state += [o["x"], o["y"], heading, o["v"], o["ax"], o["omega"]]
        elif dummies == "paper":
            state += [0.0, 0.0, 0.0, frame["v"], frame["ax"], 0.0]
        else:
            state += [0.0] * 6
    return state


def row_of(table: pl.DataFrame, scenario: str, frame: int) -> dict:
    rows = table.filter((pl.col("scenario") == scenario) & (pl.col("frame") == frame))
    assert len(rows) == 1
    return rows.row(0, named=True)


CASES = [("abnormal_scenario_001", 5, 0), ("abnormal_scenario_009", 3, 1),
         ("abnormal_scenario_026", 10, 2), ("abnormal_scenario_086", 5, 2),
         ("expert_scenario_003", 503, 6), ("expert_scenario_003", 505, 7)]


@pytest.mark.parametrize("scenario, frame, n_objects", CASES)
def test_state_and_action_equal_hand_computed_values(features, raw_frames, scenario, frame,
                                                     n_objects):
    raw = raw_frames[scenario, frame]
    assert len(raw["objects"]) == n_objects
    row = row_of(features, scenario, frame)
    expected = np.array(hand_state(raw), dtype=np.float32)
    np.testing.assert_array_equal(np.array([row[c] for c in STATES], dtype=np.float32), expected)
    assert (row["a0"], row["a1"]) == (np.float32(raw["ax"]), np.float32(raw["omega"]))


def test_dummies_move_with_the_ego_in_paper_mode_and_are_zero_in_baseline(release_tables,
                                                                         features, raw_frames):
    raw = raw_frames["abnormal_scenario_009", 3]
    paper = row_of(features, "abnormal_scenario_009", 3)
    for slot in range(1, 5):
        values = [paper[f"s{3 + 6 * slot + i:02d}"] for i in range(6)]
        assert values == [0.0, 0.0, 0.0, np.float32(raw["v"]), np.float32(raw["ax"]), 0.0]
    ego_states, tracks, keys = release_tables
    baseline = build_features(ego_states, tracks, keys, FeatureConfig(dummies="baseline"))
    row = row_of(baseline, "abnormal_scenario_009", 3)
    assert [row[c] for c in STATES[9:]] == [0.0] * 24
    assert [row[c] for c in STATES[:9]] == [paper[c] for c in STATES[:9]]


def test_paper_order_is_nearest_first_and_baseline_order_is_list_order(release_tables,
                                                                      raw_frames):
    ego_states, tracks, keys = release_tables
    subset = ["abnormal_scenario_026", "expert_scenario_003"]
    ego = ego_states.filter(pl.col("scenario").is_in(subset))
    objects = tracks.filter(pl.col("scenario").is_in(subset))
    # The release lists objects nearest first already; reverse each frame's list to tell apart.
    reversed_objects = (objects.with_row_index("position")
                        .sort("scenario", "frame", "position", descending=[False, False, True])
                        .drop("position"))
    paper = build_features(ego, reversed_objects, keys, FeatureConfig())
    baseline = build_features(ego, reversed_objects, keys, FeatureConfig(dummies="baseline"))
    for scenario, frame in (("abnormal_scenario_026", 10), ("expert_scenario_003", 505)):
        raw = dict(raw_frames[scenario, frame])
        np.testing.assert_array_equal(
            np.array([row_of(paper, scenario, frame)[c] for c in STATES], dtype=np.float32),
            np.array(hand_state(raw), dtype=np.float32))
        raw["objects"] = raw["objects"][::-1]
        np.testing.assert_array_equal(
            np.array([row_of(baseline, scenario, frame)[c] for c in STATES], dtype=np.float32),
            np.array(hand_state(raw, dummies="baseline", order="list"), dtype=np.float32))
    far_first = row_of(baseline, "abnormal_scenario_026", 10)
    near_first = row_of(paper, "abnormal_scenario_026", 10)
    assert math.hypot(far_first["s03"], far_first["s04"]) > math.hypot(near_first["s03"],
                                                                        near_first["s04"])


def test_relative_heading_is_wrapped_into_minus_pi_pi(features, raw_frames):
    raw = raw_frames["abnormal_scenario_086", 5]
    thetas = [o["theta"] for o in raw["objects"]]
    assert max(thetas) > math.pi
    row = row_of(features, "abnormal_scenario_086", 5)
    headings = [row["s05"], row["s11"]]
    assert all(-math.pi <= h < math.pi for h in headings)
    assert any(h == pytest.approx(t - 2 * math.pi, abs=1e-6) for h in headings for t in thetas)


def test_five_frame_window_is_five_states_then_four_actions(features):
    samples = sample_arrays(features, 5, "paper", "test")
    assert samples.inputs.shape[1] == 173 and samples.targets.shape[1] == 2
    position = samples.index.with_row_index("i").filter(
        (pl.col("scenario") == "abnormal_scenario_026") & (pl.col("frame") == 10))["i"][0]
    frames = [row_of(features, "abnormal_scenario_026", f) for f in range(6, 11)]
    states = [f[c] for f in frames for c in STATES]
    actions = [f[c] for f in frames[:4] for c in ("a0", "a1")]
    np.testing.assert_array_equal(samples.inputs[position], np.array(states + actions, np.float32))
    np.testing.assert_array_equal(samples.targets[position], [frames[4]["a0"], frames[4]["a1"]])


def test_one_frame_samples_are_the_frame_state_and_action(features):
    samples = sample_arrays(features, 1, "blocked", "train")
    assert samples.inputs.shape[1] == 33
    joined = samples.index.select("scenario", "frame").join(
        features, on=["scenario", "frame"], how="left", maintain_order="left")
    np.testing.assert_array_equal(samples.inputs, joined.select(STATES).to_numpy())
    np.testing.assert_array_equal(samples.targets, joined.select("a0", "a1").to_numpy())


@pytest.mark.parametrize("protocol", ["paper", "blocked"])
def test_windows_never_cross_scenarios_or_blocks(features, protocol):
    rows = features.with_row_index("row")
    for split in ("train", "test"):
        samples = sample_arrays(features, 5, protocol, split)
        ends = samples.index.select("scenario", "frame").join(
            rows, on=["scenario", "frame"], how="left", maintain_order="left")
        starts = ends.select("scenario", pl.col("frame") - 4).join(
            rows, on=["scenario", "frame"], how="left", maintain_order="left")
        assert (samples.index["frame"] >= 5).all()
        assert starts["row"].null_count() == 0
        np.testing.assert_array_equal(ends["row"] - starts["row"], 4)
        if protocol == "blocked":
            np.testing.assert_array_equal(ends["block"], starts["block"])
        start_state = samples.inputs[:, :33]
        np.testing.assert_array_equal(start_state, starts.select(STATES).to_numpy())
    expert = features.filter(pl.col("is_expert"))
    n_windows = sum(len(sample_arrays(features, 5, protocol, s, expert_only=True).targets)
                    for s in ("train", "test"))
    groups = ("scenario", "block") if protocol == "blocked" else ("scenario",)
    runs = expert.group_by(groups, maintain_order=True).agg(
        pl.len(), pl.col("split_blocked").first())
    lengths = runs["len"].to_numpy()
    if protocol == "blocked":
        # a training block loses five guard frames on each side that touches a test block
        test = (runs["split_blocked"] == "test").to_numpy()
        same = (runs["scenario"].to_numpy()[1:] == runs["scenario"].to_numpy()[:-1])
        touches_before = np.r_[False, same & test[:-1]] & ~test
        touches_after = np.r_[same & test[1:], False] & ~test
        lengths = lengths - 5 * touches_before - 5 * touches_after
    assert n_windows == int(np.maximum(lengths - 4, 0).sum())


def test_splits_are_80_20_per_expert_scenario_with_abnormal_always_test(features):
    expert = features.filter(pl.col("is_expert"))
    abnormal = features.filter(~pl.col("is_expert"))
    per_scenario = expert.group_by("scenario").agg(
        pl.len().alias("frames"), (pl.col("split_paper") == "test").sum().alias("paper_test"),
        pl.col("block").n_unique().alias("blocks"))
    for row in per_scenario.iter_rows(named=True):
        assert row["paper_test"] == round(0.2 * row["frames"])
    blocks = expert.group_by("scenario", "block").agg(
        pl.col("split_blocked").first(), pl.col("split_blocked").n_unique().alias("n"))
    assert (blocks["n"] == 1).all()
    test_blocks = blocks.group_by("scenario").agg((pl.col("split_blocked") == "test").sum())
    for row in test_blocks.join(per_scenario, on="scenario").iter_rows(named=True):
        assert row["split_blocked"] == round(0.2 * row["blocks"])
    assert (expert["split_paper"] == "test").mean() == pytest.approx(0.2, abs=0.002)
    assert 0.17 < (expert["split_blocked"] == "test").mean() < 0.23
    assert (abnormal["split_paper"] == "test").all() and (abnormal["split_blocked"] == "test").all()
    assert (abnormal["block"] == -1).all()
    for protocol in ("paper", "blocked"):
        train = sample_arrays(features, 1, protocol, "train")
        assert train.index["is_expert"].all()
        test = sample_arrays(features, 1, protocol, "test")
        assert (~test.index["is_expert"]).sum() == len(abnormal)
        only = sample_arrays(features, 1, protocol, "test", expert_only=True)
        # blocked: the guard frames next to test blocks are in neither set
        left_out = 0 if protocol == "paper" else len(expert) - len(only.targets) - len(
            train.targets)
        assert only.index["is_expert"].all() and len(only.targets) + len(train.targets) == len(
            expert) - left_out
        if protocol == "blocked":
            test_blocks = expert.filter(pl.col("split_blocked") == "test").select(
                "scenario", "block").unique()
            # at most ten guard frames per test block (five on each side)
            assert 0 < left_out <= 10 * len(test_blocks)


def test_blocks_are_contiguous_and_about_30_seconds(features):
    expert = features.filter(pl.col("is_expert"))
    sizes = expert.group_by("scenario", "block").len()["len"]
    assert 250 <= sizes.min() and sizes.max() <= 350
    for _, scenario in expert.group_by("scenario"):
        block = scenario.sort("frame")["block"].to_numpy()
        assert block[0] == 0 and np.all(np.diff(block) >= 0) and np.all(np.diff(block) <= 1)


def test_features_built_per_partition_equal_the_whole_release_rows(release_tables, features):
    ego_states, tracks, keys = release_tables
    parts = []
    for key in sorted(set(keys.values())):
        names = [name for name, k in keys.items() if k == key]
        parts.append(build_features(ego_states.filter(pl.col("scenario").is_in(names)),
                                    tracks.filter(pl.col("scenario").is_in(names)),
                                    {name: key for name in names}, FeatureConfig()))
    assert pl.concat(parts).sort("scenario", "frame").equals(features)


def test_labels_follow_the_partition_key(features):
    assert features.schema == pl.Schema(feature_schema())
    per_key = features.group_by("partition_key").agg(
        [pl.col(c).all() for c in CATEGORY_NAMES] + [pl.col(c).any().alias(f"{c}_any")
                                                     for c in CATEGORY_NAMES]
        + [pl.col("is_expert").all()])
    for row in per_key.iter_rows(named=True):
        membership = category_membership(row["partition_key"])
        assert {c: row[c] for c in CATEGORY_NAMES} == membership
        assert {c: row[f"{c}_any"] for c in CATEGORY_NAMES} == membership
        assert row["is_expert"] == row["partition_key"].endswith("/expert")
    assert features["straight_near_collision"].sum() == 5_620


def test_features_are_deterministic_and_the_seed_moves_the_split(release_tables, features):
    ego_states, tracks, keys = release_tables
    shuffled = ego_states.sample(fraction=1.0, shuffle=True, seed=3)
    again = build_features(shuffled, tracks, keys, FeatureConfig())
    assert again.equals(features)
    other = build_features(ego_states, tracks, keys, FeatureConfig(seed=1))
    assert not other["split_paper"].equals(features["split_paper"])
    assert not other["split_blocked"].equals(features["split_blocked"])
    assert other.select(STATES).equals(features.select(STATES))


def test_bad_inputs_name_the_scenario_or_frame(release_tables):
    ego_states, tracks, keys = release_tables
    ego = ego_states.filter(pl.col("scenario") == "abnormal_scenario_026")
    objects = tracks.filter(pl.col("scenario") == "abnormal_scenario_026")
    with pytest.raises(ValueError, match=r"scenarios \['abnormal_scenario_026'\] have no "
                                         r"partition key"):
        build_features(ego, objects, {}, FeatureConfig())
    with pytest.raises(ValueError, match=r"'abnormal_scenario_026' frame 20 has no ego_states"):
        build_features(ego.filter(pl.col("frame") != 20), objects, keys, FeatureConfig())
    broken = ego.with_columns(pl.when(pl.col("frame") == 7).then(float("nan"))
                              .otherwise(pl.col("speed_mps")).alias("speed_mps"))
    with pytest.raises(ValueError, match=r"'abnormal_scenario_026' frame 7: 'speed_mps' is nan"):
        build_features(broken, objects, keys, FeatureConfig())
    with pytest.raises(ValueError, match="frame 3 appears twice"):
        build_features(pl.concat([ego, ego.filter(pl.col("frame") == 3)]), objects, keys,
                       FeatureConfig())


def test_blocked_training_windows_keep_a_guard_gap_of_five_frames_to_test_frames(features) -> None:
    test_frames = features.filter(pl.col("is_expert") & (pl.col("split_blocked") == "test")) \
        .select("scenario", "frame")
    by_scenario = {name: np.sort(group["frame"].to_numpy())
                   for (name,), group in test_frames.group_by("scenario")}
    train = sample_arrays(features, 5, "blocked", "train")
    gaps = []
    for name, group in train.index.group_by("scenario"):
        tests = by_scenario[name[0]]
        ends = group["frame"].to_numpy()
        for first_or_last in (ends - 4, ends):           # the window's oldest and newest frame
            position = np.searchsorted(tests, first_or_last)
            before = tests[np.clip(position - 1, 0, len(tests) - 1)]
            after = tests[np.clip(position, 0, len(tests) - 1)]
            gaps.append(np.minimum(np.abs(first_or_last - before), np.abs(after - first_or_last)))
    gaps = np.concatenate(gaps)
    assert gaps.min() == 6                    # five guard frames between train and test
    # without the guard, training windows would start right after a test block
    paper_like = features.filter(pl.col("is_expert") & (pl.col("split_blocked") == "train"))
    assert len(train.index) < len(paper_like) - 5 * len(by_scenario)


def test_warmup_frames_leave_out_the_same_first_frames_of_every_scenario(release_tables, features):
    """Expert and abnormal scenarios alike lose exactly their first ``warmup_frames`` frames;
    the states of the frames kept are those of the whole table."""
    ego_states, tracks, keys = release_tables
    warm = build_features(ego_states, tracks, keys, FeatureConfig(warmup_frames=3))
    first = features.group_by("scenario").agg(pl.col("frame").sort().head(3).alias("dropped"))
    assert len(warm) == len(features) - 3 * features["scenario"].n_unique()
    dropped = first.explode("dropped").rename({"dropped": "frame"})
    kept = features.join(dropped, on=["scenario", "frame"], how="anti")
    assert warm.select("scenario", "frame", *STATES).equals(kept.select("scenario", "frame",
                                                                        *STATES))
    assert set(warm.filter(~pl.col("is_expert"))["scenario"]) == set(
        features.filter(~pl.col("is_expert"))["scenario"])
    with pytest.raises(ValueError, match="warmup_frames"):
        FeatureConfig(warmup_frames=-1)


def test_logs_features_drop_their_trackers_warmup_and_release_features_keep_every_frame():
    from dataclasses import replace

    from r3_assets.assets.learning_chain import features_config
    from r3_assets.stages import Stages
    from r3_ops.learning.features import tracker_warmup

    stages = Stages()
    assert features_config("release", stages).warmup_frames == 0
    assert features_config("logs", stages).warmup_frames == stages.tracking.min_hits_to_report - 1
    later = replace(stages, tracking=replace(stages.tracking, min_hits_to_report=6))
    assert features_config("logs", later).warmup_frames == 5 == tracker_warmup(6)
    with pytest.raises(ValueError, match="min_hits_to_report"):
        tracker_warmup(0)
