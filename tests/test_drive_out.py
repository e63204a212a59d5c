"""Leave-one-expert-drive-out on the real release: a fold trains on every other expert drive
whole and tests the left-out drive against every abnormal frame; ``r3 drive-out`` writes its
tables (one fold, one epoch: the protocol, not the models' quality, is under test)."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pytest

from r3_assets.runtime import drive_out as command
from r3_ops.learning import drive_out, features as feature_stage
from r3_ops.learning.scores import score_columns
from r3_ops.sources.release import open_release


@pytest.fixture(scope="module")
def table(release_archive: Path) -> pl.DataFrame:
    with open_release(release_archive) as release:
        ego_states, tracks = release.read_scenarios()
        keys = {s.name: s.partition_key for s in release.scenarios()}
    return feature_stage.build_features(pl.from_arrow(ego_states), pl.from_arrow(tracks), keys)


def test_a_fold_trains_on_the_other_drives_whole_and_tests_the_left_out_one(table):
    drives = drive_out.expert_drives(table)
    assert len(drives) == 13
    for drive in (drives[0], drives[6], drives[-1]):
        fold = drive_out.fold_features(table, drive)
        train = feature_stage.sample_arrays(fold, 5, "blocked", "train").index
        test = feature_stage.sample_arrays(fold, 5, "blocked", "test").index
        assert drive not in set(train["scenario"])
        assert set(train["scenario"]) == set(drives) - {drive}
        assert set(test.filter(pl.col("is_expert"))["scenario"]) == {drive}
        assert test.filter(~pl.col("is_expert")).height == feature_stage.sample_arrays(
            table, 5, "blocked", "test").index.filter(~pl.col("is_expert")).height
        # every frame of the other drives trains: one window per frame but the first four of
        # each drive (no block boundary, no guard inside a drive)
        others = fold.filter(pl.col("is_expert") & (pl.col("scenario") != drive))
        assert train.height == others.height - 4 * (len(drives) - 1)
        # abnormal rows are untouched
        assert fold.filter(~pl.col("is_expert")).equals(table.filter(~pl.col("is_expert")))


def test_a_fold_names_what_it_cannot_do(table):
    with pytest.raises(ValueError, match="'abnormal_scenario_001' is not an expert scenario"):
        drive_out.fold_features(table, "abnormal_scenario_001")
    one = table.filter(~pl.col("is_expert") | (pl.col("scenario") == "expert_scenario_001"))
    with pytest.raises(ValueError, match="at least one other expert drive"):
        drive_out.fold_features(one, "expert_scenario_001")


def test_r3_drive_out_writes_the_fold_tables(release_archive, tmp_path):
    out = tmp_path / "drive_out"
    drive = "expert_scenario_004"
    manifest = command.run(str(release_archive), out, workers=1, epochs=1, drives=[drive],
                           log=lambda line: None)
    assert manifest["drives"] == [drive] and manifest["config"]["epochs"] == 1
    cells = pl.read_csv(out / "drive_out_cells.csv")
    assert set(cells["drive"]) == {drive}
    assert cells.height == len(score_columns()) * 8     # score columns x categories
    assert cells["auroc"].is_between(0, 1).all()
    summary = pl.read_csv(out / "drive_out_summary.csv")
    assert (summary["folds"] == 1).all()
    assert (summary["auroc_mean"] == summary["auroc_min"]).all()
    text = (out / "drive_out.md").read_text()
    assert text.startswith("# Leave-one-expert-drive-out (1 folds, 1 epochs)")
    assert json.loads((out / "manifest.json").read_text())["frames"] == 62755
