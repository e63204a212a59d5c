"""Raw logs on disk: discovering a folder's MCAP logs and their category keys.

Each log's key comes from its ``r3.scenario`` metadata record (or, failing that, the
``<scenario>.summary.json`` beside it). Raw logs live in a local folder: the simulator and
recorders write files, and MCAP readers need random access.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mcap.reader import make_reader

from r3_ops.categories import key_parts, partition_key

SCENARIO_METADATA = "r3.scenario"


@dataclass(frozen=True)
class LogFile:
    """One scenario's raw log."""

    path: Path
    scenario: str
    partition_key: str
    n_frames: int
    bytes: int
    mtime_ns: int


def read_log_summary(path: Path) -> dict[str, str]:
    """The ``r3.scenario`` metadata of a log (or its ``.summary.json`` sidecar)."""
    try:
        with open(path, "rb") as stream:
            for record in make_reader(stream).iter_metadata():
                if record.name == SCENARIO_METADATA:
                    return dict(record.metadata)
    except Exception as error:  # noqa: BLE001 - any reader failure is a bad log
        sidecar = path.with_name(path.stem + ".summary.json")
        if sidecar.exists():
            return json.loads(sidecar.read_text())
        raise ValueError(f"{path}: cannot read the {SCENARIO_METADATA!r} metadata: {error}") \
            from error
    sidecar = path.with_name(path.stem + ".summary.json")
    if sidecar.exists():
        return json.loads(sidecar.read_text())
    raise ValueError(f"{path}: no {SCENARIO_METADATA!r} metadata record and no summary.json")


def discover_logs(folder: str | Path) -> list[LogFile]:
    """Every ``*.mcap`` below ``folder`` with its key, sorted by scenario name."""
    logs = []
    for path in sorted(Path(folder).rglob("*.mcap")):
        summary = read_log_summary(path)
        stat = path.stat()
        logs.append(LogFile(path=path, scenario=str(summary.get("data_name", path.stem)),
                            partition_key=partition_key(summary),
                            n_frames=int(summary.get("n_frames", 0)),
                            bytes=stat.st_size, mtime_ns=stat.st_mtime_ns))
    names = [log.scenario for log in logs]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"{folder}: scenarios appear in more than one log: {duplicates}")
    return sorted(logs, key=lambda log: log.scenario)


def logs_fingerprint(logs: list[LogFile]) -> str:
    """A data version for a set of logs: names, sizes and modification times."""
    blob = json.dumps([(log.scenario, log.bytes, log.mtime_ns) for log in logs]).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def partition_folder(raw_root: str | Path, key: str) -> Path:
    """``<raw>/<location>/<road_type>/<hazards>`` for a key."""
    parts = key_parts(key)
    return Path(raw_root, parts["location"], parts["road_type"], parts["hazards"])


def replace_partition_logs(raw_root: str | Path, key: str,
                           write: Callable[[Path], object]) -> Path:
    """Write a partition's logs into a staging folder via ``write(staging_root)`` (which lays out
    ``<staging_root>/<location>/<road_type>/<hazards>/...``), then swap it into place."""
    raw_root = Path(raw_root)
    staging_root = raw_root.parent / ".staging" / f"raw-{uuid.uuid4().hex[:12]}"
    staging_root.mkdir(parents=True)
    try:
        write(staging_root)
        staged = partition_folder(staging_root, key)
        staged.mkdir(parents=True, exist_ok=True)
        target = partition_folder(raw_root, key)
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.exists():
            trash = staging_root / "old"
            target.rename(trash)
            staged.rename(target)
        else:
            staged.rename(target)
    finally:
        shutil.rmtree(staging_root, ignore_errors=True)
    return target
