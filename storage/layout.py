"""Where data lives: the dataset layout under one root URI.

    <root>/raw/<location>/<road_type>/<hazards>/<scenario>.mcap      raw logs (+ .summary.json)
    <root>/<source>/<table>/location=../road_type=../hazards=../       one table partition
        scenario=<scenario>/part-0.parquet                             one file per scenario
    <root>/<source>/models/<name>.bin                                  model artefacts
    <root>/<source>/<name>.parquet | .csv | .md | .png                 unpartitioned results
    <root>/.staging/                                                   partitions being written

``root`` is a URI: a local folder (default ``./data``, overridable by ``R3_DATA``) or any
filesystem pyarrow knows (``s3://bucket/prefix``). Nothing here knows an algorithm.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import pyarrow.fs as pafs

from r3_ops.categories import key_parts

DEFAULT_ROOT = "./data"


def default_root() -> str:
    """The data root: ``$R3_DATA`` or ``./data``."""
    return os.environ.get("R3_DATA", DEFAULT_ROOT)


@dataclass(frozen=True)
class DataRoot:
    """A dataset root URI and the paths of everything under it."""

    uri: str

    @property
    def filesystem(self) -> pafs.FileSystem:
        return self._resolve()[0]

    @property
    def base(self) -> str:
        """The root as a path inside :attr:`filesystem` (absolute for local folders)."""
        return self._resolve()[1]

    def _resolve(self) -> tuple[pafs.FileSystem, str]:
        if "://" in self.uri:
            return pafs.FileSystem.from_uri(self.uri)
        return pafs.LocalFileSystem(), str(Path(self.uri).resolve())

    @property
    def is_local(self) -> bool:
        return isinstance(self.filesystem, pafs.LocalFileSystem)

    def path(self, *parts: str) -> str:
        """A path under the root (inside :attr:`filesystem`)."""
        return "/".join([self.base.rstrip("/"), *parts])

    def raw_dir(self) -> str:
        return self.path("raw")

    def table_dir(self, source: str, table: str) -> str:
        return self.path(source, table)

    def partition_dir(self, source: str, table: str, partition_key: str) -> str:
        """``<root>/<source>/<table>/location=../road_type=../hazards=..``."""
        hive = "/".join(f"{k}={v}" for k, v in key_parts(partition_key).items())
        return self.path(source, table, hive)

    def staging_dir(self, token: str) -> str:
        return self.path(".staging", token)

    def result_path(self, source: str, name: str) -> str:
        return self.path(source, name)

    def uri_of(self, path: str) -> str:
        """A user-facing URI (local path or ``scheme://``) for a filesystem path."""
        if self.is_local:
            return path
        scheme = self.uri.split("://", 1)[0]
        return f"{scheme}://{path}"
