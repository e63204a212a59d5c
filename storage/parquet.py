"""Parquet tables: atomic partition commits (single tables and groups of tables) and lazy reads.

One scheme for local folders and object stores (why: :mod:`storage.layout`). A partition write
puts its files under a fresh version directory
``<root>/.objects/<source>/<table>/<hive>/<version>/scenario=<scenario>/part-0.parquet`` (row
groups of whole frames for frame-batched input) and then replaces the partition's manifest
``<root>/<source>/<table>/<hive>/_manifest.json`` naming the version, its files and its row count
(local: temporary name + ``os.replace``; object store: one PUT). A run killed half way leaves the
previous manifest, so readers keep the previous good partition; the half-written version is an
orphan, swept later.

A multi-asset commits its tables together (:func:`commit_partition`): all versions are written,
each table's manifest becomes a pointer to the group manifest
``<root>/.groups/<source>/<group>/<hive>/_manifest.json`` (keeping the entry it replaces as a
fallback, used until the group manifest changes), then the one group manifest naming every
table's new version is written. Before that single write every reader sees all old tables, after
it all new ones.

Superseded versions stay readable for :data:`GRACE_S` (a reader that resolved the old manifest
finishes its scan), then the next commit of the partition deletes them; versions no manifest
names (killed writers) are deleted once idle for :data:`ORPHAN_S`. A write that would replace a
partition by an empty one or one with under :data:`SHRINK_FACTOR` of its rows is refused
(:class:`ShrinkRefused`) unless ``allow_shrink``.

Readers: :func:`committed_partition`, :func:`partition_files`, :func:`scan_partitions`,
:func:`scan_table` (a whole table with its hive columns). A partition folder with Parquet files
and no manifest (the layout before manifests) is read as it is and retired by its next commit.
"""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass

import polars as pl
import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute)
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from storage.layout import PARTITION_DIMENSIONS, DataRoot, check_part, partition_parts

GRACE_S = 3600.0
"""Seconds a superseded version stays after its replacement was committed. A reader resolves a
manifest when a step loads its input and then scans lazily while the step runs; an hour is well
above a step's run time (the slowest per-partition steps of the ``small`` preset take minutes)
and keeps at most one extra copy of a partition that is rewritten often."""

ORPHAN_S = 2 * 3600.0
"""Seconds a version directory no manifest names may sit idle (no file written in it) before it
is deleted as the leftover of a killed writer. A live writer adds a file or row group every few
seconds, so two hours of silence cannot be a live write; twice :data:`GRACE_S`."""

SHRINK_FACTOR = 0.5
"""A new partition with fewer than this fraction of the committed one's rows (or none) is
refused unless allowed (issue 17: a typo in ``R3_RAW`` replaced 2.2 M points by nothing)."""

MANIFEST = "_manifest.json"


class ShrinkRefused(ValueError):
    """A write would replace a committed partition with an empty or much smaller one."""


@dataclass(frozen=True)
class WrittenPartition:
    """What a partition write produced."""

    path: str
    rows: int
    bytes: int
    scenarios: tuple[str, ...]
    files: tuple[str, ...]


def _writer_options(schema: pa.Schema) -> dict:
    """zstd; float columns byte-stream-split without a dictionary (smaller than a dictionary
    tried first: 328 against 376 KB for a 33,000-point frame); a column whose schema field names a
    ``parquet_encoding`` in its metadata (e.g. ``DELTA_BINARY_PACKED`` for a sorted integer
    column) in that encoding; dictionaries for the rest. A new dict on every call: pyarrow's writer
    may add to the one it is given."""
    encodings = {f.name: "BYTE_STREAM_SPLIT" for f in schema if pa.types.is_floating(f.type)}
    encodings.update({f.name: f.metadata[b"parquet_encoding"].decode() for f in schema
                      if f.metadata and b"parquet_encoding" in f.metadata})
    options: dict = {"compression": "zstd", "write_statistics": True}
    if encodings:
        options["column_encoding"] = encodings
        options["use_dictionary"] = [f.name for f in schema if f.name not in encodings]
    return options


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


def _scenario_file(scenario: str, where: str) -> str:
    return f"scenario={check_part(scenario, f'{where}: scenario')}/part-0.parquet"


def _write_files(fs: pafs.FileSystem, stage: str, data, schema: pa.Schema,
                 scenarios: Iterable[str], where: str) -> tuple[dict[str, str], int]:
    """Write ``data`` into ``stage``, one file per scenario: ({scenario: file}, rows)."""
    files: dict[str, str] = {}
    rows = 0
    writer: pq.ParquetWriter | None = None
    current: str | None = None
    try:
        for batch in _as_batches(data):
            try:
                batch = batch.select(schema.names).cast(schema)
            except (KeyError, pa.ArrowInvalid, pa.ArrowNotImplementedError) as error:
                raise ValueError(f"{where}: batch does not match the table schema: "
                                 f"{error}") from error
            scenario = batch.column("scenario")[0].as_py()
            if scenario != current:
                if writer is not None:
                    writer.close()
                    writer = None
                if scenario in files:
                    raise ValueError(f"{where}: batches of scenario {scenario!r} are not "
                                     f"contiguous")
                current = scenario
                files[scenario] = _scenario_file(scenario, where)
                fs.create_dir(f"{stage}/scenario={scenario}", recursive=True)
                writer = pq.ParquetWriter(f"{stage}/{files[scenario]}", schema, filesystem=fs,
                                          **_writer_options(schema))
            writer.write_table(batch, row_group_size=max(batch.num_rows, 1))
            rows += batch.num_rows
    finally:
        if writer is not None:
            writer.close()
    for scenario in scenarios:
        if scenario not in files:
            files[scenario] = _scenario_file(scenario, where)
            fs.create_dir(f"{stage}/scenario={scenario}", recursive=True)
            pq.write_table(schema.empty_table(), f"{stage}/{files[scenario]}", filesystem=fs,
                           **_writer_options(schema))
    return files, rows


def _write_version(root: DataRoot, source: str, table: str, partition_key: str, data,
                   schema: pa.Schema) -> tuple[dict, WrittenPartition]:
    """Write a new version of a partition (not yet committed): (manifest entry, summary)."""
    fs = root.filesystem
    where = f"{source}/{table} partition {partition_key!r}"
    token = f"{int(time.time())}-{uuid.uuid4().hex[:12]}"
    stage = root.version_dir(source, table, partition_key, token)
    fs.create_dir(stage, recursive=True)
    try:
        files, rows = _write_files(fs, stage, data, schema, getattr(data, "scenarios", ()), where)
        size = sum(fs.get_file_info(f"{stage}/{f}").size for f in files.values())
    except BaseException:
        _delete_dir(fs, stage)
        raise
    entry = {"version": token, "prefix": root.relative(stage), "files": sorted(files.values()),
             "rows": rows, "bytes": size}
    return entry, WrittenPartition(
        path=root.uri_of(root.partition_dir(source, table, partition_key)), rows=rows,
        bytes=size, scenarios=tuple(sorted(files)), files=tuple(sorted(files.values())))


def write_partition(root: DataRoot, source: str, table: str, partition_key: str,
                    data: pa.Table | pl.DataFrame | Iterable[pa.Table], schema: pa.Schema,
                    scenarios: Iterable[str] = (), allow_shrink: bool = False
                    ) -> WrittenPartition:
    """Write and commit one table partition atomically.

    ``data`` is a whole table (split per scenario) or a stream of tables, each one row group
    (e.g. one frame of points), grouped by scenario. Every batch is cast to ``schema``; a batch
    that does not fit raises ``ValueError`` naming the table and partition, and nothing is
    replaced. ``scenarios`` names scenarios that must get a file even when they have no rows
    (default: ``data.scenarios`` of a :class:`TableStream`). A much smaller result raises
    :class:`ShrinkRefused` unless ``allow_shrink``.
    """
    if scenarios:
        data = TableStream(_as_batches(data), tuple(scenarios))
    entry, written = _write_version(root, source, table, partition_key, data, schema)
    directory = root.partition_dir(source, table, partition_key)
    now = time.time()
    try:
        current = _read_json(root, f"{directory}/{MANIFEST}")
        previous = _resolve(root, source, table, partition_key)
        _check_shrink(root, f"{source}/{table}", partition_key, previous, entry, allow_shrink)
        live, expired = _split_retired(current, now)
        retired = live + ([_retired(previous, now)] if previous else [])
        _write_json(root, f"{directory}/{MANIFEST}",
                    {**entry, "committed_at": now, "retired": retired})
    except BaseException:
        _delete_dir(root.filesystem, root.path(entry["prefix"]))
        raise
    _sweep(root, source, table, partition_key, now, expired)
    return written


def commit_partition(root: DataRoot, source: str, partition_key: str,
                     tables: Mapping[str, tuple[object, pa.Schema]], group: str,
                     allow_shrink: bool = False) -> dict[str, WrittenPartition]:
    """Write several tables of one partition (``{table: (data, schema)}``, written in this
    order: a later table's data may be computed while an earlier one streams) and commit them
    as one unit through the group manifest of ``group``: readers see all the old tables or all
    the new ones, and a writer killed at any point leaves all at the old version."""
    fs = root.filesystem
    group_dir = root.group_dir(source, check_part(group, "group"), partition_key)
    entries: dict[str, dict] = {}
    written: dict[str, WrittenPartition] = {}
    now = time.time()
    try:
        for table, (data, schema) in tables.items():
            entries[table], written[table] = _write_version(root, source, table, partition_key,
                                                            data, schema)
        previous_group = _read_json(root, f"{group_dir}/{MANIFEST}") or {}
        superseded = []
        for table, entry in entries.items():
            previous = _resolve(root, source, table, partition_key)
            _check_shrink(root, f"{source}/{table}", partition_key, previous, entry,
                          allow_shrink)
            superseded += [_retired(previous, now)] if previous else []
            _point_at_group(root, source, table, partition_key, group_dir, previous,
                            previous_group.get("commit"))
        live, expired = _split_retired(previous_group, now)
        _write_json(root, f"{group_dir}/{MANIFEST}", {
            "group": group, "commit": uuid.uuid4().hex, "committed_at": now,
            "tables": {**previous_group.get("tables", {}), **entries},
            "retired": live + superseded})
    except BaseException:
        for entry in entries.values():
            _delete_dir(fs, root.path(entry["prefix"]))
        raise
    for table in entries:
        _sweep(root, source, table, partition_key, now, expired)
    return written


def _point_at_group(root: DataRoot, source: str, table: str, partition_key: str,
                    group_dir: str, previous: dict | None, stale_commit: str | None) -> None:
    """Make the table's manifest point at the group manifest (unless it does already), with
    the entry readers see now as the fallback while the group manifest is still
    ``stale_commit``."""
    path = f"{root.partition_dir(source, table, partition_key)}/{MANIFEST}"
    current = _read_json(root, path)
    if current is not None and current.get("group") == root.relative(group_dir):
        return
    _write_json(root, path, {"group": root.relative(group_dir), "stale_commit": stale_commit,
                             "fallback": previous,
                             "retired": (current or {}).get("retired", [])})


def _check_shrink(root: DataRoot, table: str, partition_key: str, previous: dict | None,
                  entry: dict, allowed: bool) -> None:
    if allowed or previous is None:
        return
    old, new = _entry_rows(root, previous), entry["rows"]
    if old and (new == 0 or new < old * SHRINK_FACTOR):
        kind = "an empty" if new == 0 else f"a much smaller (under {SHRINK_FACTOR:.0%})"
        raise ShrinkRefused(
            f"{table} partition {partition_key!r}: refusing to replace the committed partition "
            f"({old} rows) with {kind} one ({new} rows); the committed data is kept. Check the "
            f"input (e.g. R3_RAW); to replace it anyway, rerun with `r3 materialize "
            f"--allow-shrink` (or R3_ALLOW_SHRINK=1)")


def _entry_rows(root: DataRoot, entry: dict) -> int:
    if entry.get("rows") is not None:
        return int(entry["rows"])
    folder = root.path(entry["prefix"])
    return sum(pq.read_metadata(f"{folder}/{name}", filesystem=root.filesystem).num_rows
               for name in entry["files"])


ENTRY_KEYS = ("version", "prefix", "files", "rows", "bytes")
"""What a manifest says about one version of a partition."""


def _retired(entry: dict, now: float) -> dict:
    """A committed entry as superseded at ``now`` (its version fields only)."""
    return {**{k: entry[k] for k in ENTRY_KEYS if k in entry}, "at": now}


def _split_retired(manifest: dict | None, now: float) -> tuple[list[dict], list[dict]]:
    """(still within the grace period, expired) retired entries of a manifest."""
    retired = (manifest or {}).get("retired", [])
    return ([r for r in retired if now - r["at"] <= GRACE_S],
            [r for r in retired if now - r["at"] > GRACE_S])


def _read_json(root: DataRoot, path: str) -> dict | None:
    try:
        with root.filesystem.open_input_stream(path) as stream:
            return json.loads(stream.read())
    except FileNotFoundError:
        return None


def _write_json(root: DataRoot, path: str, payload: dict) -> None:
    write_bytes_atomic(root, path, json.dumps(payload, sort_keys=True).encode())


def _resolve(root: DataRoot, source: str, table: str, partition_key: str) -> dict | None:
    """The committed entry (``prefix``, ``files``, ``rows``) of a partition, or None."""
    directory = root.partition_dir(source, table, partition_key)
    manifest = _read_json(root, f"{directory}/{MANIFEST}")
    if manifest is None:
        return _legacy_entry(root, directory)
    if "group" not in manifest:
        return {k: manifest[k] for k in ENTRY_KEYS if k in manifest}
    group = _read_json(root, f"{root.path(manifest['group'])}/{MANIFEST}")
    if group is None or group.get("commit") == manifest.get("stale_commit"):
        return manifest.get("fallback")
    return group["tables"].get(table, manifest.get("fallback"))


def _legacy_entry(root: DataRoot, directory: str) -> dict | None:
    """A partition folder holding its Parquet files directly (no manifest yet)."""
    fs = root.filesystem
    infos = fs.get_file_info(pafs.FileSelector(directory, recursive=True,
                                               allow_not_found=True))
    files = sorted(i.path[len(directory) + 1:] for i in infos
                   if i.type == pafs.FileType.File and i.path.endswith(".parquet"))
    return {"prefix": root.relative(directory), "files": files, "rows": None} if files else None


def _sweep(root: DataRoot, source: str, table: str, partition_key: str, now: float,
           expired: Iterable[dict] = ()) -> None:
    """Delete ``expired`` retired entries and the partition's orphaned versions (named by no
    manifest, idle for :data:`ORPHAN_S`)."""
    fs = root.filesystem
    manifest = _read_json(root, f"{root.partition_dir(source, table, partition_key)}/{MANIFEST}")
    group = _read_json(root, f"{root.path(manifest['group'])}/{MANIFEST}") \
        if manifest and "group" in manifest else None
    keep = {entry["prefix"] for entry in _referenced(manifest, now) + _referenced(group, now)}
    for entry in expired:
        if entry["prefix"] in keep:
            continue
        if entry["prefix"].startswith(".objects/"):
            _delete_dir(fs, root.path(entry["prefix"]))
        else:  # a legacy partition folder: its scenario folders, not the manifest beside them
            for name in {f.split("/", 1)[0] for f in entry["files"]}:
                _delete_dir(fs, root.path(entry["prefix"], name))
    versions = root.path(".objects", root.hive_path(source, table, partition_key))
    for info in fs.get_file_info(pafs.FileSelector(versions, allow_not_found=True)):
        if info.type == pafs.FileType.Directory and root.relative(info.path) not in keep \
                and now - _last_activity(fs, info.path) > ORPHAN_S:
            _delete_dir(fs, info.path)


def sweep_partition(root: DataRoot, source: str, table: str, partition_key: str,
                    now: float | None = None) -> None:
    """Delete what a partition no longer needs as of ``now`` (default: the current time):
    superseded versions past :data:`GRACE_S` and orphans idle for :data:`ORPHAN_S`."""
    now = time.time() if now is None else now
    manifest = _read_json(root, f"{root.partition_dir(source, table, partition_key)}/{MANIFEST}")
    group = _read_json(root, f"{root.path(manifest['group'])}/{MANIFEST}") \
        if manifest and "group" in manifest else None
    _sweep(root, source, table, partition_key, now,
           _split_retired(manifest, now)[1] + _split_retired(group, now)[1])


def sweep_root(root: DataRoot, now: float | None = None) -> int:
    """:func:`sweep_partition` for every partition that has written versions under the root
    (``.objects/<source>/<table>/<hive>``), so the leftovers of killed writers and superseded
    copies go even where a partition is never written again; the number of partitions swept.
    ``r3 materialize`` calls it on start."""
    now = time.time() if now is None else now
    fs = root.filesystem
    swept = 0

    def folders(path: str) -> list[str]:
        return [i.base_name for i in fs.get_file_info(pafs.FileSelector(path, allow_not_found=True))
                if i.type == pafs.FileType.Directory]

    objects = root.path(".objects")
    for source in folders(objects):
        for table in folders(f"{objects}/{source}"):
            levels = [([], f"{objects}/{source}/{table}")]
            for dimension in PARTITION_DIMENSIONS:  # location=.. / road_type=.. / hazards=..
                levels = [(values + [name.split("=", 1)[1]], f"{path}/{name}")
                          for values, path in levels for name in folders(path)
                          if name.startswith(f"{dimension}=")]
            for values, _ in levels:
                sweep_partition(root, source, table, "/".join(values), now)
                swept += 1
    return swept


def _referenced(manifest: dict | None, now: float) -> list[dict]:
    """Every entry a manifest keeps alive: its own, its fallback, its tables', the retired
    ones still within the grace period."""
    if manifest is None:
        return []
    entries = [manifest] if "prefix" in manifest else []
    entries += [manifest["fallback"]] if manifest.get("fallback") else []
    entries += list(manifest.get("tables", {}).values())
    return entries + _split_retired(manifest, now)[0]


def _last_activity(fs: pafs.FileSystem, directory: str) -> float:
    """When a version directory was last written to: its token's start time or the newest
    modification time of a file in it."""
    started = directory.rsplit("/", 1)[-1].split("-", 1)[0]
    latest = float(started) if started.isdigit() else 0.0
    for info in fs.get_file_info(pafs.FileSelector(directory, recursive=True,
                                                   allow_not_found=True)):
        if info.mtime is not None:
            latest = max(latest, info.mtime.timestamp())
    return latest


def _delete_dir(fs: pafs.FileSystem, path: str) -> None:
    try:
        fs.delete_dir(path)
    except FileNotFoundError:
        pass


def committed_partition(root: DataRoot, source: str, table: str,
                        partition_key: str) -> tuple[str, list[str]] | None:
    """(folder, file names relative to it) of a committed partition, or None."""
    entry = _resolve(root, source, table, partition_key)
    return None if entry is None else (root.path(entry["prefix"]), list(entry["files"]))


def committed_keys(root: DataRoot, source: str, table: str) -> list[str]:
    """The partition keys of a table that have a committed version, sorted."""
    directory = root.table_dir(source, table)
    keys = set()
    for info in root.filesystem.get_file_info(pafs.FileSelector(directory, recursive=True,
                                                                allow_not_found=True)):
        levels = info.path[len(directory) + 1:].split("/")
        hive = levels[:len(PARTITION_DIMENSIONS)]
        if len(levels) > len(PARTITION_DIMENSIONS) and (levels[-1] == MANIFEST
                                                        or levels[-1].endswith(".parquet")) \
                and [h.split("=", 1)[0] for h in hive] == list(PARTITION_DIMENSIONS):
            keys.add("/".join(h.split("=", 1)[1] for h in hive))
    return sorted(k for k in keys if _resolve(root, source, table, k) is not None)


def partition_files(root: DataRoot, source: str, table: str,
                    partition_key: str) -> list[str] | None:
    """The Parquet files of a committed partition (relative to its folder), or None when the
    partition was never written."""
    committed = committed_partition(root, source, table, partition_key)
    return None if committed is None else committed[1]


def scan_partitions(root: DataRoot, source: str, table: str, partition_keys: Iterable[str],
                    schema: pa.Schema | None = None) -> pl.LazyFrame:
    """A lazy polars scan over committed partitions with exactly ``schema``'s columns (the hive
    directory names are not added: every file holds its table's columns, scenario included),
    or, for a table without a declared schema, those of its first file. A partition never
    written raises ``FileNotFoundError`` naming it."""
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
    # the path's key=value folders (the partition's, each file's scenario=) as a hive schema:
    # a filter on the scenario then opens that scenario's file only, not every file of the
    # partitions (a partition of 180 short scenarios read scenario by scenario opened 32,000
    # files); the folder columns not in the table are dropped again
    hive = {part.split("=", 1)[0]: pl.String for uri in files for part in uri.split("/")
            if "=" in part and not part.endswith(".parquet")}
    return pl.scan_parquet(files, hive_partitioning=True, hive_schema=hive,
                           try_parse_hive_dates=False, schema=empty.schema,
                           missing_columns="insert", extra_columns="ignore",
                           storage_options=root.storage_options).select(empty.columns)


def scan_table(root: DataRoot, source: str, table: str,
               schema: pa.Schema | None = None) -> pl.LazyFrame:
    """Every committed partition of a table as one lazy scan, with the partition's
    ``location``, ``road_type`` and ``hazards`` as columns (when the files do not hold them):
    what ``pl.scan_parquet(<table folder>, hive_partitioning=True)`` gave before manifests."""
    frames = []
    for key in committed_keys(root, source, table):
        scan = scan_partitions(root, source, table, [key], schema)
        names = scan.collect_schema().names()
        frames.append(scan.with_columns(**{k: pl.lit(v) for k, v in partition_parts(key).items()
                                           if k not in names}))
    if not frames:
        raise FileNotFoundError(f"{source}/{table}: no partition has been materialized under "
                                f"{root.uri}")
    return pl.concat(frames, how="vertical")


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


def _exists(fs: pafs.FileSystem, path: str) -> bool:
    return fs.get_file_info(path).type != pafs.FileType.NotFound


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
