"""R3 light release importer: exact counts on the real archive, field mapping, bad input."""

from __future__ import annotations

import gzip
import json
import shutil
import subprocess
import tarfile
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest

from r3_ops.core.categories import CATEGORY_NAMES, category_membership, partition_key
from r3_ops.sources.release import ReleaseConfig, open_release
from r3_ops.core.schemas import EGO_STATES, LANE_COLUMNS, TRACKS

SMALL = ("abnormal/scenario_001", "abnormal/scenario_009")
"""Two real 100-frame scenarios copied to a temporary folder for per-frame and bad-input tests."""


@pytest.fixture(scope="module")
def imported(release_archive: Path):
    """The whole release read from the archive: (scenarios, ego_states, tracks)."""
    with open_release(release_archive) as release:
        scenarios = release.scenarios()
        ego_states, tracks = release.read_scenarios()
    return scenarios, ego_states, tracks


@pytest.fixture(scope="module")
def small_source(release_archive: Path, tmp_path_factory) -> Path:
    """A release folder (``<tmp>/dataset/...``) holding only the SMALL scenarios, unpacked from
    the real archive with GNU tar (independently of the importer)."""
    root = tmp_path_factory.mktemp("small_release")
    subprocess.run(["tar", "-xzf", str(release_archive), "-C", str(root),
                    *(f"dataset/{folder}" for folder in SMALL)], check=True)
    return root


@pytest.fixture()
def small_release(small_source: Path, tmp_path: Path) -> Path:
    """A fresh, writable copy of the small release folder (tests corrupt it)."""
    target = tmp_path / "release"
    shutil.copytree(small_source, target)
    return target


def test_release_has_13_expert_and_369_abnormal_scenarios_sorted_by_name(imported):
    scenarios, _, _ = imported
    kinds = Counter(s.data_type for s in scenarios)
    assert kinds == {"expert": 13, "abnormal": 369}
    names = [s.name for s in scenarios]
    assert names == sorted(names) and len(set(names)) == len(names)
    assert all(s.name == f"{s.data_type}_{s.folder.split('/')[1]}" for s in scenarios)
    assert all(s.partition_key == partition_key(s.summary) for s in scenarios)


def test_frame_totals_match_the_release(imported):
    scenarios, ego_states, _ = imported
    frames = Counter()
    roads = Counter()
    for s in scenarios:
        frames[s.data_type] += s.n_frames
        if s.data_type == "abnormal":
            roads[s.partition_key.split("/")[1]] += s.n_frames
    assert frames == {"expert": 42_400, "abnormal": 20_355}
    assert roads == {"straight": 13_300, "crossroad": 7_055}
    assert ego_states.num_rows == 42_400 + 20_355
    rows = Counter(ego_states.column("scenario").to_pylist())
    assert rows == {s.name: s.n_frames for s in scenarios}


def test_eight_category_frame_counts_with_multilabel_membership(imported):
    _, ego_states, _ = imported
    scenarios = imported[0]
    key_of = {s.name: s.partition_key for s in scenarios}
    counts = Counter()
    for name, n in Counter(ego_states.column("scenario").to_pylist()).items():
        for category, member in category_membership(key_of[name]).items():
            counts[category] += n * member
    expected = dict(zip(CATEGORY_NAMES, (6_360, 6_650, 1_785, 925, 5_620, 1_380, 530, 5_145)))
    assert dict(counts) == expected


def test_tables_have_the_shared_schemas_and_contiguous_frames(imported):
    _, ego_states, tracks = imported
    assert ego_states.schema.equals(EGO_STATES) and tracks.schema.equals(TRACKS)
    frame = ego_states.column("frame").to_numpy()
    time_s = ego_states.column("time_s").to_numpy()
    np.testing.assert_allclose(time_s, (frame - 1) * 0.1, rtol=0, atol=1e-9)
    starts = frame == 1
    assert np.all(np.diff(frame)[~starts[1:]] == 1)
    assert ego_states.column("has_lanes").to_numpy().all()
    assert ego_states.column("complete").to_numpy().all()
    assert tracks.num_rows == 46_126


def test_observed_decision_codes_are_one_to_four_with_documented_counts(imported):
    scenarios, ego_states, _ = imported
    type_of = {s.name: s.data_type for s in scenarios}
    counts = Counter(zip((type_of[n] for n in ego_states.column("scenario").to_pylist()),
                         ego_states.column("decision").to_pylist()))
    assert counts == {("expert", 1): 34_652, ("expert", 2): 1_479, ("expert", 3): 825,
                      ("expert", 4): 5_444, ("abnormal", 1): 19_250, ("abnormal", 2): 610,
                      ("abnormal", 3): 107, ("abnormal", 4): 388}
    speed = ego_states.column("speed_mps").to_numpy()
    decision = ego_states.column("decision").to_numpy()
    assert speed[decision == 4].mean() < 0.5 < min(speed[decision == c].mean() for c in (1, 2, 3))


def test_frame_json_values_land_in_their_columns(small_source: Path):
    folder = small_source / "dataset" / "abnormal" / "scenario_009"
    raw = json.loads((folder / "data" / "000003.json").read_text())
    with open_release(small_source) as release:
        (scenario,) = [s for s in release.scenarios() if s.folder == "abnormal/scenario_009"]
        ego_states, tracks = release.read_scenario(scenario)
    row = ego_states.filter(pc.equal(ego_states["frame"], 3)).to_pylist()[0]
    mapping = {"latitude_deg": "x", "longitude_deg": "y", "heading_rad": "theta", "speed_mps": "v",
               "accel_lon_mps2": "ax", "accel_lat_mps2": "ay", "yaw_rate_rps": "omega",
               "lane_deviation_m": "deviation", "decision": "decision"}
    for column, key in mapping.items():
        assert row[column] == raw[key], column
    for column in LANE_COLUMNS:
        lane, coefficient = column[4], column[6:]
        assert row[column] == raw["lanes"][int(lane)][coefficient]
    assert row["time_s"] == pytest.approx(0.2) and row["scenario"] == "abnormal_scenario_009"
    objects = tracks.filter(pc.equal(tracks["frame"], 3)).to_pylist()
    assert len(objects) == len(raw["objects"]) > 0
    for got, want in zip(objects, raw["objects"]):
        assert {k: got[k] for k in want} == want


def test_folder_parent_dataset_folder_and_archives_give_identical_tables(small_source, tmp_path):
    ustar = {"format": tarfile.USTAR_FORMAT}  # plain ustar headers: the importer's fast path
    archives = {"plain.tar.gz": ("w:gz", ustar), "plain.tar": ("w", ustar),
                # a pax global header is outside the fast ustar path: read by tarfile instead
                "pax.tar.gz": ("w:gz", {"format": tarfile.PAX_FORMAT,
                                        "pax_headers": {"comment": "r3"}}),
                "gnu.tar.bz2": ("w:bz2", {"format": tarfile.GNU_FORMAT})}
    for name, (mode, options) in archives.items():
        with tarfile.open(tmp_path / name, mode, **options) as tar:
            tar.add(small_source / "dataset", arcname="dataset")
    results = []
    for source in (small_source, small_source / "dataset", *(tmp_path / n for n in archives)):
        with open_release(source) as release:
            results.append((release.scenarios(), release.read_scenarios()))
    for scenarios, (ego_states, tracks) in results[1:]:
        assert scenarios == results[0][0]
        assert ego_states.equals(results[0][1][0]) and tracks.equals(results[0][1][1])
    assert [s.name for s in results[0][0]] == ["abnormal_scenario_001", "abnormal_scenario_009"]


def test_frame_period_from_config_sets_time(small_source):
    with open_release(small_source, ReleaseConfig(frame_period_s=0.05)) as release:
        ego_states, _ = release.read_scenario(release.scenarios()[0])
    assert ego_states["time_s"].to_pylist()[:3] == [0.0, 0.05, 0.1]


def test_malformed_frame_json_names_the_file(small_release):
    path = small_release / "dataset/abnormal/scenario_001/data/000010.json"
    path.write_text(path.read_text()[:-40])
    with open_release(small_release) as release:
        with pytest.raises(ValueError, match=r"scenario_001/data/000010\.json: malformed JSON"):
            release.read_scenario(release.scenarios()[0])


def test_missing_frame_file_is_named(small_release):
    (small_release / "dataset/abnormal/scenario_001/data/000057.json").unlink()
    with pytest.raises(ValueError, match=r"scenario_001/data/000057\.json: frame 57 is missing"
                                         r".*n_frames = 100"):
        open_release(small_release)


def test_scenario_without_frame_files_is_rejected(small_release):
    shutil.rmtree(small_release / "dataset/abnormal/scenario_009/data")
    with pytest.raises(ValueError, match=r"scenario_009/data/?: no frame files"):
        open_release(small_release)


def test_summary_with_zero_frames_is_rejected(small_release):
    path = small_release / "dataset/abnormal/scenario_009/summary.json"
    path.write_text(path.read_text().replace('"n_frames": 100', '"n_frames": 0'))
    with pytest.raises(ValueError, match=r"scenario_009/summary\.json: n_frames is 0"):
        open_release(small_release)


@pytest.mark.parametrize("key", ["n_frames", "data_type", "hazard"])
def test_missing_summary_key_is_named(small_release, key):
    path = small_release / "dataset/abnormal/scenario_001/summary.json"
    summary = json.loads(path.read_text())
    del summary[key]
    path.write_text(json.dumps(summary))
    with pytest.raises(ValueError, match=rf"scenario_001/summary\.json: .*missing keys.*{key}"):
        open_release(small_release)


def test_missing_frame_key_and_non_finite_value_name_the_frame(small_release):
    path = small_release / "dataset/abnormal/scenario_009/data/000042.json"
    original = json.loads(path.read_text())
    broken = dict(original)
    del broken["omega"]
    path.write_text(json.dumps(broken))
    with open_release(small_release) as release:
        scenario = release.scenarios()[1]
        with pytest.raises(ValueError, match=r"000042\.json: frame 42 is missing keys \['omega'\]"):
            release.read_scenario(scenario)
        path.write_text(json.dumps({**original, "v": float("nan")}))
        with pytest.raises(ValueError, match=r"000042\.json: frame 42: ego key 'v' is nan"):
            release.read_scenario(scenario)


def test_frame_without_lanes_is_flagged_incomplete(small_release):
    path = small_release / "dataset/abnormal/scenario_001/data/000005.json"
    frame = json.loads(path.read_text())
    del frame["lanes"]
    path.write_text(json.dumps(frame))
    with open_release(small_release) as release:
        ego_states, _ = release.read_scenario(release.scenarios()[0])
    has_lanes = ego_states["has_lanes"].to_numpy(zero_copy_only=False)
    assert np.flatnonzero(~has_lanes).tolist() == [4]
    assert ego_states["complete"].to_pylist() == has_lanes.tolist()
    assert np.isnan(ego_states["lane0_c0"].to_numpy()[4])
    assert ego_states["lane_deviation_m"][4].as_py() == frame["deviation"]


def test_truncated_archive_is_a_clear_error(release_archive, tmp_path):
    truncated = tmp_path / "truncated.tar.gz"
    truncated.write_bytes(release_archive.read_bytes()[:200_000])
    with pytest.raises(ValueError, match=r"truncated\.tar\.gz: cannot read the archive"):
        open_release(truncated)


def test_corrupt_archive_header_and_gzip_data_are_clear_errors(small_source, tmp_path):
    plain = tmp_path / "small.tar"
    with tarfile.open(plain, "w", format=tarfile.USTAR_FORMAT) as tar:
        tar.add(small_source / "dataset", arcname="dataset")
    data = bytearray(plain.read_bytes())
    data[3] ^= 0xFF  # in the name field of the first member's header: its checksum fails
    corrupt = tmp_path / "corrupt.tar"
    corrupt.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"corrupt\.tar: cannot read the archive \(corrupt header "
                                         r"at byte 0\)"):
        open_release(corrupt)
    compressed = bytearray(gzip.compress(bytes(plain.read_bytes())))
    compressed[len(compressed) // 2] ^= 0xFF
    flipped = tmp_path / "flipped.tar.gz"
    flipped.write_bytes(bytes(compressed))
    with pytest.raises(ValueError, match=r"flipped\.tar\.gz: cannot read the archive"):
        open_release(flipped)


def test_not_a_release_folder_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="not an R3 release folder"):
        open_release(tmp_path)


@pytest.mark.parametrize("name", ["../../../../../../outside/x", "a/b", "..", "abnormal\0x",
                                  "fmtc", "hazards=near_collision", ""])
def test_unsafe_data_name_is_rejected_naming_the_summary_and_the_name(small_release, name):
    path = small_release / "dataset/abnormal/scenario_001/summary.json"
    summary = json.loads(path.read_text())
    path.write_text(json.dumps({**summary, "data_name": name}))
    with pytest.raises(ValueError) as error:
        open_release(small_release)
    message = str(error.value)
    assert "scenario_001/summary.json" in message and repr(name) in message


def test_unknown_hazard_flag_is_rejected_naming_the_flag(small_release):
    path = small_release / "dataset/abnormal/scenario_009/summary.json"
    summary = json.loads(path.read_text())
    summary["hazard"]["wrong_way_driving"] = True
    path.write_text(json.dumps(summary))
    with pytest.raises(ValueError, match=r"scenario_009/summary\.json: .*unknown hazard flags "
                                         r"\['wrong_way_driving'\]"):
        open_release(small_release)
