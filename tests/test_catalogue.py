"""The raw log catalogue (issue 17): a scan reports bad files instead of failing, unsafe
scenario names and unknown flags are refused, half-written logs wait."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from r3_ops.logformat.writer import LogWriter
from r3_ops.sources.catalogue import SETTLE_S, discover_logs, scan_logs

T0 = 1_700_000_000_000_000_000  # ns, any log time

EXPERT = {"data_type": "expert", "n_frames": 3,
          "location": {"FMTC": False, "highway": True, "urban": False}}
ABNORMAL = {"data_type": "abnormal", "n_frames": 4, "road": {"straight": False, "cross": True},
            "hazard": {"unstable_driving": False, "failing_lane_keeping": False,
                       "dangerous_lane_changing": False, "dangerous_overtaking": False,
                       "near_collision": True}}


def write(path: Path, name: str, summary: dict = EXPERT) -> Path:
    """A finished minimal log: the ``r3.scenario`` metadata and one message (the catalogue reads
    only the metadata)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with LogWriter(path, {**summary, "data_name": name}) as log:
        log.decision(T0, 1)
    return path


def age(path: Path, seconds: float) -> None:
    """Make ``path`` look last modified ``seconds`` ago."""
    then = time.time() - seconds
    os.utime(path, (then, then))


def test_good_logs_are_found_with_their_keys(tmp_path):
    write(tmp_path / "a" / "one.mcap", "expert_scenario_001")
    write(tmp_path / "b" / "two.mcap", "abnormal_scenario_002", ABNORMAL)
    scan = scan_logs(tmp_path)
    assert [(log.scenario, log.partition_key) for log in scan.logs] == [
        ("abnormal_scenario_002", "fmtc/crossroad/near_collision"),
        ("expert_scenario_001", "highway/any/expert")]
    assert scan.quarantined == [] and scan.pending == []
    assert scan.quarantine_markdown() == "(none)"


@pytest.mark.parametrize("name", ["../../../../../../outside/x", "a/b", "..", "bad\0name",
                                  "expert", "location=fmtc"])
def test_unsafe_scenario_name_is_quarantined_naming_file_and_name(tmp_path, name):
    bad = write(tmp_path / "bad.mcap", name)
    write(tmp_path / "good.mcap", "expert_scenario_001")
    scan = scan_logs(tmp_path)
    assert [log.scenario for log in scan.logs] == ["expert_scenario_001"]
    [problem] = scan.quarantined
    assert problem.path == bad and repr(name) in problem.reason
    assert not (tmp_path.parent / "outside").exists()


def test_every_kind_of_bad_file_is_quarantined_and_the_good_log_survives(tmp_path):
    good = write(tmp_path / "good.mcap", "expert_scenario_001")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    truncated = tmp_path / "truncated.mcap"
    data = write(tmp_path / "whole.mcap", "expert_scenario_009").read_bytes()
    (tmp_path / "whole.mcap").unlink()
    truncated.write_bytes(data[: len(data) * 2 // 3])
    flags = write(tmp_path / "flags.mcap", "abnormal_scenario_003",
                  {**ABNORMAL, "hazard": {**ABNORMAL["hazard"], "wrong_way": True,
                                          "tailgating": True}})
    twin_a = write(tmp_path / "x" / "twin.mcap", "expert_scenario_005")
    twin_b = write(tmp_path / "y" / "twin_copy.mcap", "expert_scenario_005")
    for path in (empty, truncated):
        age(path, 2 * SETTLE_S)
    scan = scan_logs(tmp_path)
    assert [log.path for log in scan.logs] == [good]
    reasons = {p.path: p.reason for p in scan.quarantined}
    assert set(reasons) == {empty, truncated, flags, twin_a, twin_b}
    assert reasons[empty] == "empty file (0 bytes)"
    assert reasons[truncated].startswith("truncated MCAP file")
    assert "unknown hazard flags ['tailgating', 'wrong_way']" in reasons[flags]
    for twin in (twin_a, twin_b):
        assert str(twin_a) in reasons[twin] and str(twin_b) in reasons[twin]
        assert "'expert_scenario_005'" in reasons[twin]
    table = scan.quarantine_markdown()
    assert table.startswith("| file | reason |") and f"`{empty}`" in table
    assert discover_logs(tmp_path) == scan.logs


def test_a_log_still_being_written_waits_then_is_quarantined_once_it_stops(tmp_path):
    data = write(tmp_path / "done.mcap", "expert_scenario_001").read_bytes()
    recording = tmp_path / "recording.mcap"
    recording.write_bytes(data[: len(data) // 2])  # no closing magic yet, just written
    scan = scan_logs(tmp_path)
    assert scan.pending == [recording] and scan.quarantined == []
    assert [log.scenario for log in scan.logs] == ["expert_scenario_001"]
    empty = tmp_path / "just_created.mcap"
    empty.write_bytes(b"")
    assert scan_logs(tmp_path).pending == [empty, recording]
    later = time.time() + SETTLE_S + 1
    scan = scan_logs(tmp_path, now=later)
    assert scan.pending == []
    assert {p.path for p in scan.quarantined} == {empty, recording}
