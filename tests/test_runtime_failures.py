"""``r3 materialize``'s failures (r3_assets.runtime): every partition that can run runs, the
fan-in run that needs a failed partition is skipped and says so, the root cause of each failed
partition is printed last on one line and Dagster's tracebacks are not; a failed ERROR check
fails its run and names the check. Through the ``r3`` command itself: a setting that is no
number, and an ``R3_RAW`` that does not exist (a typo), each end with a line naming the variable
and a non-zero exit code."""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys
from pathlib import Path

import dagster as dg
import pyarrow as pa
import pytest

from r3_assets.checks import table_checks
from r3_assets.runtime import materialize as materialize_module
from r3_assets.runtime.materialize import materialize
from r3_assets.runtime.runs import CLI_PID_TAG, PID_TAG, root_cause
from r3_ops.core.categories import PARTITION_KEYS

REPO = Path(__file__).resolve().parents[1]

PARTITIONS = dg.StaticPartitionsDefinition(["a", "b", "c"])


def _defs() -> dg.Definitions:
    @dg.asset(partitions_def=PARTITIONS)
    def frames(context) -> int:
        if context.partition_key == "b":
            try:
                {}["frame 7"]
            except KeyError as error:
                raise ValueError("b.mcap: frame 7: timestamp goes back 2.5 s") from error
        return 1

    @dg.asset(deps=[frames])
    def fan_in() -> None:
        return None

    @dg.asset
    def unrelated() -> None:
        return None

    return dg.Definitions(assets=[frames, fan_in, unrelated])


@pytest.mark.parametrize("parallel", [1, 2])
def test_every_partition_runs_the_dependent_fan_in_is_skipped_and_the_cause_comes_last(
        dagster_instance, capfd, monkeypatch, parallel):
    """One partition run after another here, or two at a time in forked processes: the same
    lines in plan order, the same runs; the run processes end on their own (nothing has to
    interrupt them, which would print their tracebacks)."""
    stops: list[object] = []
    monkeypatch.setattr(materialize_module, "stop_run_processes", lambda *args: stops.append(args))
    lines: list[str] = []
    ok = materialize(_defs(), dagster_instance, echo=lines.append, parallel=parallel)
    assert stops == [] and multiprocessing.active_children() == []
    assert not ok
    assert [line.split(" ... ")[1].split(" ")[0] for line in lines[:4]] == [
        "ok", "FAILED", "ok", "SKIPPED"]
    assert lines[0].startswith("[1/4] a: frames") and lines[2].startswith("[3/4] c: frames")
    assert "fan_in" in lines[3] and "unrelated" in lines[3]
    assert lines[4] == "skipped (all partitions): it reads from failed b"
    assert lines[-2:] == ["1 of 4 runs FAILED:",
                          "  b: frames: ValueError: b.mcap: frame 7: timestamp goes back 2.5 s"]
    runs = {r.tags.get("dagster/partition"): r.status for r in dagster_instance.get_runs()}
    assert runs == {"a": dg.DagsterRunStatus.SUCCESS, "b": dg.DagsterRunStatus.FAILURE,
                    "c": dg.DagsterRunStatus.SUCCESS}
    for run in dagster_instance.get_runs():                  # launched by this process
        assert run.tags[CLI_PID_TAG] == str(os.getpid())
        executed_here = run.tags[PID_TAG] == str(os.getpid())
        assert executed_here == (parallel == 1 or "dagster/partition" not in run.tags), run.tags
    console = capfd.readouterr()
    assert "DagsterExecutionStepExecutionError" not in console.out + console.err
    assert "Traceback" not in console.out + console.err
    assert "Stack Trace" not in console.out + console.err


def test_root_cause_stops_at_the_users_exception():
    try:
        try:
            raise KeyError("x")
        except KeyError as inner:
            raise ValueError("log.mcap: topic /ins: frame 3: NaN latitude\nsecond line") \
                from inner
    except ValueError:
        import sys

        from dagster._utils.error import serializable_error_info_from_exc_info

        user = serializable_error_info_from_exc_info(sys.exc_info())
    wrapper = user._replace(cls_name="DagsterExecutionStepExecutionError",
                            message="Error occurred while executing op \"x\":", cause=user)
    assert root_cause(wrapper) == \
        "ValueError: log.mcap: topic /ins: frame 3: NaN latitude; second line"
    assert root_cause(None) == "failed (no error recorded)"


def test_a_failed_error_check_fails_the_run_and_names_the_check(dagster_instance, tmp_path):
    from r3_assets.partitions import categories
    from r3_assets.resources import TableIOManager
    from r3_ops.core.categories import PARTITION_KEYS
    from r3_ops.core.schemas import TRACKS

    @dg.asset(key=["logs", "tracks"], partitions_def=categories)
    def tracks() -> pa.Table:
        columns = {f.name: [0] * 2 for f in TRACKS}
        columns.update(scenario=["s1", "s1"], frame=[0, 1], l=[4.5, 4.5], w=[1.8, 1.8],
                       v=[5.0, 99.0])  # 99 m/s is out of range
        return pa.table(columns, schema=TRACKS)

    defs = dg.Definitions(
        assets=[tracks], asset_checks=[table_checks(["logs", "tracks"], TRACKS,
                                                    {"v": (-60.0, 60.0)})],
        resources={"io_manager": TableIOManager(root=str(tmp_path / "data"))})
    lines: list[str] = []
    ok = materialize(defs, dagster_instance, partitions=[PARTITION_KEYS[0]], echo=lines.append)
    assert not ok
    assert lines[0].startswith(f"[1/1] {PARTITION_KEYS[0]}: logs/tracks ... FAILED")
    assert lines[-1].endswith("1 blocking asset check failed with ERROR severity: "
                              "logs/tracks: value_ranges"), lines
    assert lines[-1].startswith(f"  {PARTITION_KEYS[0]}: logs__tracks__checks: ")


def test_a_failed_non_blocking_error_check_fails_the_command_a_warning_does_not(
        dagster_instance):
    @dg.asset
    def model() -> int:
        return 1

    @dg.asset_check(asset=model)
    def loss_decreased() -> dg.AssetCheckResult:
        return dg.AssetCheckResult(passed=False)  # severity ERROR, the default

    @dg.asset_check(asset=model)
    def few_epochs() -> dg.AssetCheckResult:
        return dg.AssetCheckResult(passed=False, severity=dg.AssetCheckSeverity.WARN)

    lines: list[str] = []
    ok = materialize(dg.Definitions(assets=[model], asset_checks=[loss_decreased, few_epochs]),
                     dagster_instance, echo=lines.append)
    assert not ok
    assert lines[0].startswith("[1/1] (all partitions): model ... FAILED")
    assert lines[0].endswith(" s, 1 check(s) warned)")
    assert lines[1:] == ["(all partitions): check model:few_epochs warned",
                         "1 of 1 runs FAILED:",
                         "  (all partitions): check model:loss_decreased failed (ERROR)"]


def test_a_failed_warning_check_is_named_and_the_command_succeeds(dagster_instance):
    @dg.asset
    def table() -> int:
        return 1

    @dg.asset_check(asset=table)
    def above_chance() -> dg.AssetCheckResult:
        return dg.AssetCheckResult(passed=False, severity=dg.AssetCheckSeverity.WARN)

    lines: list[str] = []
    assert materialize(dg.Definitions(assets=[table], asset_checks=[above_chance]),
                       dagster_instance, echo=lines.append)
    assert lines[0].startswith("[1/1] (all partitions): table ... ok (")
    assert lines[1:] == ["(all partitions): check table:above_chance warned"]


def _r3(tmp_path, *args: str, **env: str) -> subprocess.CompletedProcess:
    """``r3`` in a subprocess with a fresh DAGSTER_HOME and data root in ``tmp_path``."""
    environment = {**os.environ, "DAGSTER_HOME": str(tmp_path / "home"),
                   "R3_DATA": str(tmp_path / "data"), "R3_PRESET": "tiny",
                   "R3_DEPLOYMENT": "local", "PYTHONPATH": str(REPO), **env}
    return subprocess.run([sys.executable, "-m", "r3_assets.runtime.cli", *args], cwd=REPO,
                          env=environment, capture_output=True, text=True, timeout=900)


def test_a_setting_that_is_not_a_number_is_named_and_nothing_runs(tmp_path):
    result = _r3(tmp_path, "materialize", R3_SEED="abc")
    assert result.returncode == 2, result
    assert "R3_SEED='abc': expected an integer" in result.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "home").exists() or not list((tmp_path / "home").rglob("*.db"))


def test_a_mistyped_r3_raw_fails_the_command_naming_the_folder_and_writes_nothing(tmp_path):
    missing = tmp_path / "recordings-typo"
    result = _r3(tmp_path, "materialize", "--select", "logs/point_clouds", "--partition",
                 PARTITION_KEYS[0], R3_RAW=str(missing))
    assert result.returncode == 1, result
    last = result.stdout.strip().splitlines()[-1]
    assert f"R3_RAW={missing}: no such folder" in last, result.stdout[-2000:]
    assert not (tmp_path / "data" / "logs").exists() or \
        not list((tmp_path / "data" / "logs").rglob("*.parquet"))
