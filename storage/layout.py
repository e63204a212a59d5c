"""Where data lives: the dataset layout under one root URI.

    <root>/raw/<location>/<road_type>/<hazards>/<scenario>.mcap      raw logs (+ .summary.json)
    <root>/<source>/<table>/location=../road_type=../hazards=../       one table partition:
        _manifest.json                                                 its committed version
    <root>/.objects/<source>/<table>/<hive>/<version>/                 the versions' files,
        scenario=<scenario>/part-0.parquet                             one file per scenario
    <root>/.groups/<source>/<group>/<hive>/_manifest.json              a multi-table commit
    <root>/<source>/models/<name>.bin                                  model artefacts
    <root>/<source>/<name>.parquet | .csv | .md | .png                 unpartitioned results
    <root>/.staging/                                                   raw logs being written

``root`` is a URI: a local folder (``R3_DATA``, default ``./data``, chosen by :mod:`r3_assets.settings`) or any
filesystem pyarrow knows (``s3://bucket/prefix``). Nothing here knows an algorithm.

Object stores (``s3://``): credentials and region come from the usual ``AWS_*`` variables;
``AWS_ENDPOINT_URL`` (e.g. ``http://127.0.0.1:9000``) points at a non-AWS server (MinIO, Ceph,
moto).

One commit scheme for local folders and object stores (:mod:`storage.parquet`). Why: a folder
swap by renames (rename old away, rename new in, delete old) has a moment with no partition, so a
concurrent reader missed it or hit ``FileNotFoundError``, and two writers of one partition
collided (``OSError: Directory not empty``); object stores cannot rename at all. Instead every
write puts its files under a fresh version directory and then replaces one small manifest naming
the version, its files and their row count: on a local folder the manifest is written to a
temporary name and ``os.replace``-d (an atomic pointer swap), on an object store it is one PUT.
A reader follows whichever manifest it finds, so it sees the old or the new partition, never
none; concurrent writers each write their own version and the last commit wins. A multi-asset
(several tables of one partition produced by one step) commits all its tables through one
*group* manifest: each table's manifest then only points at the group (keeping the previously
committed entry as a fallback until the group lists the table), so switching the group manifest
switches every table at once.

Every path part is checked (:func:`check_part`): a strict character set, no separators, no
``..``, no leading dot (only the store's own ``.objects``/``.groups``/``.staging`` folders), and
on a local root the resolved path must lie inside the root, so no name a caller passes (a
scenario's ``data_name``, a partition key) can write outside the root or into another partition.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pyarrow.fs as pafs

PARTITION_DIMENSIONS: tuple[str, ...] = ("location", "road_type", "hazards")
"""The directory levels of a partition key ``location/road_type/hazards``."""


SAFE_PART = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+=-]{0,199}")
"""One path part: letters, digits and ``_ . + = -`` (partition values join hazards with ``+``,
hive folders use ``=``), not starting with a dot (no ``..``, no hidden files), at most 200
characters (below the 255 bytes of common file systems, leaving room for suffixes)."""

INTERNAL_FOLDERS: frozenset[str] = frozenset({".objects", ".groups", ".staging"})
"""The store's own folders directly under the root (the only parts allowed to start with a dot)."""


S3_REQUEST_TIMEOUT_S = 300.0
"""s, longest one request to the object store may take (also the longest polars keeps retrying
one, and waits for a response's headers). polars' object store client gives up after 30 s by
default, and on headers later than about 1.4 s; one partition's point-cloud object is tens of MB
(40 MB for a 40-frame tiny-preset scenario), which an S3-compatible server under load (MinIO on
a small box; moto on the 2-core test machine) can take longer than that to serve."""
S3_CONNECT_TIMEOUT_S = 30.0
"""s, to open a connection to the object store (a loaded server accepts late, a dead one never)."""


class UnsafePathError(ValueError):
    """A name that would make a path leave its place (traversal, separators, hidden names)."""


def check_part(part: str, what: str) -> str:
    """``part`` when it is one safe path part, else :class:`UnsafePathError` naming ``what``."""
    if not isinstance(part, str) or not SAFE_PART.fullmatch(part):
        raise UnsafePathError(f"{what} {part!r} is not a safe path part: expected letters, "
                              f"digits and _ . + = - only, not starting with a dot, at most 200 "
                              f"characters (no '/', '\\', '..' or NUL)")
    return part


def partition_parts(partition_key: str) -> dict[str, str]:
    """``'fmtc/straight/near_collision'`` -> ``{'location': 'fmtc', 'road_type': 'straight',
    'hazards': 'near_collision'}``: the hive directory names of a partition (each value a safe
    path part, see :func:`check_part`)."""
    parts = partition_key.split("/")
    if len(parts) != len(PARTITION_DIMENSIONS):
        raise ValueError(f"partition key {partition_key!r}: expected 'location/road_type/hazards'")
    for dimension, value in zip(PARTITION_DIMENSIONS, parts):
        check_part(value, f"partition key {partition_key!r}: {dimension}")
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
        if "://" not in self.uri:  # a local folder: no filesystem object (pyarrow) needed
            return str(Path(self.uri).resolve())
        return self._resolve()[1]

    def _resolve(self) -> tuple[pafs.FileSystem, str]:
        import pyarrow.fs as pafs  # imported when needed: `r3 metrics` starts without pyarrow

        if self.uri.startswith("s3://"):
            endpoint = os.environ.get("AWS_ENDPOINT_URL")
            if not endpoint:
                return pafs.FileSystem.from_uri(self.uri)
            scheme, _, host = endpoint.partition("://")
            return (pafs.S3FileSystem(endpoint_override=host, scheme=scheme,
                                      region=os.environ.get("AWS_DEFAULT_REGION", "us-east-1"),
                                      request_timeout=S3_REQUEST_TIMEOUT_S,
                                      connect_timeout=S3_CONNECT_TIMEOUT_S),
                    self.uri[len("s3://"):].rstrip("/"))
        if "://" in self.uri:
            return pafs.FileSystem.from_uri(self.uri)
        return pafs.LocalFileSystem(), str(Path(self.uri).resolve())

    @property
    def storage_options(self) -> dict[str, str | int] | None:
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
        options["timeout"] = f"{S3_REQUEST_TIMEOUT_S:.0f}s"
        options["connect_timeout"] = f"{S3_CONNECT_TIMEOUT_S:.0f}s"
        options["retry_timeout_ms"] = int(S3_REQUEST_TIMEOUT_S * 1000)
        # polars also abandons a request whose response headers take longer than its stall
        # timer (about 1.4 s seen), which only this variable sets; a user's own value wins
        os.environ.setdefault("POLARS_HTTP_STALL_TIMEOUT_MS", str(int(S3_REQUEST_TIMEOUT_S * 1000)))
        if options.get("aws_endpoint_url", "").startswith("http://"):
            options["aws_allow_http"] = "true"
        return options

    @property
    def is_local(self) -> bool:
        if "://" not in self.uri:  # what _resolve makes of a plain path
            return True
        import pyarrow.fs as pafs

        return isinstance(self.filesystem, pafs.LocalFileSystem)

    def path(self, *parts: str) -> str:
        """A path under the root (inside :attr:`filesystem`). Each part may hold several
        ``/``-separated levels; every level must be a safe path part (:func:`check_part`; the
        first may be one of :data:`INTERNAL_FOLDERS`), and a local path must resolve inside the
        root (no symlink out). Anything else raises :class:`UnsafePathError`."""
        levels = [level for part in parts for level in part.split("/")]
        for index, level in enumerate(levels):
            if not (index == 0 and level in INTERNAL_FOLDERS):
                check_part(level, f"path part of {'/'.join(levels)!r}:")
        base = self.base.rstrip("/")
        path = "/".join([base, *levels])
        if ("://" not in self.uri or self.uri.startswith("file://")) and levels:
            resolved, inside = os.path.realpath(path), os.path.realpath(base)
            if os.path.commonpath([resolved, inside]) != inside:
                raise UnsafePathError(f"{path} resolves to {resolved}, outside the data root "
                                      f"{inside}")
        return path

    def raw_dir(self) -> str:
        return self.path("raw")

    def table_dir(self, source: str, table: str) -> str:
        return self.path(check_part(source, "source"), check_part(table, "table"))

    def partition_dir(self, source: str, table: str, partition_key: str) -> str:
        """``<root>/<source>/<table>/location=../road_type=../hazards=..``."""
        return self.path(self.hive_path(source, table, partition_key))

    def staging_dir(self, token: str) -> str:
        return self.path(".staging", token)

    def version_dir(self, source: str, table: str, partition_key: str, token: str) -> str:
        """``<root>/.objects/<source>/<table>/<hive>/<token>``: one written version."""
        return self.path(".objects", self.hive_path(source, table, partition_key), token)

    def group_dir(self, source: str, group: str, partition_key: str) -> str:
        """``<root>/.groups/<source>/<group>/<hive>``: where a multi-table commit's manifest is."""
        return self.path(".groups", self.hive_path(source, group, partition_key))

    def hive_path(self, source: str, table: str, partition_key: str) -> str:
        """``<source>/<table>/location=../road_type=../hazards=..`` (relative to the root)."""
        hive = "/".join(f"{k}={v}" for k, v in partition_parts(partition_key).items())
        return "/".join([check_part(source, "source"), check_part(table, "table"), hive])

    def relative(self, path: str) -> str:
        """``path`` relative to the root (the form manifests store)."""
        base = self.base.rstrip("/") + "/"
        if not path.startswith(base):
            raise UnsafePathError(f"{path} is not under the data root {self.base}")
        return path[len(base):]

    def result_path(self, source: str, name: str) -> str:
        return self.path(check_part(source, "source"), check_part(name, "result name"))

    def uri_of(self, path: str) -> str:
        """A user-facing URI (local path or ``scheme://``) for a filesystem path."""
        if self.is_local:
            return path
        scheme = self.uri.split("://", 1)[0]
        return f"{scheme}://{path}"
