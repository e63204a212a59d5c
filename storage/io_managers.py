"""Dagster IO managers: tables as partitioned Parquet, models as binary artefacts.

Asset key ``[source, table]`` decides the place (:mod:`storage.layout`). A partitioned asset's
output goes to its partition folder; an unpartitioned one to ``<root>/<source>/<table>.parquet``.
Inputs load as ``polars.LazyFrame`` scans (every mapped upstream partition at once), so a stage
reads only the columns and frames it asks for.
"""

from __future__ import annotations

from collections.abc import Iterable

import dagster as dg
import polars as pl
import pyarrow as pa

from storage.layout import DataRoot
from storage.parquet import (TableStream, WrittenPartition, partition_files, read_bytes,
                             scan_partitions, write_bytes_atomic, write_partition,
                             write_table_atomic)


def _source_table(context: dg.OutputContext | dg.InputContext) -> tuple[str, str]:
    path = context.asset_key.path
    if len(path) != 2:
        raise ValueError(f"asset key {context.asset_key.to_user_string()!r}: expected "
                         f"<source>/<table>")
    return path[0], path[1]


def _schema_of(declared: pa.Schema | None, table: str, obj: object) -> pa.Schema:
    if declared is not None:
        return declared
    if isinstance(obj, pl.DataFrame):
        return obj.to_arrow().schema
    if isinstance(obj, pa.Table):
        return obj.schema
    raise ValueError(f"table {table!r} has no declared schema; a stream needs one")


def partition_metadata(written: WrittenPartition, stream: object = None) -> dict:
    """The metadata of a written partition (plus a :class:`TableStream`'s own, computed now
    that the stream has been consumed)."""
    extra = stream.metadata() if isinstance(stream, TableStream) and stream.metadata else {}
    return {**extra,
            "path": dg.MetadataValue.path(written.path),
            "rows": dg.MetadataValue.int(written.rows),
            "bytes": dg.MetadataValue.int(written.bytes),
            "files": dg.MetadataValue.int(len(written.files))}


class ParquetIOManager(dg.ConfigurableIOManager):
    """Tables (pyarrow / polars, or a stream of per-frame pyarrow tables) as Parquet.

    :meth:`table_schema` gives a table's declared schema (None: taken from the data); the
    pipeline's IO manager (:class:`r3_assets.resources.TableIOManager`) declares its tables.
    ``allow_shrink``: replace a partition even by an empty or much smaller one
    (:class:`storage.parquet.ShrinkRefused` otherwise)."""

    root: str
    allow_shrink: bool = False

    def table_schema(self, table: str) -> pa.Schema | None:
        """The declared schema of ``table`` (None here: the schema of what is written)."""
        return None

    @property
    def data_root(self) -> DataRoot:
        return DataRoot(self.root)

    def handle_output(self, context: dg.OutputContext,
                      obj: pa.Table | pl.DataFrame | Iterable[pa.Table] | None) -> None:
        if obj is None:
            return
        source, table = _source_table(context)
        root = self.data_root
        if not context.has_asset_partitions:
            frame = obj if isinstance(obj, (pa.Table, pl.DataFrame)) else pa.concat_tables(obj)
            path = root.result_path(source, f"{table}.parquet")
            write_table_atomic(root, path, frame)
            rows = frame.num_rows if isinstance(frame, pa.Table) else frame.height
            context.add_output_metadata({"path": dg.MetadataValue.path(root.uri_of(path)),
                                         "rows": dg.MetadataValue.int(rows)})
            return
        written = write_partition(root, source, table, context.asset_partition_key, obj,
                                  _schema_of(self.table_schema(table), table, obj),
                                  allow_shrink=self.allow_shrink)
        context.add_output_metadata(partition_metadata(written, obj))

    def load_input(self, context: dg.InputContext) -> pl.LazyFrame:
        source, table = _source_table(context)
        root = self.data_root
        if not context.has_asset_partitions:
            path = root.result_path(source, f"{table}.parquet")
            read_bytes(root, path)  # clear error when missing
            return pl.scan_parquet(root.uri_of(path), storage_options=root.storage_options)
        keys = list(context.asset_partition_keys)
        if context.has_partition_key:
            present = keys  # one mapped partition: it must exist
        else:
            # a fan-in (e.g. models over every partition): use the materialized partitions
            present = [k for k in keys
                       if partition_files(root, source, table, k) is not None]
            missing = sorted(set(keys) - set(present))
            if missing:
                context.log.warning(f"{source}/{table}: {len(missing)} partitions not "
                                    f"materialized, left out: {', '.join(missing)}")
            if not present:
                raise FileNotFoundError(f"{source}/{table}: no partition has been "
                                        f"materialized under {root.uri}")
        return scan_partitions(root, source, table, present, self.table_schema(table))


class ArtefactIOManager(dg.ConfigurableIOManager):
    """Binary artefacts (serialised models) at ``<root>/<source>/models/<table>.bin``."""

    root: str

    def _path(self, context: dg.OutputContext | dg.InputContext) -> tuple[DataRoot, str]:
        source, table = _source_table(context)
        root = DataRoot(self.root)
        return root, root.path(source, "models", f"{table}.bin")

    def handle_output(self, context: dg.OutputContext, obj: bytes) -> None:
        root, path = self._path(context)
        write_bytes_atomic(root, path, obj)
        context.add_output_metadata({"path": dg.MetadataValue.path(root.uri_of(path)),
                                     "bytes": dg.MetadataValue.int(len(obj))})

    def load_input(self, context: dg.InputContext) -> bytes:
        root, path = self._path(context)
        return read_bytes(root, path)
