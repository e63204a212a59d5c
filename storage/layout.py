"""Where data lives: the dataset layout under one root URI.

    <root>/raw/<location>/<road_type>/<hazards>/<scenario>.mcap      raw logs (+ .summary.json)
    <root>/<source>/<table>/location=../road_type=../hazards=../       one table partition
        scenario=<scenario>/part-0.parquet                             one file per scenario
    <root>/<source>/models/<name>.bin                                  model artefacts
    <root>/<source>/<name>.parquet | .csv | .md | .png                 unpartitioned results
    <root>/.staging/                                                   partitions being written

``root`` is a URI: a local folder (``R3_DATA``, default ``./data``, chosen by :mod:`r3_assets.settings`) or any
filesystem pyarrow knows (``s3://bucket/prefix``). Nothing here knows an algorithm.

Object stores (``s3://``): credentials and region come from the usual ``AWS_*`` variables;
``AWS_ENDPOINT_URL`` (e.g. ``http://127.0.0.1:9000``) points at a non-AWS server (MinIO, Ceph,
moto). There a partition is not a folder that gets renamed (object stores cannot rename
atomically) but a unique version prefix plus a manifest object written last
(:mod:`storage.parquet`):

    <root>/.objects/<source>/<table>/<hive>/<version>/scenario=<scenario>/part-0.parquet
    <root>/<source>/<table>/<hive>/_manifest.json                     the committed version
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import pyarrow.fs as pafs

PARTITION_DIMENSIONS: tuple[str, ...] = ("location", "road_type", "hazards")
"""The directory levels of a partition key ``location/road_type/hazards``."""


def partition_parts(partition_key: str) -> dict[str, str]:
    """``'fmtc/straight/near_collision'`` -> ``{'location': 'fmtc', 'road_type': 'straight',
    'hazards': 'near_collision'}``: the hive directory names of a partition."""
    parts = partition_key.split("/")
    if len(parts) != len(PARTITION_DIMENSIONS):
        raise ValueError(f"partition key {partition_key!r}: expected 'location/road_type/hazards'")
    return dict(zip(PARTITION_DIMENSIONS, parts))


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
        if self.uri.startswith("s3://"):
            endpoint = os.environ.get("AWS_ENDPOINT_URL")
            if not endpoint:
                return pafs.FileSystem.from_uri(self.uri)
            scheme, _, host = endpoint.partition("://")
            return (pafs.S3FileSystem(endpoint_override=host, scheme=scheme,
                                      region=os.environ.get("AWS_DEFAULT_REGION", "us-east-1")),
                    self.uri[len("s3://"):].rstrip("/"))
        if "://" in self.uri:
            return pafs.FileSystem.from_uri(self.uri)
        return pafs.LocalFileSystem(), str(Path(self.uri).resolve())

    @property
    def storage_options(self) -> dict[str, str] | None:
        """polars' ``storage_options`` for this root (None for a local folder): the endpoint
        override and credentials of :meth:`_resolve`."""
        if not self.uri.startswith("s3://"):
            return None
        names = {"AWS_ENDPOINT_URL": "aws_endpoint_url", "AWS_ACCESS_KEY_ID": "aws_access_key_id",
                 "AWS_SECRET_ACCESS_KEY": "aws_secret_access_key",
                 "AWS_DEFAULT_REGION": "aws_region"}
        options = {option: os.environ[name] for name, option in names.items()
                   if os.environ.get(name)}
        options.setdefault("aws_region", "us-east-1")
        if options.get("aws_endpoint_url", "").startswith("http://"):
            options["aws_allow_http"] = "true"
        return options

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
        hive = "/".join(f"{k}={v}" for k, v in partition_parts(partition_key).items())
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
