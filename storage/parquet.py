"""Parquet tables: atomic partition writes and lazy reads.

A partition is written into ``<root>/.staging/<token>/`` first, one file per scenario (row groups
of whole frames for frame-batched input); the staged directory then replaces the old partition by
rename. A run killed half way leaves the previous good partition in place and only a stale
staging folder behind (swept on later writes). The table folders hold nothing but Parquet, so
``polars.scan_parquet(<table folder>, hive_partitioning=True)`` reads them directly.

On an object store (``s3://`` roots) nothing can be renamed atomically, so a partition is
committed differently: its files go under a fresh version prefix
``<root>/.objects/<source>/<table>/<hive>/<version>/`` and a small manifest object
``<partition folder>/_manifest.json`` naming the version and its files is written last (one PUT,
atomic). Readers follow the manifest; a writer killed before it leaves only unreferenced
objects, and the previous version's objects are deleted after the new manifest is in place.
"""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import polars as pl
import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute)
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from storage.layout import DataRoot

STALE_STAGING_S = 6 * 3600.0


@dataclass(frozen=True)
class WrittenPartition:
    """What a partition write produced."""

    path: str
    rows: int
    bytes: int
    scenarios: tuple[str, ...]
    files: tuple[str, ...]


def _writer_options(schema: pa.Schema) -> dict:
    floats = [f.name for f in schema if pa.types.is_floating(f.type)]
    return {"compression": "zstd", "use_byte_stream_split": floats or False,
            "write_statistics": True}


def _split_scenarios(table: pa.Table) -> Iterator[pa.Table]:
    """One table per scenario, in order of first appearance."""
    scenarios = table.column("scenario")
    if pa.compute.count_distinct(scenarios).as_py() <= 1:
        yield table
        return
    for name in dict.fromkeys(scenarios.to_pylist()):
        yield table.filter(pa.compute.equal(scenarios, name))


def _as_batches(data: pa.Table | pl.DataFrame | Iterable[pa.Table]) -> Iterator[pa.Table]:
    items = [data] if isinstance(data, (pa.Table, pl.DataFrame)) else data
    for item in items:
        table = item.to_arrow() if isinstance(item, pl.DataFrame) else item
        if table.num_rows:
            yield from _split_scenarios(table)


def write_partition(root: DataRoot, source: str, table: str, partition_key: str,
                    data: pa.Table | pl.DataFrame | Iterable[pa.Table], schema: pa.Schema,
                    scenarios: Iterable[str] = ()) -> WrittenPartition:
    """Write one table partition atomically.

    ``data`` is a whole table (split per scenario) or a stream of tables, each one row group
    (e.g. one frame of points), grouped by scenario. Every batch is cast to ``schema``; a batch
    that does not fit raises ``ValueError`` naming the table and partition, and nothing is
    replaced. ``scenarios`` names scenarios that must get a file even when they have no rows.
    """
    fs = root.filesystem
    token = f"{int(time.time())}-{uuid.uuid4().hex[:12]}"
    if root.is_local:
        _sweep_staging(root)
        stage = root.staging_dir(token)
    else:
        stage = _version_dir(root, source, table, partition_key, token)
    fs.create_dir(stage, recursive=True)
    files: dict[str, str] = {}
    rows = 0
    writer: pq.ParquetWriter | None = None
    current: str | None = None
    options = _writer_options(schema)
    try:
        for batch in _as_batches(data):
            if batch.num_rows == 0:
                continue
            try:
                batch = batch.select(schema.names).cast(schema)
            except (KeyError, pa.ArrowInvalid, pa.ArrowNotImplementedError) as error:
                raise ValueError(f"{source}/{table} partition {partition_key!r}: batch does not "
                                 f"match the table schema: {error}") from error
            scenario = batch.column("scenario")[0].as_py()
            if scenario != current:
                if writer is not None:
                    writer.close()
                if scenario in files:
                    raise ValueError(f"{source}/{table} partition {partition_key!r}: batches of "
                                     f"scenario {scenario!r} are not contiguous")
                current = scenario
                files[scenario] = f"scenario={scenario}/part-0.parquet"
                fs.create_dir(f"{stage}/scenario={scenario}", recursive=True)
                writer = pq.ParquetWriter(f"{stage}/{files[scenario]}", schema, filesystem=fs,
                                          **options)
            writer.write_table(batch, row_group_size=max(batch.num_rows, 1))
            rows += batch.num_rows
        if writer is not None:
            writer.close()
            writer = None
        for scenario in scenarios:
            if scenario not in files:
                files[scenario] = f"scenario={scenario}/part-0.parquet"
                fs.create_dir(f"{stage}/scenario={scenario}", recursive=True)
                pq.write_table(schema.empty_table(), f"{stage}/{files[scenario]}",
                               filesystem=fs, **options)
        size = sum(fs.get_file_info(f"{stage}/{f}").size for f in files.values())
        target = root.partition_dir(source, table, partition_key)
        if root.is_local:
            _replace_dir(fs, stage, target, root.staging_dir(f"{token}-old"))
        else:
            _commit_manifest(root, target, token, sorted(files.values()))
    except BaseException:
        if writer is not None:
            writer.close()
        fs.delete_dir(stage) if _exists(fs, stage) else None
        raise
    return WrittenPartition(path=root.uri_of(target), rows=rows, bytes=size,
                            scenarios=tuple(sorted(files)), files=tuple(sorted(files.values())))


MANIFEST = "_manifest.json"


def _version_dir(root: DataRoot, source: str, table: str, partition_key: str,
                 token: str) -> str:
    """Object stores: the prefix holding one written version of a partition."""
    hive = root.partition_dir(source, table, partition_key)[len(root.base.rstrip("/")) + 1:]
    return root.path(".objects", hive, token)


def _read_manifest(root: DataRoot, directory: str) -> dict | None:
    fs = root.filesystem
    path = f"{directory}/{MANIFEST}"
    if not _exists(fs, path):
        return None
    with fs.open_input_stream(path) as stream:
        return json.loads(stream.read())


def _commit_manifest(root: DataRoot, target: str, token: str, files: list[str]) -> None:
    """Point the partition at version ``token`` (one object write), then drop the old one."""
    fs = root.filesystem
    previous = _read_manifest(root, target)
    base = root.base.rstrip("/")
    version = f"{base}/.objects/{target[len(base) + 1:]}/{token}"
    manifest = {"version": token, "prefix": version[len(base) + 1:], "files": files}
    with fs.open_output_stream(f"{target}/{MANIFEST}") as out:
        out.write(json.dumps(manifest).encode())
    if previous is not None and previous["version"] != token:
        old = root.path(previous["prefix"])
        if _exists(fs, old):
            fs.delete_dir(old)


def committed_partition(root: DataRoot, source: str, table: str,
               partition_key: str) -> tuple[str, list[str]] | None:
    """(folder, file names relative to it) of a committed partition, or None."""
    fs = root.filesystem
    directory = root.partition_dir(source, table, partition_key)
    if not root.is_local:
        manifest = _read_manifest(root, directory)
        if manifest is None:
            return None
        return root.path(manifest["prefix"]), list(manifest["files"])
    if not _exists(fs, directory):
        return None
    infos = fs.get_file_info(pafs.FileSelector(directory, recursive=True))
    return directory, sorted(i.path[len(directory) + 1:] for i in infos
                             if i.type == pafs.FileType.File and i.path.endswith(".parquet"))


def _exists(fs: pafs.FileSystem, path: str) -> bool:
    return fs.get_file_info(path).type != pafs.FileType.NotFound


def _replace_dir(fs: pafs.FileSystem, stage: str, target: str, trash: str) -> None:
    parent = target.rsplit("/", 1)[0]
    fs.create_dir(parent, recursive=True)
    if _exists(fs, target):
        fs.move(target, trash)
        fs.move(stage, target)
        fs.delete_dir(trash)
    else:
        fs.move(stage, target)


def _sweep_staging(root: DataRoot) -> None:
    """Remove staging folders of writes that died more than a few hours ago."""
    fs = root.filesystem
    base = root.path(".staging")
    if not _exists(fs, base):
        return
    now = time.time()
    for info in fs.get_file_info(pafs.FileSelector(base)):
        started = info.base_name.split("-", 1)[0]
        if started.isdigit() and now - int(started) > STALE_STAGING_S:
            fs.delete_dir(info.path)


def partition_files(root: DataRoot, source: str, table: str,
                    partition_key: str) -> list[str] | None:
    """The Parquet files of a committed partition (relative to its folder), or None when the
    partition was never written."""
    committed = committed_partition(root, source, table, partition_key)
    return None if committed is None else committed[1]


def scan_partitions(root: DataRoot, source: str, table: str, partition_keys: Iterable[str],
                    schema: pa.Schema | None = None) -> pl.LazyFrame:
    """A lazy polars scan over committed partitions with exactly ``schema``'s columns (the hive
    directory names are not added: every file holds its table's columns, scenario included), or, for a table without a declared schema, those
    of its first file. A partition never written raises ``FileNotFoundError`` naming it."""
    files: list[str] = []
    for key in partition_keys:
        committed = committed_partition(root, source, table, key)
        if committed is None:
            raise FileNotFoundError(f"{source}/{table} partition {key!r} has not been "
                                    f"materialized under {root.uri}")
        directory, names = committed
        files += [root.uri_of(f"{directory}/{name}") for name in names]
    if schema is None:
        schema = pa.schema([]) if not files else pl.scan_parquet(
            files[0], storage_options=root.storage_options).collect_schema().to_arrow()
    empty = pl.from_arrow(schema.empty_table())
    if not files:
        return empty.lazy()
    return pl.scan_parquet(files, hive_partitioning=False, schema=empty.schema,
                           missing_columns="insert", extra_columns="ignore",
                           storage_options=root.storage_options)


def write_bytes_atomic(root: DataRoot, path: str, payload: bytes) -> None:
    """Write a whole file under a temporary name, then rename it into place (an object store
    writes the object in one go instead: it becomes visible only when complete)."""
    fs = root.filesystem
    if not root.is_local:
        with fs.open_output_stream(path) as out:
            out.write(payload)
        return
    parent = path.rsplit("/", 1)[0]
    fs.create_dir(parent, recursive=True)
    temporary = f"{path}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        with fs.open_output_stream(temporary) as out:
            out.write(payload)
        fs.move(temporary, path)
    except BaseException:
        if _exists(fs, temporary):
            fs.delete_file(temporary)
        raise


def read_bytes(root: DataRoot, path: str) -> bytes:
    """A whole file's bytes (``FileNotFoundError`` naming the path when absent)."""
    fs = root.filesystem
    if not _exists(fs, path):
        raise FileNotFoundError(f"{root.uri_of(path)} does not exist")
    with fs.open_input_stream(path) as stream:
        return stream.read()


def write_table_atomic(root: DataRoot, path: str, table: pa.Table | pl.DataFrame) -> None:
    """One unpartitioned Parquet file, atomically."""
    if isinstance(table, pl.DataFrame):
        table = table.to_arrow()
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, **_writer_options(table.schema))
    write_bytes_atomic(root, path, sink.getvalue().to_pybytes())


@dataclass
class TableStream:
    """A stream of per-frame tables for :func:`write_partition`, with metadata computed once the
    stream has been consumed (counts that are only known at the end)."""

    batches: Iterable[pa.Table]
    scenarios: tuple[str, ...] = ()
    metadata: "Callable[[], dict] | None" = None

    def __iter__(self) -> Iterator[pa.Table]:
        return iter(self.batches)
