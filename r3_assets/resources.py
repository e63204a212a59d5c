"""Resources: where raw logs, the release and the data root are (chosen by configuration)."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import TYPE_CHECKING

import dagster as dg
import pyarrow as pa

from r3_ops.config.perception import PROJECT_RIG_FILE
from r3_ops.core.schemas import TABLE_SCHEMAS
from storage.io_managers import ParquetIOManager
from storage.layout import DataRoot
from storage.io_managers import partition_metadata
from storage.parquet import TableStream, commit_partition, write_bytes_atomic
from r3_ops.sources.catalogue import LogFile, LogScan, scan_logs

if TYPE_CHECKING:
    from r3_ops.sources import release


class TableIOManager(ParquetIOManager):
    """The pipeline's tables as partitioned Parquet, each with its schema from
    :data:`r3_ops.core.schemas.TABLE_SCHEMAS`."""

    def table_schema(self, table: str) -> pa.Schema | None:
        return TABLE_SCHEMAS.get(table)


class RawLogs(dg.ConfigurableResource):
    """The raw MCAP folder. ``simulate=True``: ``raw_logs`` writes simulated logs into it;
    ``False``: it is a user's own folder, only observed."""

    folder: str
    simulate: bool = True
    preset: str = "small"
    seed: int = 0
    rig_file: str = str(PROJECT_RIG_FILE)
    """The car that recorded the logs: sensor model per ``/tf_static`` frame and body box
    (``R3_RIG``; default the project's car, which the simulator drives)."""

    def scan(self) -> LogScan:
        """The folder's good, quarantined and still-being-written logs. A simulated folder may
        not exist yet (no logs); a user's folder that does not exist is an error naming R3_RAW
        (a typo must not read as "no logs" and empty the partitions built from it)."""
        if not self.simulate and not Path(self.folder).is_dir():
            raise FileNotFoundError(f"R3_RAW={self.folder}: no such folder (the MCAP logs are "
                                    f"read from it; check the path)")
        return scan_logs(self.folder)

    def logs_for(self, partition_key: str) -> list[LogFile]:
        """The good logs of one partition (by their ``r3.scenario`` metadata); quarantined and
        half-written files are skipped (:meth:`scan` lists them)."""
        return [log for log in self.scan().logs if log.partition_key == partition_key]


class ReleaseSource(dg.ConfigurableResource):
    """The R3 light release: its ``dataset/`` folder (or parent) or the ``.tar.gz``."""

    path: str

    def open(self, config: "release.ReleaseConfig | None" = None) -> "release.Release":
        """The opened release, shared by every step of this process (the archive is parsed
        once; a changed file is opened again)."""
        stat = Path(self.path).stat() if Path(self.path).exists() else None
        return _open_release(str(Path(self.path).resolve()), stat.st_mtime_ns if stat else 0,
                             config)


@functools.lru_cache(maxsize=1)
def _open_release(path: str, mtime_ns: int, config) -> "release.Release":
    from r3_ops.sources import release as release_stage

    return release_stage.open_release(path, config or release_stage.ReleaseConfig())


class Dataset(dg.ConfigurableResource):
    """The data root, for results that are files rather than tables (CSV, Markdown, PNG), and
    for multi-assets that commit several tables of a partition as one unit."""

    root: str
    allow_shrink: bool = False

    @property
    def data_root(self) -> DataRoot:
        return DataRoot(self.root)

    def write_result(self, source: str, name: str, payload: bytes | str) -> str:
        """Write ``<root>/<source>/<name>`` atomically; returns its URI."""
        root = self.data_root
        path = root.result_path(source, name)
        write_bytes_atomic(root, path, payload.encode() if isinstance(payload, str) else payload)
        return root.uri_of(path)

    def commit_partition(self, source: str, partition_key: str, group: str,
                         streams: dict[str, TableStream]) -> list[dg.MaterializeResult]:
        """Write ``streams`` (``{table: stream}``, in this order) as partition ``partition_key``
        of ``<source>/<table>``, each with its declared schema, committed together through
        the group manifest of ``group`` (:func:`storage.parquet.commit_partition`); one
        ``MaterializeResult`` per table, for the multi-asset to yield after the commit."""
        written = commit_partition(
            self.data_root, source, partition_key,
            {table: (stream, TABLE_SCHEMAS[table]) for table, stream in streams.items()},
            group=group, allow_shrink=self.allow_shrink)
        return [dg.MaterializeResult(asset_key=[source, table],
                                     metadata=partition_metadata(written[table], stream))
                for table, stream in streams.items()]
