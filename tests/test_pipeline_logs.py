"""End to end on simulated logs (tiny preset): raw_logs -> ... -> logs/metric_table materialized
into a temporary Dagster instance; a killed materialization leaves no partial partition."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import polars as pl
import pytest

from r3_assets.definitions import build_definitions
from r3_assets.runtime.materialize import materialize
from r3_assets.settings import Settings
from r3_ops.core.categories import PARTITION_KEYS
from r3_ops.sources.catalogue import discover_logs
from storage.layout import DataRoot
from storage.parquet import committed_partition, scan_partitions, scan_table
from support.net import free_port

REPO = Path(__file__).resolve().parents[1]
TINY_SELECTION = "*logs/metric_table,*logs/perception_quality,*logs/nuisance_leakage"


@pytest.fixture(scope="module")
def tiny_pipeline(tmp_path_factory, release_archive):
    """The whole logs chain of the tiny preset, materialized once for this module."""
    import dagster as dg

    base = tmp_path_factory.mktemp("tiny_pipeline")
    home = base / "dagster_home"
    home.mkdir()
    (home / "dagster.yaml").write_text((REPO / "deploy" / "dagster.yaml").read_text())
    settings = Settings(data_root=str(base / "data"), raw_folder=None, preset="tiny", seed=0,
                        release_path=str(release_archive), training="quick")
    defs = build_definitions(settings)
    lines: list[str] = []
    with dg.DagsterInstance.from_config(str(home)) as instance:
        ok = materialize(defs, instance, selection=TINY_SELECTION, echo=lines.append)
        yield {"ok": ok, "lines": lines, "root": base / "data", "instance": instance,
               "defs": defs}


def test_every_partition_materializes_with_a_progress_line(tiny_pipeline):
    assert tiny_pipeline["ok"], "\n".join(tiny_pipeline["lines"])
    progress = [line for line in tiny_pipeline["lines"] if line.startswith("[")]
    assert len(progress) == len(PARTITION_KEYS) + 1
    assert all(" ... ok " in line for line in progress)
    # anything after the progress lines names a check that warned
    assert all(line.endswith(" warned") for line in tiny_pipeline["lines"][len(progress):])


def test_point_clouds_hold_every_frame_of_every_log(tiny_pipeline):
    root = tiny_pipeline["root"]
    logs = discover_logs(root / "raw")
    assert {log.partition_key for log in logs} == set(PARTITION_KEYS)
    ego = scan_table(DataRoot(str(root)), "logs", "ego_states")
    per_scenario = dict(ego.group_by("scenario").agg(pl.len()).collect().iter_rows())
    assert per_scenario == {log.scenario: log.n_frames for log in logs}
    points = scan_table(DataRoot(str(root)), "logs", "point_clouds")
    frames = points.select(pl.struct("scenario", "frame").n_unique()).collect().item()
    assert frames == sum(log.n_frames for log in logs)


def test_hive_layout_prunes_to_one_scenario_and_frame(tiny_pipeline):
    root = tiny_pipeline["root"]
    points = scan_table(DataRoot(str(root)), "logs", "point_clouds")
    one = points.filter((pl.col("hazards") == "near_collision")
                        & (pl.col("road_type") == "crossroad") & (pl.col("frame") == 5)).collect()
    assert one.height > 1000
    assert one["scenario"].n_unique() == 1
    assert set(one["frame"]) == {5}


def test_tracks_share_the_release_schema(tiny_pipeline):
    from r3_ops.core.schemas import TRACKS

    root = tiny_pipeline["root"]
    tracks = scan_table(DataRoot(str(root)), "logs", "tracks").collect()
    assert tracks.height > 0
    assert [c for c in tracks.columns if c in TRACKS.names] == TRACKS.names


def test_logs_metric_table_equals_scikit_learn_on_the_stored_scores(tiny_pipeline):
    """Every cell of the logs metric table is scikit-learn's AUROC / AUPR of the stored scores
    (abnormal frames of the category positive, expert test frames negative), for both
    protocols and every score at 1 and 5 frames; the Markdown table names every score."""
    from sklearn.metrics import average_precision_score, roc_auc_score

    from r3_ops.core.categories import CATEGORY_NAMES
    from r3_ops.learning.scores import score_columns

    root = tiny_pipeline["root"]
    table = pl.read_parquet(root / "logs/metric_table.parquet")
    scores = pl.read_parquet(root / "logs/scores.parquet")
    assert set(table["protocol"]) == {"blocked", "paper"}
    checked = 0
    for protocol in ("blocked", "paper"):
        mine = scores.filter(pl.col("protocol") == protocol)
        rows = table.filter(pl.col("protocol") == protocol)
        assert sorted(f"{s}_{n}f" for s, n in rows.select("score", "frames").iter_rows()) \
            == sorted(score_columns())
        expert = mine["is_expert"].to_numpy()
        assert rows["n_expert"].unique().to_list() == [int(expert.sum())]
        for score, frames, *_ in rows.iter_rows():
            values = mine[f"{score}_{frames}f"].to_numpy()
            for category in CATEGORY_NAMES:
                positive = mine[category].to_numpy() & ~expert
                cell = rows.filter((pl.col("score") == score) & (pl.col("frames") == frames))
                if not positive.any():
                    assert cell[f"{category}_auroc"].item() is None
                    continue
                keep = positive | expert
                assert cell[f"{category}_auroc"].item() == pytest.approx(
                    roc_auc_score(positive[keep], values[keep]), abs=1e-12)
                assert cell[f"{category}_aupr"].item() == pytest.approx(
                    average_precision_score(positive[keep], values[keep]), abs=1e-12)
                checked += 1
    assert checked >= 2 * len(score_columns()) * 4   # the tiny preset has every category
    markdown = (root / "logs/metric_table_blocked.md").read_text()
    assert all(f"{s}" in markdown for s in table["score"].unique())


def test_checks_pass_on_the_tiny_preset(tiny_pipeline):
    import dagster as dg

    instance = tiny_pipeline["instance"]
    failed = []
    for check in tiny_pipeline["defs"].asset_checks:
        for key in check.check_keys:
            if key.asset_key.path[0] != "logs":
                continue
            records = instance.event_log_storage.get_asset_check_execution_history(key, limit=50)
            for record in records:
                evaluation = record.event.dagster_event.event_specific_data if record.event \
                    and record.event.dagster_event else None
                if evaluation is not None and hasattr(evaluation, "passed") \
                        and not evaluation.passed \
                        and evaluation.severity == dg.AssetCheckSeverity.ERROR:
                    failed.append(f"{key.asset_key.to_user_string()}:{key.name}")
    assert not failed, failed


def _r3(*args: str, env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "r3_assets.runtime.cli", *args], env=env, cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_killed_materialization_leaves_no_partial_partition(tmp_path, release_archive):
    key = "urban/any/expert"
    env = {**os.environ, "R3_DATA": str(tmp_path / "data"), "R3_PRESET": "tiny",
           "DAGSTER_HOME": str(tmp_path / "home"), "R3_RELEASE": str(release_archive)}
    args = ("materialize", "--select", "raw_logs,logs/point_clouds", "--partition", key)
    data = DataRoot(str(tmp_path / "data"))
    versions = Path(data.path(".objects", data.hive_path("logs", "point_clouds", key)))
    process = _r3(*args, env=env)
    deadline = time.time() + 300
    # wait until point clouds are being written into a new version, then kill the process
    while time.time() < deadline and process.poll() is None:
        if versions.exists() and any(versions.rglob("part-0.parquet")):
            break
        time.sleep(0.05)
    assert process.poll() is None, process.stdout.read()
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert all(committed_partition(data, "logs", table, key) is None
               for table in ("point_clouds", "ego_states", "ground_truth")), \
        "a killed run left a partial partition"
    rerun = _r3(*args, env=env)
    output, _ = rerun.communicate(timeout=600)
    assert rerun.returncode == 0, output
    frames = scan_partitions(data, "logs", "point_clouds", [key]).select(
        pl.struct("scenario", "frame").n_unique()).collect().item()
    logs = [log for log in discover_logs(tmp_path / "data/raw") if log.partition_key == key]
    assert frames == sum(log.n_frames for log in logs) > 0


def _runs_since(instance, started: float) -> list:
    return [run for run in instance.get_runs() if run.run_id and
            instance.get_run_record_by_id(run.run_id).create_timestamp.timestamp() >= started]


def test_stale_rebuild_after_a_tracker_change_reruns_tracks_and_downstream_only(tiny_pipeline):
    """Materialized everything; change the tracker's gating threshold; ``--stale`` then reruns
    tracks and everything downstream of them for every partition, nothing upstream."""
    from dataclasses import replace

    from dagster import DagsterEventType

    from r3_assets.stages import stages_for
    from r3_assets.planning import stale_plan

    instance = tiny_pipeline["instance"]
    defs = tiny_pipeline["defs"]
    assert tiny_pipeline["ok"]
    assert stale_plan(defs, instance, TINY_SELECTION) == []

    settings = Settings(data_root=str(tiny_pipeline["root"]), raw_folder=None, preset="tiny",
                        seed=0, release_path="unused", training="quick")
    defaults = stages_for(settings)
    changed = build_definitions(settings, replace(defaults, tracking=replace(
        defaults.tracking, max_distance_m=defaults.tracking.max_distance_m + 0.5)))
    plan = stale_plan(changed, instance, TINY_SELECTION)
    started = time.time()
    lines: list[str] = []
    assert materialize(changed, instance, plan=plan, echo=lines.append), "\n".join(lines)

    runs = _runs_since(instance, started - 1)
    per_partition: dict[str, set[str]] = {}
    unpartitioned: set[str] = set()
    for run in runs:
        events = instance.all_logs(run.run_id, of_type=DagsterEventType.ASSET_MATERIALIZATION)
        names = {e.dagster_event.asset_key.to_user_string() for e in events}
        partition = run.tags.get("dagster/partition")
        if partition:
            per_partition.setdefault(partition, set()).update(names)
        else:
            unpartitioned |= names
    assert set(per_partition) == set(PARTITION_KEYS)
    for partition, names in per_partition.items():
        assert names == {"logs/tracks", "logs/tracking_quality", "logs/features"}, partition
    assert unpartitioned == {"logs/models", "logs/scores", "logs/metric_table",
                             "logs/perception_quality", "logs/nuisance_leakage"}
    assert stale_plan(changed, instance, TINY_SELECTION) == []



def test_nuisance_leakage_table_counts_the_fmtc_tracks(tiny_pipeline):
    """logs/nuisance_leakage: objects per frame of each class equal the FMTC tracks per frame, and
    the leakage row is NaN in tiny (one FMTC expert scenario: no grouped cross-validation)."""
    from r3_ops.learning.nuisance import LEAKAGE_ROW

    root = tiny_pipeline["root"]
    table = pl.read_parquet(root / "logs/nuisance_leakage.parquet")
    data = DataRoot(str(root))
    features = scan_table(data, "logs", "features").select(
        "scenario", "frame", "partition_key", "is_expert").collect()
    fmtc = features.filter(pl.col("partition_key").str.starts_with("fmtc/"))
    tracks = scan_table(data, "logs", "tracks").select("scenario", "frame").collect()
    for expert, column in ((True, "logs expert"), (False, "logs abnormal")):
        frames = fmtc.filter(pl.col("is_expert") == expert).select("scenario", "frame")
        objects = tracks.join(frames, on=["scenario", "frame"]).height
        got = table.filter(pl.col("statistic") == "objects per frame")[column][0]
        assert got == pytest.approx(objects / frames.height, abs=1e-3)
    leak = table.filter(pl.col("statistic") == LEAKAGE_ROW)["logs expert"][0]
    assert leak is None or leak != leak  # NaN
    assert "objects per frame" in (root / "logs/nuisance_leakage.md").read_text()


def test_models_go_stale_when_one_expert_partition_changes(tiny_pipeline):
    """The models read all 13 partitions of features (below Dagster's 100-partition limit for
    staleness), so new data in one expert partition makes them stale: here its raw logs are
    simulated again (new files, new data version) and the partition rebuilt up to features."""
    from dagster import AssetKey

    from r3_assets.planning import stale_plan

    instance = tiny_pipeline["instance"]
    defs = tiny_pipeline["defs"]
    assert stale_plan(defs, instance, "logs/models") == []
    lines: list[str] = []
    assert materialize(defs, instance, selection="*logs/features",
                       partitions=["urban/any/expert"], echo=lines.append), lines
    plan = stale_plan(defs, instance, "logs/models")
    assert [step.asset_keys for step in plan] == [(AssetKey(["logs", "models"]),)]


CHAIN_EDGES = [
    ("raw_logs", "logs/point_clouds"), ("raw_logs", "logs/ego_states"),
    ("raw_logs", "logs/ground_truth"), ("logs/point_clouds", "logs/object_lists"),
    ("logs/object_lists", "logs/tracks"), ("logs/ego_states", "logs/tracks"),
    ("logs/tracks", "logs/features"), ("logs/features", "logs/models"),
    ("logs/models", "logs/scores"), ("logs/scores", "logs/metric_table"),
    ("logs/object_lists", "logs/detection_quality"), ("logs/tracks", "logs/tracking_quality"),
    ("release/ego_states", "release/features"), ("release/tracks", "release/features"),
    ("release/features", "release/models"), ("release/models", "release/scores"),
    ("release/scores", "release/metric_table"),
]


def test_ui_draws_both_chains_and_partitions(tiny_pipeline, release_archive):
    """The Dagster webserver on loopback, against the tiny instance: GraphQL has every edge of
    both chains; headless Chromium shows the lineage and a partitioned asset's partitions."""
    import json
    import urllib.request

    from playwright.sync_api import sync_playwright

    port = free_port()
    home = tiny_pipeline["instance"].root_directory
    env = {**os.environ, "DAGSTER_HOME": home, "R3_DATA": str(tiny_pipeline["root"]),
           "R3_PRESET": "tiny", "R3_TRAINING": "quick", "R3_RELEASE": str(release_archive)}
    out = REPO / "test-output"
    out.mkdir(exist_ok=True)
    server = subprocess.Popen([str(Path(sys.executable).with_name("dagster-webserver")),
                               "-h", "127.0.0.1", "-p", str(port), "-w", "workspace.yaml"],
                              cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        query = {"query": "{ assetNodes { assetKey { path } dependencyKeys { path } "
                          "isPartitioned } }"}
        nodes = None
        deadline = time.time() + 180
        while time.time() < deadline:
            try:
                request = urllib.request.Request(f"{base}/graphql", json.dumps(query).encode(),
                                                 {"Content-Type": "application/json"})
                answer = json.loads(urllib.request.urlopen(request, timeout=10).read())
                nodes = answer["data"]["assetNodes"]
                if nodes:
                    break
            except (OSError, KeyError, TypeError):
                pass
            time.sleep(1)
        assert nodes, "the webserver did not answer in time"
        edges = {("/".join(d["path"]), "/".join(n["assetKey"]["path"]))
                 for n in nodes for d in n["dependencyKeys"]}
        missing = [edge for edge in CHAIN_EDGES if edge not in edges]
        assert not missing, missing
        partitioned = {"/".join(n["assetKey"]["path"]) for n in nodes if n["isPartitioned"]}
        assert {"raw_logs", "logs/tracks", "release/tracks"} <= partitioned

        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(
                executable_path="/usr/bin/chromium",
                args=["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                      "--disable-background-networking", "--disable-component-update",
                      "--disable-sync"])
            page = browser.new_page(viewport={"width": 1800, "height": 1100})
            chains = {"logs": ("raw_logs", "point_clouds", "ego_states", "object_lists",
                               "tracks", "features", "models", "scores", "metric_table"),
                      "release": ("ego_states", "tracks", "features", "models", "scores",
                                  "metric_table")}
            for source, names in chains.items():
                page.goto(f"{base}/assets/{source}/metric_table?view=lineage"
                          f"&lineageScope=upstream&lineageDepth=12",
                          wait_until="networkidle", timeout=120_000)
                skip = page.get_by_role("button", name="Skip")  # first-visit community dialog
                if skip.count():
                    skip.first.click()
                for name in names:
                    page.get_by_text(name, exact=True).first.wait_for(timeout=60_000)
                page.screenshot(path=str(out / f"ui_lineage_{source}.png"))

            page.goto(f"{base}/assets/logs/point_clouds?view=partitions",
                      wait_until="networkidle", timeout=120_000)
            page.get_by_text("fmtc/crossroad/near_collision").first.wait_for(timeout=60_000)
            assert "Materialized (13)" in page.inner_text("body")
            page.screenshot(path=str(out / "ui_partitions.png"))
            browser.close()
    finally:
        server.terminate()
        server.wait(timeout=30)
