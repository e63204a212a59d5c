"""Resources: where raw logs, the release and the data root are (chosen by configuration)."""

from __future__ import annotations

from pathlib import Path

import dagster as dg

from storage.layout import DataRoot
from storage.parquet import write_bytes_atomic, write_table_atomic
from storage.raw import LogFile, discover_logs


class RawLogs(dg.ConfigurableResource):
    """The raw MCAP folder. ``simulate=True``: ``raw_logs`` writes simulated logs into it;
    ``False``: it is a user's own folder, only observed."""

    folder: str
    simulate: bool = True
    preset: str = "small"
    seed: int = 0

    def logs_for(self, partition_key: str) -> list[LogFile]:
        """The logs of one partition (by their ``r3.scenario`` metadata)."""
        if not Path(self.folder).exists():
            return []
        return [log for log in discover_logs(self.folder) if log.partition_key == partition_key]


class ReleaseSource(dg.ConfigurableResource):
    """The R3 light release: its ``dataset/`` folder (or parent) or the ``.tar.gz``."""

    path: str


class Dataset(dg.ConfigurableResource):
    """The data root, for results that are files rather than tables (CSV, Markdown, PNG)."""

    root: str

    @property
    def data_root(self) -> DataRoot:
        return DataRoot(self.root)

    def write_result(self, source: str, name: str, payload: bytes | str) -> str:
        """Write ``<root>/<source>/<name>`` atomically; returns its URI."""
        root = self.data_root
        path = root.result_path(source, name)
        write_bytes_atomic(root, path, payload.encode() if isinstance(payload, str) else payload)
        return root.uri_of(path)

    def write_table(self, source: str, name: str, table) -> str:
        root = self.data_root
        path = root.result_path(source, name)
        write_table_atomic(root, path, table)
        return root.uri_of(path)
