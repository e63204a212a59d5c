"""A folder of raw logs: every MCAP file below it with its scenario, category key and size.

Each log's key comes from its ``r3.scenario`` metadata record (or, failing that, the
``<scenario>.summary.json`` beside it).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from mcap.reader import make_reader

from r3_ops.core.categories import partition_key
from r3_ops.logformat.contract import METADATA_NAME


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
                if record.name == METADATA_NAME:
                    return dict(record.metadata)
    except Exception as error:  # noqa: BLE001 - any reader failure is a bad log
        sidecar = path.with_name(path.stem + ".summary.json")
        if sidecar.exists():
            return json.loads(sidecar.read_text())
        raise ValueError(f"{path}: cannot read the {METADATA_NAME!r} metadata: {error}") \
            from error
    sidecar = path.with_name(path.stem + ".summary.json")
    if sidecar.exists():
        return json.loads(sidecar.read_text())
    raise ValueError(f"{path}: no {METADATA_NAME!r} metadata record and no summary.json")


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
