"""Storage (REFERENCE §10, issue 17): safe paths, commits atomic for readers, multi-table
commits as one unit, no silent shrink, sweeping of superseded and orphaned versions."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pytest

from storage import parquet
from storage.layout import DataRoot, UnsafePathError
from storage.log_folder import partition_folder, replace_partition_logs, sweep_staging
from support.tables import KEY, SCHEMA, small_table

REPO = Path(__file__).resolve().parents[1]
OTHER = "fmtc/straight/near_collision"
TRAVERSALS = ["../../../../../../outside/x", "a/../../b", "..", ".", "a/b", "a\\b", "a\x00b",
              ".hidden", "",
              # another partition's folder, relative to a scenario folder of this one
              "../../hazards=near_collision/scenario=victim"]


def _files_under(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture()
def root(tmp_path) -> DataRoot:
    (tmp_path / "data").mkdir()
    return DataRoot(str(tmp_path / "data"))


@pytest.mark.parametrize("name", TRAVERSALS)
def test_unsafe_scenario_names_are_refused_and_nothing_is_written(root, tmp_path, name):
    parquet.write_partition(root, "logs", "point_clouds", OTHER, small_table("victim", 5), SCHEMA)
    before = _files_under(tmp_path)
    with pytest.raises(UnsafePathError, match="scenario"):
        parquet.write_partition(root, "logs", "point_clouds", KEY, small_table(name, 3), SCHEMA)
    assert _files_under(tmp_path) == before  # nothing outside, nothing in the other partition
    assert not (tmp_path / "outside").exists()
    assert parquet.committed_partition(root, "logs", "point_clouds", KEY) is None
    assert parquet.scan_partitions(root, "logs", "point_clouds", [OTHER]).collect()[
        "scenario"].to_list() == ["victim"] * 5


@pytest.mark.parametrize("name", TRAVERSALS)
def test_unsafe_partition_keys_tables_and_groups_are_refused(root, tmp_path, name):
    with pytest.raises(ValueError):
        parquet.write_partition(root, "logs", "t", f"fmtc/straight/{name}", small_table("a", 1),
                                SCHEMA)
    with pytest.raises(UnsafePathError):
        parquet.write_partition(root, "logs", name, KEY, small_table("a", 1), SCHEMA)
    with pytest.raises(UnsafePathError):
        parquet.commit_partition(root, "logs", KEY, {"t": (small_table("a", 1), SCHEMA)}, group=name)
    assert _files_under(tmp_path) == {}
    with pytest.raises(ValueError):
        replace_partition_logs(tmp_path / "raw", f"fmtc/{name}/expert", lambda staging: None)
    assert not (tmp_path / "outside").exists()


def test_a_symlink_out_of_a_local_root_is_refused(root, tmp_path):
    (tmp_path / "elsewhere").mkdir()
    (Path(root.base) / "logs").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(UnsafePathError, match="outside the data root"):
        parquet.write_partition(root, "logs", "t", KEY, small_table("a", 2), SCHEMA)
    assert list((tmp_path / "elsewhere").iterdir()) == []


def _rewrite(root_uri: str, value: float, times: int) -> None:
    root = DataRoot(root_uri)
    for _ in range(times):
        parquet.write_partition(root, "logs", "t", KEY, small_table("a", 50, value), SCHEMA)


def test_a_reader_never_misses_a_partition_being_rewritten(root):
    parquet.write_partition(root, "logs", "t", KEY, small_table("a", 50, 0.0), SCHEMA)
    stop = threading.Event()
    writes = []

    def writer():
        while not stop.is_set():
            value = 1000.0 * (len(writes) % 2)
            parquet.write_partition(root, "logs", "t", KEY, small_table("a", 50, value), SCHEMA)
            writes.append(value)
            time.sleep(0.005)  # let the reader's scans interleave with the commits

    thread = threading.Thread(target=writer)
    thread.start()
    seen = set()
    try:
        for scan in range(1000):
            frame = parquet.scan_partitions(root, "logs", "t", [KEY], SCHEMA).collect()
            assert frame.height == 50  # never missing, never half written
            seen.add(frame["x"][0])
            if scan % 20 == 0:
                assert parquet.scan_table(root, "logs", "t").collect().height == 50
    finally:
        stop.set()
        thread.join()
    assert len(writes) > 20 and seen <= {0.0, 1000.0} and len(seen) == 2


def test_two_concurrent_writers_both_succeed_and_one_wins(root):
    context = multiprocessing.get_context("spawn")
    writers = [context.Process(target=_rewrite, args=(root.uri, value, 15))
               for value in (1.0, 2.0)]
    for process in writers:
        process.start()
    for process in writers:
        process.join(timeout=120)
    assert [p.exitcode for p in writers] == [0, 0]
    frame = parquet.scan_partitions(root, "logs", "t", [KEY], SCHEMA).collect()
    assert frame.equals(pl.from_arrow(small_table("a", 50, 1.0))) or \
        frame.equals(pl.from_arrow(small_table("a", 50, 2.0)))


KILLED_WRITER = """
import sys, time
from pathlib import Path
import pyarrow as pa
from storage import parquet
from storage.layout import DataRoot
from support.tables import KEY, SCHEMA, small_table

root, sentinel, stage = DataRoot(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]

def hang():
    sentinel.write_text("stuck")
    time.sleep(600)

def points():
    yield small_table("a", 40, 7.0)  # one frame written into the new version ...
    if stage == "stream":
        hang()  # ... and killed while streaming

if stage == "manifest":  # killed after the table pointers, before the group manifest
    write = parquet._write_json
    parquet._write_json = lambda r, path, payload: hang() if "/.groups/" in path \\
        else write(r, path, payload)
parquet.commit_partition(root, "logs", KEY, {"point_clouds": (points(), SCHEMA),
                                            "ego_states": (small_table("a", 40, 7.0), SCHEMA)},
                         group="ingest")
"""


@pytest.mark.parametrize("stage,grouped_before", [("stream", True), ("stream", False),
                                                  ("manifest", False), ("manifest", True)])
def test_a_writer_killed_mid_commit_leaves_every_table_at_the_old_version(root, tmp_path, stage,
                                                                         grouped_before):
    old = {"point_clouds": small_table("a", 30, 1.0), "ego_states": small_table("a", 20, 1.0)}
    if grouped_before:
        parquet.commit_partition(root, "logs", KEY, {t: (d, SCHEMA) for t, d in old.items()},
                                 group="ingest")
    else:
        for table, data in old.items():
            parquet.write_partition(root, "logs", table, KEY, data, SCHEMA)
    committed = {t: parquet.committed_partition(root, "logs", t, KEY) for t in old}
    sentinel = tmp_path / "sentinel"
    child = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, root.uri, str(sentinel),
                              stage], cwd=REPO,
                             env={**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")])})
    deadline = time.time() + 60
    while not sentinel.exists() and time.time() < deadline and child.poll() is None:
        time.sleep(0.02)
    assert sentinel.exists(), "the writer did not reach the point to kill it"
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    for table, data in old.items():
        assert parquet.committed_partition(root, "logs", table, KEY) == committed[table]
        assert parquet.scan_partitions(root, "logs", table, [KEY], SCHEMA).collect().equals(
            pl.from_arrow(data)), table
    # a rerun commits both
    parquet.commit_partition(root, "logs", KEY, {t: (small_table("a", 40, 9.0), SCHEMA) for t in old},
                             group="ingest")
    for table in old:
        assert parquet.scan_partitions(root, "logs", table, [KEY], SCHEMA).collect()[
            "x"].to_list() == [9.0 + i for i in range(40)]


def test_a_shrinking_write_is_refused_unless_allowed(root):
    parquet.write_partition(root, "logs", "t", KEY, small_table("a", 100), SCHEMA)
    committed = parquet.committed_partition(root, "logs", "t", KEY)
    for rows in (0, 49):
        with pytest.raises(parquet.ShrinkRefused,
                           match=rf"logs/t partition '{KEY}'.*\(100 rows\).*\({rows} rows\)"
                                 r".*--allow-shrink"):
            parquet.write_partition(root, "logs", "t", KEY, small_table("a", rows), SCHEMA,
                                    scenarios=["a"])
        with pytest.raises(parquet.ShrinkRefused, match="logs/t partition"):
            parquet.commit_partition(root, "logs", KEY, {"t": (small_table("a", rows), SCHEMA)},
                                     group="g")
        assert parquet.committed_partition(root, "logs", "t", KEY) == committed
    parquet.write_partition(root, "logs", "t", KEY, small_table("a", 50), SCHEMA)  # half: fine
    written = parquet.write_partition(root, "logs", "t", KEY, small_table("a", 0), SCHEMA,
                                      scenarios=["a"], allow_shrink=True)
    assert written.rows == 0 and written.scenarios == ("a",)
    assert parquet.scan_partitions(root, "logs", "t", [KEY], SCHEMA).collect().height == 0
    # the refused attempts left no version behind
    versions = Path(root.path(".objects", root.hive_path("logs", "t", KEY)))
    assert len(list(versions.iterdir())) == 3


def test_allow_shrink_comes_from_the_environment_and_reaches_the_writers(monkeypatch):
    from r3_assets.definitions import build_resources
    from r3_assets.settings import load_settings

    monkeypatch.delenv("R3_ALLOW_SHRINK", raising=False)
    assert not load_settings().allow_shrink
    monkeypatch.setenv("R3_ALLOW_SHRINK", "1")
    settings = load_settings()
    resources = build_resources(settings)
    assert settings.allow_shrink and resources["io_manager"].allow_shrink \
        and resources["dataset"].allow_shrink


def _age(folder: Path, seconds: float) -> None:
    then = time.time() - seconds
    for path in [folder, *folder.rglob("*")]:
        os.utime(path, (then, then))


def test_superseded_versions_wait_a_grace_period_and_orphans_are_swept(root):
    parquet.write_partition(root, "logs", "t", KEY, small_table("a", 10, 1.0), SCHEMA)
    first, _ = parquet.committed_partition(root, "logs", "t", KEY)
    versions = Path(first).parent
    old_token, new_token = int(time.time() - 3 * parquet.ORPHAN_S), int(time.time())
    killed, live = versions / f"{old_token}-deadbeef0000", versions / f"{new_token}-cafe00000000"
    for orphan in (killed, live):
        (orphan / "scenario=a").mkdir(parents=True)
        (orphan / "scenario=a/part-0.parquet").write_bytes(b"partial")
    _age(killed, 3 * parquet.ORPHAN_S)
    parquet.write_partition(root, "logs", "t", KEY, small_table("a", 10, 2.0), SCHEMA)
    second, _ = parquet.committed_partition(root, "logs", "t", KEY)
    assert not killed.exists() and live.exists()  # a live writer's version is not touched
    assert Path(first).exists()  # a reader that resolved the first version can finish
    assert pl.read_parquet(f"{first}/scenario=a/part-0.parquet")["x"][0] == 1.0
    parquet.sweep_partition(root, "logs", "t", KEY, now=time.time() + parquet.GRACE_S + 1)
    assert not Path(first).exists() and Path(second).exists() and live.exists()
    parquet.sweep_partition(root, "logs", "t", KEY, now=time.time() + parquet.ORPHAN_S + 1)
    assert sorted(versions.iterdir()) == [Path(second)]
    assert parquet.scan_partitions(root, "logs", "t", [KEY], SCHEMA).collect()["x"][0] == 2.0


def test_sweeping_the_root_clears_partitions_that_are_never_written_again(root):
    """A killed writer's version and a superseded copy of a partition nobody rewrites go at the
    next r3 materialize (sweep_root), not only at that partition's next commit."""
    other = "urban/any/expert"
    for key in (KEY, other):
        parquet.write_partition(root, "logs", "t", key, small_table("a", 10, 1.0), SCHEMA)
    first, _ = parquet.committed_partition(root, "logs", "t", KEY)
    parquet.write_partition(root, "logs", "t", KEY, small_table("a", 10, 2.0), SCHEMA)
    second, _ = parquet.committed_partition(root, "logs", "t", KEY)
    kept, _ = parquet.committed_partition(root, "logs", "t", other)
    killed = Path(kept).parent / f"{int(time.time() - 3 * parquet.ORPHAN_S)}-deadbeef0000"
    (killed / "scenario=a").mkdir(parents=True)
    (killed / "scenario=a/part-0.parquet").write_bytes(b"partial")
    _age(killed, 3 * parquet.ORPHAN_S)
    assert parquet.sweep_root(root) == 2
    assert not killed.exists() and Path(first).exists()  # within its grace period
    assert parquet.sweep_root(root, now=time.time() + parquet.GRACE_S + 1) == 2
    assert not Path(first).exists() and Path(second).exists() and Path(kept).exists()
    assert [parquet.scan_partitions(root, "logs", "t", [k], SCHEMA).collect()["x"][0]
            for k in (KEY, other)] == [2.0, 1.0]


def test_group_commits_retire_the_tables_previous_versions(root):
    for value in (1.0, 2.0, 3.0):
        parquet.commit_partition(root, "logs", KEY, {"p": (small_table("a", 10, value), SCHEMA),
                                                     "e": (small_table("a", 5, value), SCHEMA)},
                                 group="ingest")
    parquet.sweep_partition(root, "logs", "p", KEY, now=time.time() + parquet.GRACE_S + 1)
    parquet.sweep_partition(root, "logs", "e", KEY, now=time.time() + parquet.GRACE_S + 1)
    for table, rows in (("p", 10), ("e", 5)):
        folder, _ = parquet.committed_partition(root, "logs", table, KEY)
        assert sorted(Path(folder).parent.iterdir()) == [Path(folder)]
        frame = parquet.scan_partitions(root, "logs", table, [KEY], SCHEMA).collect()
        assert frame.height == rows and frame["x"][0] == 3.0


def test_content_is_bit_identical_across_versions_and_legacy_folders_stay_readable(root):
    data = pa.concat_tables([small_table("a", 30, 1.0), small_table("b", 20, 2.0)])
    parquet.write_partition(root, "logs", "t", OTHER, data, SCHEMA)
    first = parquet.committed_partition(root, "logs", "t", OTHER)
    parquet.write_partition(root, "logs", "t", OTHER, data, SCHEMA)
    second = parquet.committed_partition(root, "logs", "t", OTHER)
    assert first[0] != second[0] and first[1] == second[1]
    assert _files_under(Path(first[0])) == _files_under(Path(second[0]))
    # a partition in the layout before manifests (files in the partition folder)
    legacy = Path(root.partition_dir("logs", "t", KEY))
    for name in first[1]:
        (legacy / name).parent.mkdir(parents=True, exist_ok=True)
        (legacy / name).write_bytes((Path(first[0]) / name).read_bytes())
    assert parquet.committed_keys(root, "logs", "t") == [KEY, OTHER]
    assert parquet.scan_partitions(root, "logs", "t", [KEY], SCHEMA).collect().equals(
        pl.from_arrow(data))
    table = parquet.scan_table(root, "logs", "t").collect()
    assert table.group_by("hazards").len().sort("hazards").rows() == [("expert", 50),
                                                                       ("near_collision", 50)]
    parquet.write_partition(root, "logs", "t", KEY, small_table("a", 40), SCHEMA)
    parquet.sweep_partition(root, "logs", "t", KEY, now=time.time() + parquet.GRACE_S + 1)
    assert [p.name for p in legacy.iterdir()] == [parquet.MANIFEST]


def _write_logs(key: str, tag: str):
    def write(staging_root: Path) -> None:
        folder = partition_folder(staging_root, key)
        folder.mkdir(parents=True)
        for number in range(3):
            (folder / f"scenario_{number}.mcap").write_text(tag)
    return write


def test_raw_partition_logs_are_swapped_without_a_gap(tmp_path):
    raw = tmp_path / "data" / "raw"
    replace_partition_logs(raw, KEY, _write_logs(KEY, "v0"))
    stop = threading.Event()
    count = []

    def writer():
        while not stop.is_set():
            replace_partition_logs(raw, KEY, _write_logs(KEY, f"v{len(count) % 2}"))
            count.append(1)

    thread = threading.Thread(target=writer)
    thread.start()
    try:
        for _ in range(1000):
            names = sorted(p.name for p in partition_folder(raw, KEY).iterdir())
            assert names == [f"scenario_{n}.mcap" for n in range(3)]
    finally:
        stop.set()
        thread.join()
    assert len(count) >= 5  # the folder was swapped while it was listed
    staging = tmp_path / "data" / ".staging"
    retired = sorted(p.name.split("-")[0] for p in staging.iterdir())
    assert set(retired) == {"retired"}  # only the replaced logs, kept for the grace period
    assert len(sweep_staging(staging, now=time.time() + parquet.GRACE_S + 1)) == len(retired)


def test_concurrent_raw_writers_of_one_partition_both_succeed_and_one_wins(tmp_path):
    """Two writers replacing one partition's logs at once (threads: the swap is a rename, the
    same in one process or two) never fail on each other's folders; the partition ends as
    one writer's complete set."""
    raw = tmp_path / "data" / "raw"
    replace_partition_logs(raw, KEY, _write_logs(KEY, "v0"))
    errors: list[BaseException] = []

    def writer(tag: str) -> None:
        try:
            for _ in range(30):
                replace_partition_logs(raw, KEY, _write_logs(KEY, tag))
        except BaseException as error:  # noqa: BLE001 - reported below
            errors.append(error)

    threads = [threading.Thread(target=writer, args=(tag,)) for tag in ("a", "b")]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    contents = {p.read_text() for p in partition_folder(raw, KEY).iterdir()}
    assert contents in ({"a"}, {"b"})
    assert len(list(partition_folder(raw, KEY).iterdir())) == 3


def test_staging_of_killed_raw_writers_is_swept(tmp_path):
    staging = tmp_path / ".staging"
    killed = staging / f"raw-{int(time.time() - 3 * parquet.ORPHAN_S)}-0123456789ab"
    older_format = staging / f"{int(time.time() - 3 * parquet.ORPHAN_S)}-0123456789ab-old"
    live = staging / f"raw-{int(time.time())}-0123456789ab"
    for folder in (killed, older_format, live):
        (folder / "x").mkdir(parents=True)
        (folder / "x/log.mcap").write_text("partial")
    _age(killed, 3 * parquet.ORPHAN_S)
    _age(older_format, 3 * parquet.ORPHAN_S)
    raw = tmp_path / "raw"
    replace_partition_logs(raw, KEY, _write_logs(KEY, "v0"))
    assert sorted(staging.iterdir()) == [live]
    assert (partition_folder(raw, KEY) / "scenario_0.mcap").read_text() == "v0"


def test_a_column_declaring_a_parquet_encoding_is_written_with_it_and_reads_back(root):
    """POINT_CLOUDS' capture times (us, rising in firing order) are delta-encoded: about 6 KB
    per 33,000-point frame instead of about 66 KB as byte-stream-split float32 seconds; the
    floats byte-stream-split, in every scenario's file (pyarrow's writer once changed the options
    it was given, and the second file failed)."""
    import pyarrow.parquet as pq

    from r3_ops.core.schemas import POINT_CLOUDS

    n = 5_000
    rng = np.random.default_rng(0)
    data = pa.table({"scenario": ["expert_scenario_001"] * (n // 2) + ["expert_scenario_002"] * (n - n // 2),
                     "frame": np.ones(n, np.int32),
                     "sensor": np.zeros(n, np.uint8),
                     **{c: rng.normal(0, 10, n).astype(np.float32) for c in ("x", "y", "z")},
                     "intensity": rng.integers(0, 255, n).astype(np.float32),
                     "ring": np.tile(np.arange(16, dtype=np.uint16), n // 16 + 1)[:n],
                     "capture_dt_us": np.sort(rng.integers(0, 100_000, n)).astype(np.int32)},
                    schema=POINT_CLOUDS)
    written = parquet.write_partition(root, "logs", "point_clouds", KEY, data, POINT_CLOUDS)
    folder, files = parquet.committed_partition(root, "logs", "point_clouds", KEY)
    assert len(files) == 2
    for name in files:
        group = pq.ParquetFile(f"{folder}/{name}").metadata.row_group(0)
        column = group.column(POINT_CLOUDS.get_field_index("capture_dt_us"))
        assert "DELTA_BINARY_PACKED" in column.encodings
        assert column.total_compressed_size < n  # under 2 bytes a point
        assert "BYTE_STREAM_SPLIT" in group.column(POINT_CLOUDS.get_field_index("x")).encodings
    back = parquet.scan_partitions(root, "logs", "point_clouds", [KEY], POINT_CLOUDS).collect()
    assert back.equals(pl.from_arrow(data)) and written.rows == n
